//! The hyper-MDP of AutoMBPO (Lai et al. 2021, §4.1 and Appendix C): its state, actions and
//! reward in [`mdp`]; the scheduler that plays it on a worker is
//! [`crate::schedulers::controller`].

pub mod mdp;
