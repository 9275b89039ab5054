//! One MBPO training run (Janner et al. 2019, algorithm 2), with the schedule of its knobs —
//! real ratio β, SAC updates per step G, rollout length k, and when to train the model — left to
//! a [`Scheduler`]: plain MBPO's fixed schedule, AutoMBPO's hyper-controller (Lai et al. 2021,
//! §4) or a PBT member (the worker's `schedulers` module).
//!
//! Per run: uniform-random exploration until the real buffer holds `init_exploration_steps`
//! transitions; for AutoMBPO ([`Scheduler::warm_start`]) one model training and one evaluation
//! before the first epoch; then per epoch, per real step: [`Scheduler::before_step`], model
//! training if decided, a rollout every `rollout_every` steps once the model exists, one real
//! step with the stochastic policy, G SAC updates at β. At the end of each epoch a
//! deterministic evaluation over `env.eval_episodes` episodes on the evaluation set, then
//! [`Scheduler::after_epoch`].
//!
//! Real transitions enter the buffer when their path ends — terminated, truncated, or
//! [`MAX_PATH_LENGTH`] steps long — as softlearning's sampler adds whole paths under both MBPO
//! and AutoMBPO: model training, rollout starts, SAC's real batches and the hyper-state never
//! see the unfinished episode. Paths run across epoch boundaries.
//!
//! A lost env ([`Error::EnvLost`]) ends the path as truncated — its transitions are stored —
//! counts a failover, and the run goes on after a reset (which re-makes the env).
//!
//! This module holds the run loop; `schedule.rs` the [`Scheduler`] interface,
//! `stats.rs` the epoch and run summaries, `real.rs` real-env stepping, `eval.rs` evaluation.

mod eval;
mod real;
mod schedule;
mod stats;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::mbpo::agent::Agent;
use crate::mbpo::env::{Env, EnvSet};
use crate::mbpo::error::{Error, Result};
use eval::evaluate;
pub use real::MAX_PATH_LENGTH;
use real::{Episode, Real};

pub use autombpo_proto::Knobs;
pub use schedule::{Scheduler, StepContext, StepDecision};
use stats::Tally;
pub use stats::{EpochStats, EpochTime, RunSummary};

impl RunSummary {
    /// The summary as the run stops (or ends), with the real steps and failovers so far.
    fn stopped(mut self, real: &Real<'_>) -> RunSummary {
        self.env_steps = real.steps;
        self.failovers = real.failovers;
        self
    }
}

/// Runs `n_epochs` epochs of MBPO on `env`, evaluating on `eval_envs`, with `scheduler`
/// setting the knobs. Returns early, with `complete: false`, once `stop` is set (checked every
/// real step).
pub fn run(
    agent: &mut Agent,
    env: &mut dyn Env,
    eval_envs: &mut dyn EnvSet,
    scheduler: &mut dyn Scheduler,
    n_epochs: u32,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    run_from(agent, env, eval_envs, scheduler, RunStart::FRESH, n_epochs, stop)
}

/// Where a run starts: from scratch, or after the epoch of a snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunStart {
    /// The first epoch to run.
    pub epoch: u32,
    /// Real env steps taken before it, exploration included.
    pub env_steps: u64,
}

impl RunStart {
    pub const FRESH: RunStart = RunStart { epoch: 0, env_steps: 0 };
}

