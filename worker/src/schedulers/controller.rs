//! The worker's side of the hyper-MDP (Lai et al. 2021, §4.1 and Appendix C;
//! docs/ARCHITECTURE.md §5): every τ real steps gather the measurements, ask the learner for a
//! hyper-action, apply it to the MBPO knobs and record the hyper-step. The formulas (state,
//! actions, reward) are in [`crate::hyper::mdp`].
//!
//! As the authors' `mbpo.py` starts a run, the model is trained and the policy evaluated once
//! before the first epoch ([`Scheduler::warm_start`]), so the first hyper-state carries a real
//! model loss and return. While the learner does not answer, the knobs keep their values and the
//! model is trained at plain MBPO's cadence.

use std::time::Instant;

use autombpo_proto::config::HyperConfig;
use autombpo_proto::{ActReply, ActRequest, ControllerAction, F32s, HyperStep, MetricsRecord, RunConfig};

use super::fixed::FixedScheduler;
use super::record::{epoch_record, worker_record, EpisodeRecord, EpisodeScheduler, MetricsSink, Superseded};
use crate::hyper::mdp::{self, Measurements};
use crate::mbpo::{Agent, EpochStats, Knobs, Scheduler, StepContext, StepDecision};

/// What asking the learner for a hyper-action gave.
#[derive(Debug, Clone, PartialEq)]
pub enum ActOutcome {
    Answered(ActReply),
    /// No answer in time: keep the current values and go on.
    Unanswered,
    /// The learner no longer runs this attempt: abandon the episode.
    Superseded(String),
}

/// Something that answers hyper-states: the learner over Zenoh, or a test double.
pub trait ActClient: Send {
    fn act(&mut self, request: &ActRequest) -> ActOutcome;
}

/// AutoMBPO's scheduler: the hyper-controller drives the knobs.
pub struct HyperScheduler {
    hyper: HyperConfig,
    /// Plain MBPO's schedule, which the knobs no controller schedules follow.
    fixed: FixedScheduler,
    episode: u64,
    attempt: u64,
    baseline: Vec<f32>,
    client: Box<dyn ActClient>,
    sink: MetricsSink,
    tags: Vec<(String, String)>,
    steps: Vec<HyperStep>,
    model_errors: Vec<f32>,
    policy_shift: f32,
    last_eval: f32,
    hyper_step: u32,
}

impl HyperScheduler {
    pub fn new(
        config: &RunConfig,
        episode: u64,
        attempt: u64,
        baseline: Vec<f32>,
        client: Box<dyn ActClient>,
        sink: MetricsSink,
    ) -> Self {
        Self {
            hyper: config.hyper.clone(),
            fixed: FixedScheduler::new(&config.mbpo),
            episode,
            attempt,
            baseline,
            client,
            sink,
            tags: Vec::new(),
            steps: Vec::new(),
            model_errors: Vec::new(),
            policy_shift: 0.0,
            last_eval: 0.0,
            hyper_step: 0,
        }
    }

    /// Tags added to every metrics record (env, mode, worker).
    pub fn with_tags(mut self, tags: Vec<(String, String)>) -> Self {
        self.tags = tags;
        self
    }

    pub fn steps(&self) -> &[HyperStep] {
        &self.steps
    }

    fn record(&mut self, event: &str) -> MetricsRecord {
        worker_record(event, &self.tags).tag("episode", self.episode.to_string())
    }

    /// This hyper-step's measurements; at an epoch's start the policy shift and the model errors
    /// are taken afresh.
    fn measure(
        &mut self,
        ctx: &StepContext,
        agent: &mut Agent,
        knobs: &Knobs,
        epoch_start: bool,
    ) -> crate::mbpo::Result<Measurements> {
        if epoch_start {
            self.policy_shift = agent.policy_shift()? as f32;
            // The last τ transitions came after the last training decision: fresh to the model.
            self.model_errors.extend(agent.model_errors(self.hyper.hyper_step as usize)?);
        }
        Ok(Measurements {
            progress: mdp::progress(ctx),
            model_loss: agent.model_loss().unwrap_or(0.0) as f32,
            value_loss: agent.value_loss(knobs.real_ratio)? as f32,
            policy_shift: self.policy_shift,
            eval_return: self.last_eval,
        })
    }

