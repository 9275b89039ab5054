//! One MBPO training run (Janner et al. 2019, algorithm 2), with the schedule of its knobs —
//! real ratio β, SAC updates per step G, rollout length k, and when to train the model — left to
//! a [`Scheduler`]: plain MBPO's fixed schedule ([`FixedScheduler`]) or AutoMBPO's
//! hyper-controller (Lai et al. 2021, §4).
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

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use autombpo_proto::config::{FixedSchedule, MbpoConfig};

use super::agent::Agent;
use super::env::{Env, EnvSet, EnvSpec};
use super::error::{Error, Result};

/// Resets tried in a row while the env keeps getting lost.
const RESET_TRIES: u32 = 3;
/// Evaluation rounds retried after a lost env.
const EVAL_TRIES: u32 = 3;
/// Steps after which an evaluation episode counts as truncated (envs have their own limit).
const EVAL_STEP_CAP: u32 = 100_000;
/// Longest training path: it ends (stored, truncated) and the env is reset, as the sampler's
/// `max_path_length` in the MBPO and AutoMBPO code (every served env also truncates there).
pub const MAX_PATH_LENGTH: usize = 1000;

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
    fn check(&self) -> Result<()> {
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

/// Summary of one epoch, passed to [`Scheduler::after_epoch`].
#[derive(Debug, Clone, PartialEq)]
pub struct EpochStats {
    pub epoch: u32,
    /// Real env steps so far, exploration included.
    pub env_steps: u64,
    /// Mean return of the deterministic evaluation episodes.
    pub eval_return: f64,
    /// Knobs at the end of the epoch (k: the one used during it).
    pub real_ratio: f32,
    pub policy_updates: u32,
    pub rollout_length: u32,
    /// Model trainings during this epoch.
    pub model_trainings: u32,
    /// Passes over the model's training data those trainings took together (each stops at
    /// its own holdout convergence, so this sets the epoch's model-training time).
    pub model_epochs: u32,
    /// Elites' mean holdout MSE at the last training, if any.
    pub model_loss: Option<f64>,
    /// Means over this epoch's SAC updates.
    pub q_loss: f64,
    pub policy_loss: f64,
    pub alpha: f64,
    /// SAC updates per second spent updating.
    pub sac_updates_per_sec: f64,
    /// Real env steps per second of the whole epoch (all work included, evaluation excluded).
    pub env_steps_per_sec: f64,
    /// Transitions the model rollouts wrote this epoch.
    pub rollout_transitions: u64,
    /// Training episodes finished this epoch and their mean return.
    pub episodes: u32,
    pub train_return: Option<f64>,
    /// Lost envs recovered from this epoch (training and evaluation).
    pub failovers: u32,
    pub seconds: f64,
    /// Where the epoch's time went (seconds): the scheduler (hyper-state, controller queries),
    /// model training, model rollouts, acting, real env steps (the env server round trips
    /// included), SAC updates, evaluation.
    pub time: EpochTime,
}

/// Seconds spent in each part of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpochTime {
    pub scheduler: f64,
    pub model_training: f64,
    pub rollouts: f64,
    pub acting: f64,
    pub env: f64,
    pub sac: f64,
    pub evaluation: f64,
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
/// epoch's first step).
#[derive(Debug, Clone)]
pub struct FixedScheduler {
    schedule: FixedSchedule,
    train_every: u32,
}

impl FixedScheduler {
    pub fn new(config: &MbpoConfig) -> Self {
        FixedScheduler { schedule: config.fixed.clone(), train_every: config.fixed_model_train_every.max(1) }
    }
}

impl Scheduler for FixedScheduler {
    fn initial_knobs(&self) -> Knobs {
        Knobs {
            real_ratio: self.schedule.real_ratio,
            policy_updates: self.schedule.policy_updates,
            rollout_length: self.schedule.rollout_length(0),
        }
    }

    fn before_step(&mut self, ctx: &StepContext, _: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        if ctx.step_in_epoch == 0 {
            knobs.rollout_length = self.schedule.rollout_length(ctx.epoch);
        }
        let step = ctx.epoch as u64 * ctx.epoch_length as u64 + ctx.step_in_epoch as u64;
        Ok(StepDecision { train_model: step.is_multiple_of(self.train_every as u64) })
    }

    fn after_epoch(&mut self, _: u32, _: f64, _: &EpochStats) -> Result<()> {
        Ok(())
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// All epochs ran (false: the stop flag ended it early).
    pub complete: bool,
    pub epochs: Vec<EpochStats>,
    pub env_steps: u64,
    pub failovers: u32,
}

/// The running training episode: its current observation, return so far, and the
/// transitions not yet stored (the path).
struct Episode {
    obs: Vec<f32>,
    ret: f64,
    path: Vec<Step>,
}

/// One real transition of the running path.
struct Step {
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: f32,
    next_obs: Vec<f32>,
    terminated: bool,
    logp: f32,
}

impl Episode {
    fn new(obs: Vec<f32>) -> Self {
        Episode { obs, ret: 0.0, path: Vec::new() }
    }
}

/// Per-epoch accumulators.
#[derive(Default)]
struct Tally {
    q_loss: f64,
    policy_loss: f64,
    alpha: f64,
    updates: u64,
    update_secs: f64,
    model_trainings: u32,
    model_epochs: u32,
    rollout_transitions: u64,
    episodes: u32,
    episode_returns: f64,
    failovers: u32,
    time: EpochTime,
}

/// The real-env side of a run: the env, its episode, counters.
struct Real<'a> {
    env: &'a mut dyn Env,
    spec: EnvSpec,
    episode: Episode,
    steps: u64,
    failovers: u32,
}

impl Real<'_> {
    /// Stores the running path's transitions (the path has ended).
    fn end_path(&mut self, agent: &mut Agent) -> Result<()> {
        for s in self.episode.path.drain(..) {
            agent.store(&s.obs, &s.act, s.reward, &s.next_obs, s.terminated, s.logp)?;
        }
        Ok(())
    }

    /// Resets, retrying while the env is lost.
    fn reset(&mut self, seed: Option<u64>, tally: &mut Tally) -> Result<()> {
        let mut tries = 0;
        loop {
            match self.env.reset(seed) {
                Ok(obs) => {
                    self.spec.check_obs(&obs)?;
                    self.episode = Episode::new(obs);
                    return Ok(());
                }
                Err(Error::EnvLost(reason)) if tries + 1 < RESET_TRIES => {
                    tries += 1;
                    self.failovers += 1;
                    tally.failovers += 1;
                    tracing::warn!(%reason, tries, "env lost on reset; retrying");
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// One real step with `action` (in [-1, 1]) of log-density `logp`; adds the transition to
    /// the path, and at the path's end stores the path and resets.
    fn step(&mut self, agent: &mut Agent, action: &[f32], logp: f32, tally: &mut Tally) -> Result<()> {
        let env_action = self.spec.scale_action(action)?;
        match self.env.step(&env_action) {
            Ok(t) => {
                t.check(&self.spec)?;
                self.steps += 1;
                self.episode.ret += t.reward as f64;
                let done = t.done();
                let obs = std::mem::replace(&mut self.episode.obs, t.obs.clone());
                let step = Step {
                    obs,
                    act: action.to_vec(),
                    reward: t.reward,
                    next_obs: t.obs,
                    terminated: t.terminated,
                    logp,
                };
                self.episode.path.push(step);
                if done || self.episode.path.len() >= MAX_PATH_LENGTH {
                    tally.episodes += 1;
                    tally.episode_returns += self.episode.ret;
                    self.end_path(agent)?;
                    self.reset(None, tally)
                } else {
                    Ok(())
                }
            }
            Err(Error::EnvLost(reason)) => {
                self.failovers += 1;
                tally.failovers += 1;
                tracing::warn!(%reason, steps = self.steps, "env lost; the path ends as truncated");
                self.end_path(agent)?;
                self.reset(None, tally)
            }
            Err(e) => Err(e),
        }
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
    let eval_episodes = agent.config().env.eval_episodes.max(1);
    let seed = agent.seed();
    let mut summary = RunSummary { complete: false, epochs: Vec::new(), env_steps: 0, failovers: 0 };
    let mut real = Real { env, spec, episode: Episode::new(Vec::new()), steps: start.env_steps, failovers: 0 };
    let mut tally = Tally::default();
    real.reset(Some(seed), &mut tally)?;

    let fresh = start.epoch == 0;
    // Exploration ends at the first path end that fills the buffer to the target (the
    // softlearning loop `while pool.size < n_initial_exploration_steps`).
    while fresh && agent.real_buffer().len() < mbpo.init_exploration_steps as usize {
        if stop.load(Ordering::Relaxed) {
            summary.env_steps = real.steps;
            summary.failovers = real.failovers;
            return Ok(summary);
        }
        let (action, logp) = agent.random_action();
        real.step(agent, &action, logp, &mut tally)?;
    }
    tracing::info!(steps = real.steps, "exploration done");
    if fresh && scheduler.warm_start() {
        let warm = Instant::now();
        match agent.train_model() {
            Ok(trained) => tracing::info!(
                model_loss = trained.model_loss,
                epochs = trained.epochs,
                "model trained before the first epoch"
            ),
            Err(Error::NotEnoughData { have, .. }) => tracing::debug!(have, "too little real data to train on"),
            Err(e) => return Err(e),
        }
        let mut failovers = 0;
        let eval_return = evaluate(agent, eval_envs, eval_episodes, seed.wrapping_add(1 << 32), &mut failovers)?;
        real.failovers += failovers;
        tracing::info!(eval_return, seconds = warm.elapsed().as_secs_f64(), "policy evaluated before the first epoch");
        scheduler.after_warm_start(eval_return)?;
    }

    let mut knobs = scheduler.initial_knobs();
    knobs.check()?;
    for epoch in start.epoch..n_epochs {
        let epoch_start = Instant::now();
        tally = Tally::default();
        for t in 0..mbpo.epoch_length {
            if stop.load(Ordering::Relaxed) {
                tracing::info!(epoch, step = t, "stop requested");
                summary.env_steps = real.steps;
                summary.failovers = real.failovers;
                return Ok(summary);
            }
            let ctx = StepContext {
                epoch,
                step_in_epoch: t,
                total_steps: real.steps,
                n_epochs,
                epoch_length: mbpo.epoch_length,
            };
            let mut clock = Instant::now();
            let mut lap = |slot: &mut f64| {
                let now = Instant::now();
                *slot += (now - clock).as_secs_f64();
                clock = now;
            };
            let decision = scheduler.before_step(&ctx, agent, &mut knobs)?;
            knobs.check()?;
            if t == 0 {
                agent.set_rollout_length(knobs.rollout_length)?;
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
            if t.is_multiple_of(mbpo.rollout_every) && agent.model_trained() {
                tally.rollout_transitions += agent.rollout()?.transitions as u64;
                lap(&mut tally.time.rollouts);
            }
            let (action, logp) = agent.act(&real.episode.obs)?;
            lap(&mut tally.time.acting);
            real.step(agent, &action, logp, &mut tally)?;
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
        }
        tally.time.sac = tally.update_secs;
        let train_secs = epoch_start.elapsed().as_secs_f64();
        let eval_seed = seed.wrapping_add(1 + epoch as u64 * 1000);
        let mut eval_failovers = 0;
        let eval_start = Instant::now();
        let eval_return = evaluate(agent, eval_envs, eval_episodes, eval_seed, &mut eval_failovers)?;
        tally.time.evaluation = eval_start.elapsed().as_secs_f64();
        tally.failovers += eval_failovers;
        real.failovers += eval_failovers;
        let per_update = |x: f64| x / tally.updates.max(1) as f64;
        let stats = EpochStats {
            epoch,
            env_steps: real.steps,
            eval_return,
            real_ratio: knobs.real_ratio,
            policy_updates: knobs.policy_updates,
            rollout_length: agent.rollout_length(),
            model_trainings: tally.model_trainings,
            model_epochs: tally.model_epochs,
            model_loss: agent.model_loss(),
            q_loss: per_update(tally.q_loss),
            policy_loss: per_update(tally.policy_loss),
            alpha: per_update(tally.alpha),
            sac_updates_per_sec: tally.updates as f64 / tally.update_secs.max(1e-9),
            env_steps_per_sec: mbpo.epoch_length as f64 / train_secs.max(1e-9),
            rollout_transitions: tally.rollout_transitions,
            episodes: tally.episodes,
            train_return: (tally.episodes > 0).then(|| tally.episode_returns / tally.episodes as f64),
            failovers: tally.failovers,
            seconds: epoch_start.elapsed().as_secs_f64(),
            time: tally.time,
        };
        tracing::info!(
            epoch,
            env_steps = stats.env_steps,
            eval_return,
            train_return = stats.train_return,
            real_ratio = stats.real_ratio,
            policy_updates = stats.policy_updates,
            rollout_length = stats.rollout_length,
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
        scheduler.after_epoch(epoch, eval_return, &stats)?;
        if epoch + 1 < n_epochs {
            scheduler.between_epochs(&stats, agent, &mut knobs)?;
            knobs.check()?;
        }
        summary.epochs.push(stats);
    }
    summary.complete = true;
    summary.env_steps = real.steps;
    summary.failovers = real.failovers;
    Ok(summary)
}

/// Mean return of `episodes` deterministic episodes on `envs`, run in rounds of at most
/// `envs.len()` parallel episodes; a round that loses an env is run again.
fn evaluate(agent: &Agent, envs: &mut dyn EnvSet, episodes: u32, seed: u64, failovers: &mut u32) -> Result<f64> {
    let mut returns = Vec::with_capacity(episodes as usize);
    let mut round = 0u64;
    let mut tries = 0;
    while returns.len() < episodes as usize {
        let want = (episodes as usize - returns.len()).min(envs.len());
        let round_seed = seed.wrapping_add(round * envs.len() as u64);
        match eval_round(agent, envs, want, round_seed) {
            Ok(r) => {
                returns.extend(r);
                round += 1;
                tries = 0;
            }
            Err(Error::EnvLost(reason)) if tries + 1 < EVAL_TRIES => {
                tries += 1;
                *failovers += 1;
                tracing::warn!(%reason, tries, "eval env lost; rerunning the round");
            }
            Err(e) => return Err(e),
        }
    }
    Ok(returns.iter().sum::<f64>() / returns.len() as f64)
}

/// One round: `want` episodes in envs `0..want`, stepped together until all are done.
fn eval_round(agent: &Agent, envs: &mut dyn EnvSet, want: usize, seed: u64) -> Result<Vec<f64>> {
    let spec = envs.spec().clone();
    let mut obs = envs.reset_all(Some(seed))?;
    Error::check_dim("reset_all observations", envs.len(), obs.len())?;
    for o in &obs {
        spec.check_obs(o)?;
    }
    let mut returns = vec![0.0; want];
    let mut running: Vec<usize> = (0..want).collect();
    let mut steps = 0;
    while !running.is_empty() {
        let flat: Vec<f32> = running.iter().flat_map(|&i| obs[i].iter().copied()).collect();
        let unit = agent.act_deterministic(&flat, running.len())?;
        let mut actions = Vec::with_capacity(unit.len());
        for a in unit.chunks(spec.act_dim) {
            actions.extend(spec.scale_action(a)?);
        }
        let out = envs.step_many(&running, &actions)?;
        Error::check_dim("step_many transitions", running.len(), out.len())?;
        steps += 1;
        let mut still = Vec::with_capacity(running.len());
        for (&i, t) in running.iter().zip(out) {
            t.check(&spec)?;
            returns[i] += t.reward as f64;
            if !t.done() && steps < EVAL_STEP_CAP {
                obs[i] = t.obs;
                still.push(i);
            }
        }
        running = still;
    }
    Ok(returns)
}
