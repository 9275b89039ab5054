//! MBPO core: SAC trained on real and model-generated data (Janner et al. 2019, "When to Trust
//! Your Model: Model-Based Policy Optimization"), with the hooks AutoMBPO's hyper-controller
//! needs (Lai et al. 2021, "On Effective Scheduling of Model-based Reinforcement Learning").
//!
//! Layers, bottom up: [`env`] (real environments), [`termination`] (static termination
//! functions), [`ensemble`] (batched probabilistic ensemble), [`model`] (normalised dynamics
//! model), [`trainer`] (holdout/early-stopping training), [`model_env`] (model rollouts),
//! [`buffer`] (replay buffers), [`sac`] (Soft Actor-Critic), [`agent`] (the step-level MBPO
//! API) and [`driver`] (a training run with a [`driver::Scheduler`]).

pub mod agent;
pub mod buffer;
pub mod compute;
pub mod driver;
pub mod ensemble;
pub mod env;
pub mod error;
mod gemm;
pub mod model;
pub mod model_env;
mod params;
pub mod rng;
pub mod sac;
mod sac_fused;
mod simd;
pub mod snapshot;
mod swish;
mod tensor;
pub mod termination;
#[cfg(test)]
mod testutil;
pub mod trainer;

pub use agent::Agent;
pub use compute::Compute;
pub use driver::{
    run, run_from, EpochStats, EpochTime, Knobs, RunStart, RunSummary, Scheduler, StepContext, StepDecision,
};
pub use env::{Env, EnvSet, EnvSpec, LocalEnvSet, Transition};
pub use error::{Error, Result};
pub use snapshot::AgentState;