/// [`run`] from `start` on, for an agent restored from a snapshot taken after epoch
/// `start.epoch - 1`: exploration and the warm start are skipped when `start.epoch > 0` (their
/// transitions are in the restored buffer), and a new path begins. The summary holds the
/// epochs run here.
pub fn run_from(
    agent: &mut Agent,
    env: &mut dyn Env,
    eval_envs: &mut dyn EnvSet,
    scheduler: &mut dyn Scheduler,
    start: RunStart,
    n_epochs: u32,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    let spec = env.spec().clone();
    Error::check_dim("env obs_dim", agent.obs_dim(), spec.obs_dim)?;
    Error::check_dim("env act_dim", agent.act_dim(), spec.act_dim)?;
    if eval_envs.spec() != &spec || eval_envs.is_empty() {
        return Err(Error::invalid("eval envs", "must be non-empty with the training env's spec"));
    }
    let mbpo = agent.config().mbpo.clone();
    let seed = agent.seed();
    let mut summary = RunSummary { complete: false, epochs: Vec::new(), env_steps: 0, failovers: 0 };
    let mut real = Real { env, spec, episode: Episode::new(Vec::new()), steps: start.env_steps, failovers: 0 };
    let mut tally = Tally::default();
    real.reset(Some(seed), &mut tally)?;

    let fresh = start.epoch == 0;
    if fresh && !explore(agent, &mut real, &mut tally, stop)? {
        return Ok(summary.stopped(&real));
    }
    tracing::info!(steps = real.steps, "exploration done");
    if fresh && scheduler.warm_start() {
        warm_start(agent, eval_envs, scheduler, &mut real)?;
    }

    let mut knobs = scheduler.initial_knobs();
    schedule::check(&knobs)?;
    for epoch in start.epoch..n_epochs {
        let epoch_start = Instant::now();
        tally = Tally::default();
        // k as read at the epoch's first step, held for the epoch.
        let mut rollout_length = knobs.rollout_length;
        for t in 0..mbpo.epoch_length {
            if stop.load(Ordering::Relaxed) {
                tracing::info!(epoch, step = t, "stop requested");
                return Ok(summary.stopped(&real));
            }
            let ctx = StepContext {
                epoch,
                step_in_epoch: t,
                total_steps: real.steps,
                n_epochs,
                epoch_length: mbpo.epoch_length,
            };
            train_step(agent, &mut real, scheduler, &ctx, &mut knobs, &mut rollout_length, &mut tally)?;
        }
        tally.time.sac = tally.update_secs;
        let train_secs = epoch_start.elapsed().as_secs_f64();
        let eval_seed = seed.wrapping_add(1 + epoch as u64 * 1000);
        let mut eval_failovers = 0;
        let eval_start = Instant::now();
        let eval_return =
            evaluate(agent, eval_envs, agent.config().env.eval_episodes.max(1), eval_seed, &mut eval_failovers)?;
        tally.time.evaluation = eval_start.elapsed().as_secs_f64();
        tally.failovers += eval_failovers;
        real.failovers += eval_failovers;
        let stats = EpochStats {
            epoch,
            env_steps: real.steps,
            eval_return,
            knobs: Knobs { rollout_length, ..knobs },
            model_loss: agent.model_loss(),
            env_steps_per_sec: mbpo.epoch_length as f64 / train_secs.max(1e-9),
            seconds: epoch_start.elapsed().as_secs_f64(),
            ..tally.epoch_stats()
        };
        log_epoch(&stats);
        scheduler.after_epoch(epoch, eval_return, &stats)?;
        if epoch + 1 < n_epochs {
            scheduler.between_epochs(&stats, agent, &mut knobs)?;
            schedule::check(&knobs)?;
        }
        summary.epochs.push(stats);
    }
    summary.complete = true;
    Ok(summary.stopped(&real))
}

/// Uniform-random exploration until the real buffer holds `init_exploration_steps`
/// transitions: it ends at the first path end that fills the buffer to the target (the
/// softlearning loop `while pool.size < n_initial_exploration_steps`). False when `stop` came
/// first.
fn explore(agent: &mut Agent, real: &mut Real<'_>, tally: &mut Tally, stop: &AtomicBool) -> Result<bool> {
    let target = agent.config().mbpo.init_exploration_steps as usize;
    while agent.real_buffer().len() < target {
        if stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        let (action, logp) = agent.random_action();
        real.step(agent, &action, logp, tally)?;
    }
    Ok(true)
}

