//! Plain MBPO's fixed schedule (Janner et al. 2019, Algorithm 2, with the authors' per-env
//! settings: constant β and G, k on a linear ramp over epochs, the model retrained at a fixed
//! interval; docs/FAITHFULNESS.md), and [`ReportingFixed`], the worker's plain-MBPO run: that
//! schedule with its epochs reported, the hyper-state measured aside for `calibrate`, and
//! periodic checkpoints.

use autombpo_proto::config::{FixedSchedule, Knob, MbpoConfig};
use autombpo_proto::RunConfig;

use super::record::{epoch_record, worker_record, EpisodeRecord, EpisodeScheduler, MetricsSink};
use crate::checkpoint::Checkpoints;
use crate::mbpo::{Agent, EpochStats, Knobs, Result, Scheduler, StepContext, StepDecision};

/// Plain MBPO: constant β and G, k from [`FixedSchedule::rollout_length`] at each epoch's
/// start, the model trained every `fixed_model_train_every` real steps (counted from the first
/// epoch's first step). It is also the rule for every knob no controller schedules: such a
/// knob follows `mbpo.fixed` ([`Knobs::follow_fixed`] through [`FixedScheduler::start`] and
/// [`FixedScheduler::follow`], and the model's cadence).
#[derive(Debug, Clone)]
pub struct FixedScheduler {
    schedule: FixedSchedule,
    train_every: u32,
}

impl FixedScheduler {
    pub fn new(config: &MbpoConfig) -> Self {
        FixedScheduler { schedule: config.fixed.clone(), train_every: config.fixed_model_train_every.max(1) }
    }

    /// The knobs at a run's start: those `scheduled` names at `initial`'s values, the others at
    /// plain MBPO's.
    pub fn start(&self, mut initial: Knobs, scheduled: impl Fn(Knob) -> bool) -> Knobs {
        initial.follow_fixed(&self.schedule, 0, scheduled);
        initial
    }

    /// Whether plain MBPO trains the model before this step.
    pub fn trains(&self, ctx: &StepContext) -> bool {
        let step = ctx.epoch as u64 * ctx.epoch_length as u64 + ctx.step_in_epoch as u64;
        step.is_multiple_of(self.train_every as u64)
    }

    /// Plain MBPO's step for the knobs `scheduled` leaves out: their values at an epoch's start
    /// (where MBPO reads k). Returns whether the model is trained now on plain MBPO's cadence,
    /// false when a controller schedules that.
    pub fn follow(&self, ctx: &StepContext, knobs: &mut Knobs, scheduled: impl Fn(Knob) -> bool) -> bool {
        if ctx.step_in_epoch == 0 {
            knobs.follow_fixed(&self.schedule, ctx.epoch, &scheduled);
        }
        !scheduled(Knob::Model) && self.trains(ctx)
    }
}

impl Scheduler for FixedScheduler {
    fn initial_knobs(&self) -> Knobs {
        Knobs::fixed(&self.schedule, 0)
    }

    fn before_step(&mut self, ctx: &StepContext, _: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        Ok(StepDecision { train_model: self.follow(ctx, knobs, |_| false) })
    }

    fn after_epoch(&mut self, _: u32, _: f64, _: &EpochStats) -> Result<()> {
        Ok(())
    }
}

/// Plain MBPO with its epochs reported as metrics.
pub struct ReportingFixed {
    inner: FixedScheduler,
    sink: MetricsSink,
    tags: Vec<(String, String)>,
    fresh: usize,
    model_errors: Vec<f32>,
    /// Value loss and policy shift at the start of the epoch in progress.
    features: Option<(f64, f64)>,
    checkpoints: Checkpoints,
}

impl ReportingFixed {
    pub fn new(config: &RunConfig, sink: MetricsSink, tags: Vec<(String, String)>, checkpoints: Checkpoints) -> Self {
        ReportingFixed {
            inner: FixedScheduler::new(&config.mbpo),
            sink,
            tags,
            fresh: config.hyper.hyper_step as usize,
            model_errors: Vec::new(),
            features: None,
            checkpoints,
        }
    }
}

impl Scheduler for ReportingFixed {
    fn initial_knobs(&self) -> Knobs {
        self.inner.initial_knobs()
    }

    fn before_step(&mut self, ctx: &StepContext, agent: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        if ctx.step_in_epoch == 0 {
            self.model_errors.extend(agent.model_errors(self.fresh)?);
            // The hyper-state's value loss and policy shift, measured as a controlled run would
            // see them (the value loss on a random stream of its own, so the run's course is
            // unchanged): `autombpo-learner calibrate` takes the feature ranges from them.
            if !agent.real_buffer().is_empty() {
                let value_loss = agent.value_loss_aside(knobs.real_ratio, ctx.epoch as u64)?;
                self.features = Some((value_loss, agent.policy_shift()?));
            }
        }
        self.inner.before_step(ctx, agent, knobs)
    }

    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> Result<()> {
        let mut record = epoch_record(worker_record("epoch", &self.tags), stats);
        if let Some((value_loss, policy_shift)) = self.features.take() {
            record = record.value("losses/value", value_loss).value("charts/policy_shift", policy_shift);
        }
        (self.sink)(record);
        self.checkpoints.record(eval_return);
        self.inner.after_epoch(epoch, eval_return, stats)
    }

    fn between_epochs(&mut self, stats: &EpochStats, agent: &mut Agent, _: &mut Knobs) -> Result<()> {
        if self.checkpoints.due(stats.epoch) {
            self.checkpoints.store(stats, agent, |_| {})?;
        }
        Ok(())
    }
}

impl EpisodeScheduler for ReportingFixed {
    fn finish(self: Box<Self>) -> EpisodeRecord {
        EpisodeRecord { steps: Vec::new(), model_errors: self.model_errors }
    }
}