    /// Asks the learner for the controllers' actions on `states` and applies its answer.
    /// `unscheduled_train` is the model decision when no head makes one, `fallback_train` the
    /// one when the learner does not answer.
    fn decide(
        &mut self,
        states: Vec<F32s>,
        knobs: &mut Knobs,
        epoch_start: bool,
        unscheduled_train: bool,
        fallback_train: bool,
    ) -> crate::mbpo::Result<Decision> {
        let request = ActRequest { episode: self.episode, attempt: self.attempt, hyper_step: self.hyper_step, states };
        self.hyper_step += 1;
        let asked = Instant::now();
        let outcome = self.client.act(&request);
        let act_ms = asked.elapsed().as_secs_f64() * 1e3;
        match outcome {
            ActOutcome::Answered(reply) => {
                let applied = mdp::apply_actions(&self.hyper, reply.actions, knobs, epoch_start)?;
                Ok(Decision {
                    answered: true,
                    act_ms,
                    policy_version: reply.policy_version,
                    train_model: applied.train_model.unwrap_or(unscheduled_train),
                    reward: applied.reward,
                    actions: applied.actions,
                    states: request.states,
                })
            }
            ActOutcome::Unanswered => Ok(Decision {
                answered: false,
                act_ms,
                policy_version: 0,
                train_model: fallback_train,
                reward: 0.0,
                actions: self
                    .hyper
                    .controllers
                    .iter()
                    .map(|_| ControllerAction { heads: vec![], logps: vec![] })
                    .collect(),
                states: request.states,
            }),
            ActOutcome::Superseded(why) => Err(crate::mbpo::Error::Scheduler(Box::new(Superseded(why)))),
        }
    }

    fn hyper_step_record(&mut self, ctx: &StepContext, knobs: &Knobs, m: &Measurements, d: &Decision) -> MetricsRecord {
        self.record("hyper_step")
            .value("charts/epoch", ctx.epoch as f64)
            .value("charts/env_steps", ctx.total_steps as f64)
            .value("charts/real_ratio", knobs.real_ratio as f64)
            .value("charts/policy_updates", knobs.policy_updates as f64)
            .value("charts/rollout_length", knobs.rollout_length as f64)
            .value("charts/model_trained", f64::from(u8::from(d.train_model)))
            .value("charts/answered", f64::from(u8::from(d.answered)))
            .value("losses/model", m.model_loss as f64)
            .value("losses/q", m.value_loss as f64)
            .value("charts/policy_shift", m.policy_shift as f64)
            .value("perf/act_ms", d.act_ms)
    }
}

/// What a hyper-step decided.
struct Decision {
    answered: bool,
    /// The act query's round trip, its retries included, ms.
    act_ms: f64,
    policy_version: u64,
    train_model: bool,
    reward: f32,
    states: Vec<F32s>,
    actions: Vec<ControllerAction>,
}

impl Scheduler for HyperScheduler {
    fn initial_knobs(&self) -> Knobs {
        mdp::initial_knobs(&self.hyper, &self.fixed)
    }

    fn before_step(
        &mut self,
        ctx: &StepContext,
        agent: &mut Agent,
        knobs: &mut Knobs,
    ) -> crate::mbpo::Result<StepDecision> {
        let epoch_start = ctx.step_in_epoch == 0;
        let unscheduled_train = self.fixed.follow(ctx, knobs, |knob| self.hyper.scheduled(knob));
        let fixed_train = self.fixed.trains(ctx);
        if !mdp::is_hyper_step(&self.hyper, ctx) {
            return Ok(StepDecision { train_model: unscheduled_train });
        }
        let measurements = self.measure(ctx, agent, knobs, epoch_start)?;
        let states = (0..self.hyper.controllers.len())
            .map(|c| F32s(mdp::hyper_state(&self.hyper, c, &measurements, knobs)))
            .collect();
        let fallback_train = fixed_train || !agent.model_trained();
        let decision = self.decide(states, knobs, epoch_start, unscheduled_train, fallback_train)?;
        let record = self.hyper_step_record(ctx, knobs, &measurements, &decision);
        (self.sink)(record);
        let train_model = decision.train_model;
        self.steps.push(HyperStep {
            epoch: ctx.epoch,
            env_steps: ctx.total_steps,
            states: decision.states,
            actions: decision.actions,
            answered: decision.answered,
            policy_version: decision.policy_version,
            reward: decision.reward,
            knobs: *knobs,
            model_trained: train_model,
        });
        Ok(StepDecision { train_model })
    }

    fn warm_start(&self) -> bool {
        true
    }

    fn after_warm_start(&mut self, eval_return: f64) -> crate::mbpo::Result<()> {
        self.last_eval = eval_return as f32;
        Ok(())
    }

    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> crate::mbpo::Result<()> {
        self.last_eval = eval_return as f32;
        let reward = mdp::epoch_reward(&self.hyper, eval_return as f32, &self.baseline, epoch);
        if let Some(last) = self.steps.iter_mut().rev().find(|s| s.epoch == epoch) {
            last.reward += reward;
        }
        let record = epoch_record(self.record("epoch"), stats).value("charts/hyper_reward", reward as f64);
        (self.sink)(record);
        Ok(())
    }
}

impl EpisodeScheduler for HyperScheduler {
    fn finish(self: Box<Self>) -> EpisodeRecord {
        EpisodeRecord { steps: self.steps, model_errors: self.model_errors }
    }
}