/// AutoMBPO's start (the authors' `mbpo.py`): one model training and one evaluation before the
/// first epoch, so the first hyper-state carries a real model loss and return.
fn warm_start(
    agent: &mut Agent,
    eval_envs: &mut dyn EnvSet,
    scheduler: &mut dyn Scheduler,
    real: &mut Real<'_>,
) -> Result<()> {
    let warm = Instant::now();
    match agent.train_model() {
        Ok(trained) => {
            tracing::info!(
                model_loss = trained.model_loss,
                epochs = trained.epochs,
                "model trained before the first epoch"
            )
        }
        Err(Error::NotEnoughData { have, .. }) => tracing::debug!(have, "too little real data to train on"),
        Err(e) => return Err(e),
    }
    let mut failovers = 0;
    let episodes = agent.config().env.eval_episodes.max(1);
    let eval_return = evaluate(agent, eval_envs, episodes, agent.seed().wrapping_add(1 << 32), &mut failovers)?;
    real.failovers += failovers;
    tracing::info!(eval_return, seconds = warm.elapsed().as_secs_f64(), "policy evaluated before the first epoch");
    scheduler.after_warm_start(eval_return)
}

/// One real step of an epoch: the scheduler's decision, model training if decided, a rollout
/// every `rollout_every` steps once the model exists (at the epoch's k, `rollout_length`, taken
/// from the knobs at its first step), the step with the stochastic policy, then G SAC updates
/// at β; each phase's time goes to its slot of the tally.
fn train_step(
    agent: &mut Agent,
    real: &mut Real<'_>,
    scheduler: &mut dyn Scheduler,
    ctx: &StepContext,
    knobs: &mut Knobs,
    rollout_length: &mut u32,
    tally: &mut Tally,
) -> Result<()> {
    let mut clock = Instant::now();
    let mut lap = |slot: &mut f64| {
        let now = Instant::now();
        *slot += (now - clock).as_secs_f64();
        clock = now;
    };
    let decision = scheduler.before_step(ctx, agent, knobs)?;
    schedule::check(knobs)?;
    if ctx.step_in_epoch == 0 {
        *rollout_length = knobs.rollout_length;
    }
    lap(&mut tally.time.scheduler);
    if decision.train_model {
        match agent.train_model() {
            Ok(trained) => {
                tally.model_trainings += 1;
                tally.model_epochs += trained.epochs;
            }
            Err(Error::NotEnoughData { have, .. }) => tracing::debug!(have, "too little real data to train on"),
            Err(e) => return Err(e),
        }
        lap(&mut tally.time.model_training);
    }
    if ctx.step_in_epoch.is_multiple_of(agent.config().mbpo.rollout_every) && agent.model_trained() {
        tally.rollout_transitions += agent.rollout(*rollout_length)?.transitions as u64;
        lap(&mut tally.time.rollouts);
    }
    let (action, logp) = agent.act(&real.episode.obs)?;
    lap(&mut tally.time.acting);
    real.step(agent, &action, logp, tally)?;
    lap(&mut tally.time.env);
    let update_start = Instant::now();
    for _ in 0..knobs.policy_updates {
        let s = agent.update_policy(knobs.real_ratio)?;
        tally.q_loss += s.q_loss;
        tally.policy_loss += s.policy_loss;
        tally.alpha += s.alpha;
        tally.updates += 1;
    }
    tally.update_secs += update_start.elapsed().as_secs_f64();
    Ok(())
}

fn log_epoch(stats: &EpochStats) {
    tracing::info!(
        epoch = stats.epoch,
        env_steps = stats.env_steps,
        eval_return = stats.eval_return,
        train_return = stats.train_return,
        real_ratio = stats.knobs.real_ratio,
        policy_updates = stats.knobs.policy_updates,
        rollout_length = stats.knobs.rollout_length,
        model_loss = stats.model_loss,
        model_epochs = stats.model_epochs,
        q_loss = stats.q_loss,
        alpha = stats.alpha,
        sac_updates_per_sec = stats.sac_updates_per_sec,
        env_steps_per_sec = stats.env_steps_per_sec,
        seconds = stats.seconds,
        time = ?stats.time,
        "epoch done"
    );
}
