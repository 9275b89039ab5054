//! The [`Scheduler`] interface the driver calls, which sets the knobs (proto's [`Knobs`],
//! docs/ARCHITECTURE.md §1); the schedulers themselves (plain MBPO's among them) are the
//! worker's `schedulers` module.

use autombpo_proto::Knobs;

use super::EpochStats;
use crate::mbpo::agent::Agent;
use crate::mbpo::error::{Error, Result};

/// Refuses knobs out of their ranges before MBPO reads them.
pub(super) fn check(knobs: &Knobs) -> Result<()> {
    if !(knobs.real_ratio > 0.0 && knobs.real_ratio <= 1.0) {
        return Err(Error::invalid("knobs.real_ratio", format!("{} is not in (0, 1]", knobs.real_ratio)));
    }
    if knobs.policy_updates == 0 || knobs.rollout_length == 0 {
        return Err(Error::invalid("knobs", "policy_updates and rollout_length must be at least 1"));
    }
    Ok(())
}

/// Where the run is when [`Scheduler::before_step`] is called.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepContext {
    /// Epoch, from 0.
    pub epoch: u32,
    /// Real step within the epoch, from 0.
    pub step_in_epoch: u32,
    /// Real env steps taken so far, exploration included.
    pub total_steps: u64,
    pub n_epochs: u32,
    pub epoch_length: u32,
}

/// What the scheduler decided for this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepDecision {
    /// Train the dynamics model before this step.
    pub train_model: bool,
}

/// Decides the knobs during a run. Called from the driver's thread, between real steps.
pub trait Scheduler {
    /// Knobs at the start of the run (before the first epoch).
    fn initial_knobs(&self) -> Knobs;

    /// Called before every real step of every epoch; may change `knobs` (k takes effect at
    /// step 0 of an epoch) and read the agent's hyper-state ([`Agent::model_loss`],
    /// [`Agent::value_loss`], [`Agent::policy_shift`]).
    fn before_step(&mut self, ctx: &StepContext, agent: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision>;

    /// Called after each epoch's evaluation.
    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> Result<()>;

    /// Whether a fresh run trains the model and evaluates the policy once between exploration
    /// and the first epoch, as the AutoMBPO code does (plain MBPO does not).
    fn warm_start(&self) -> bool {
        false
    }

    /// Called with that evaluation's return.
    fn after_warm_start(&mut self, _eval_return: f64) -> Result<()> {
        Ok(())
    }

    /// Called after [`Scheduler::after_epoch`], before the next epoch: may replace the agent's
    /// whole state (PBT's exploit step) and set the knobs.
    fn between_epochs(&mut self, _stats: &EpochStats, _agent: &mut Agent, _knobs: &mut Knobs) -> Result<()> {
        Ok(())
    }
}
