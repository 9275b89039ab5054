//! The worker's schedulers side by side, one per run mode, each deciding the MBPO knobs for the
//! next step and epoch through [`crate::mbpo::Scheduler`] and handing in what it recorded through
//! [`record::EpisodeScheduler`]:
//!
//! - [`fixed`]: plain MBPO (`fixed` runs: the reward baseline, eval's comparison);
//! - [`controller`]: AutoMBPO's hyper-controller, asking the learner every τ steps (`train`, `eval`);
//! - [`pbt`]: a PBT member, told by the learner after every epoch (`pbt`).
//!
//! RoR is a controller of the learner's; on a worker it runs as [`controller`].

pub mod controller;
pub mod fixed;
pub mod pbt;
pub mod record;
