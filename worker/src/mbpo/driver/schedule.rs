//! The knobs a scheduler sets, the [`Scheduler`] interface and plain MBPO's [`FixedScheduler`].

use autombpo_proto::config::{FixedSchedule, Knob, MbpoConfig};

use super::EpochStats;
use crate::mbpo::agent::Agent;
use crate::mbpo::error::{Error, Result};

/// The knobs a scheduler sets (docs/ARCHITECTURE.md §1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Knobs {
    /// β: share of real transitions in each SAC batch, in (0, 1].
    pub real_ratio: f32,
    /// G: SAC updates per real step, at least 1.
    pub policy_updates: u32,
    /// k: model rollout length, at least 1. Read at step 0 of each epoch (after
    /// [`Scheduler::before_step`]) and held for the epoch.
    pub rollout_length: u32,
}

impl Knobs {
    pub(super) fn check(&self) -> Result<()> {
        if !(self.real_ratio > 0.0 && self.real_ratio <= 1.0) {
            return Err(Error::invalid("knobs.real_ratio", format!("{} is not in (0, 1]", self.real_ratio)));
        }
        if self.policy_updates == 0 || self.rollout_length == 0 {
            return Err(Error::invalid("knobs", "policy_updates and rollout_length must be at least 1"));
        }
        Ok(())
    }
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

/// Plain MBPO: constant β and G, k from [`FixedSchedule::rollout_length`] at each epoch's
/// start, the model trained every `fixed_model_train_every` real steps (counted from the first
/// epoch's first step). It is also the rule for every knob no controller schedules: such a
/// knob follows `mbpo.fixed` ([`FixedScheduler::start`], [`FixedScheduler::follow`]).
#[derive(Debug, Clone)]
pub struct FixedScheduler {
    schedule: FixedSchedule,
    train_every: u32,
}

impl FixedScheduler {
    pub fn new(config: &MbpoConfig) -> Self {
        FixedScheduler { schedule: config.fixed.clone(), train_every: config.fixed_model_train_every.max(1) }
    }

    /// Plain MBPO's knobs in `epoch`.
    pub fn knobs(&self, epoch: u32) -> Knobs {
        Knobs {
            real_ratio: self.schedule.real_ratio,
            policy_updates: self.schedule.policy_updates,
            rollout_length: self.schedule.rollout_length(epoch),
        }
    }

    /// The knobs at a run's start: those `scheduled` names at `initial`'s values, the others at
    /// plain MBPO's.
    pub fn start(&self, initial: Knobs, scheduled: impl Fn(Knob) -> bool) -> Knobs {
        let fixed = self.knobs(0);
        Knobs {
            real_ratio: if scheduled(Knob::Ratio) { initial.real_ratio } else { fixed.real_ratio },
            policy_updates: if scheduled(Knob::Policy) { initial.policy_updates } else { fixed.policy_updates },
            rollout_length: if scheduled(Knob::Rollout) { initial.rollout_length } else { fixed.rollout_length },
        }
    }

    /// Whether plain MBPO trains the model before this step.
    pub fn trains(&self, ctx: &StepContext) -> bool {
        let step = ctx.epoch as u64 * ctx.epoch_length as u64 + ctx.step_in_epoch as u64;
        step.is_multiple_of(self.train_every as u64)
    }

    /// Plain MBPO's step for the knobs `scheduled` leaves out: k at an epoch's start (where MBPO
    /// reads it; β and G are constant, set by [`FixedScheduler::start`]). Returns whether the
    /// model is trained now on plain MBPO's cadence, false when a controller schedules that.
    pub fn follow(&self, ctx: &StepContext, knobs: &mut Knobs, scheduled: impl Fn(Knob) -> bool) -> bool {
        if ctx.step_in_epoch == 0 && !scheduled(Knob::Rollout) {
            knobs.rollout_length = self.knobs(ctx.epoch).rollout_length;
        }
        !scheduled(Knob::Model) && self.trains(ctx)
    }
}

impl Scheduler for FixedScheduler {
    fn initial_knobs(&self) -> Knobs {
        self.knobs(0)
    }

    fn before_step(&mut self, ctx: &StepContext, _: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        Ok(StepDecision { train_model: self.follow(ctx, knobs, |_| false) })
    }

    fn after_epoch(&mut self, _: u32, _: f64, _: &EpochStats) -> Result<()> {
        Ok(())
    }
}
