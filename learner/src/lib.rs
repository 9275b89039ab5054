//! AutoMBPO learner: the PPO hyper-controller ([`controller`]), the run
//! coordinator ([`coordinator`]), persistence ([`store`]) and the Zenoh
//! process around them ([`server`]); run records on disk ([`record`]); hyper-MDP feature
//! ranges measured on plain-MBPO runs ([`calibrate`]); a router alone for client learners
//! ([`router`]).

pub mod calibrate;
pub mod controller;
pub mod coordinator;
pub mod error;
pub mod failure;
pub mod monitor;
pub mod pbt;
pub mod record;
pub mod router;
pub mod server;
pub mod store;
pub mod validate;

pub use error::{Error, Result};
pub use server::{run, LearnerSettings};
