//! The step-level agent and the driver: reproducibility, the fixed schedule, the stop flag,
//! lost envs, typed errors on bad input, the hyper-state measurements.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use autombpo_proto::config::{ObsBound, RunConfig, TerminationConfig, TerminationRule};
use autombpo_proto::{ActReply, ActRequest, ControllerAction, Knob};
use autombpo_worker::mbpo::agent::pool_capacity;
use autombpo_worker::mbpo::Env;
use autombpo_worker::mbpo::{
    driver, Agent, Compute, EnvSpec, EpochStats, Error, Knobs, LocalEnvSet, Result, Scheduler, StepContext,
    StepDecision, Transition,
};
use autombpo_worker::schedulers::controller::{ActClient, ActOutcome, HyperScheduler};
use autombpo_worker::schedulers::fixed::FixedScheduler;
use common::{tiny_config as tiny, Pendulum};

fn agent(config: &RunConfig, seed: u64) -> Agent {
    Agent::new(config, 3, 1, "Pendulum-v1", Compute::cpu(1), seed).unwrap()
}

fn eval_set() -> LocalEnvSet<Pendulum> {
    LocalEnvSet::new(vec![Pendulum::new(), Pendulum::new()]).unwrap()
}

/// Stores `n` random-action Pendulum transitions.
fn fill(agent: &mut Agent, n: usize) {
    let mut env = Pendulum::new();
    let mut obs = env.reset(Some(3)).unwrap();
    for _ in 0..n {
        let (a, logp) = agent.random_action();
        let t = env.step(&env.spec().scale_action(&a).unwrap()).unwrap();
        agent.store(&obs, &a, t.reward, &t.obs, t.terminated, logp).unwrap();
        obs = if t.done() { env.reset(None).unwrap() } else { t.obs };
    }
}

#[test]
fn same_seed_gives_the_same_first_sac_update() {
    let config = tiny();
    let run = |seed| {
        let mut a = agent(&config, seed);
        fill(&mut a, 100);
        let stats = a.update_policy(1.0).unwrap();
        let act = a.act(&[1.0, 0.0, 0.5]).unwrap();
        (stats, act)
    };
    let (first, second, other) = (run(5), run(5), run(6));
    assert_eq!(first, second);
    assert_ne!(first.0, other.0);
}

#[test]
fn fixed_schedule_ramps_k_and_the_driver_resizes_the_pool() {
    let config = tiny();
    let mut scheduler = FixedScheduler::new(&config.mbpo);
    let mut probe = agent(&config, 0);
    let mut knobs = scheduler.initial_knobs();
    assert_eq!(knobs, Knobs::with(&[(Knob::Ratio, 0.5), (Knob::Policy, 1.0), (Knob::Rollout, 1.0)]));
    let mut ks = Vec::new();
    let mut trainings = 0;
    for epoch in 0..6 {
        for step in 0..40 {
            let ctx = StepContext { epoch, step_in_epoch: step, total_steps: 0, n_epochs: 6, epoch_length: 40 };
            trainings += u32::from(scheduler.before_step(&ctx, &mut probe, &mut knobs).unwrap().train_model);
            if step == 0 {
                ks.push(knobs.rollout_length);
            }
        }
    }
    assert_eq!(ks, vec![1, 1, 2, 3, 4, 4]);
    assert_eq!(trainings, 6);

    let mut a = agent(&config, 1);
    let mut scheduler = FixedScheduler::new(&config.mbpo);
    let summary =
        driver::run(&mut a, &mut Pendulum::new(), &mut eval_set(), &mut scheduler, 6, &AtomicBool::new(false)).unwrap();
    assert!(summary.complete);
    assert_eq!(summary.epochs.iter().map(|e| e.knobs.rollout_length).collect::<Vec<_>>(), ks);
    assert!(summary.epochs.iter().all(|e| e.model_trainings == 1 && e.model_epochs >= 1 && e.rollout_transitions > 0));
    assert_eq!(a.model_pool().capacity(), pool_capacity(&config, 4));
    assert_eq!(pool_capacity(&config, 4), 50 * 4 * 2);
    // Exploration ends at the first path end past 60 transitions: one whole 200-step episode.
    // Then 6 × 40 steps, of which the buffer holds the finished path (steps 200..400).
    assert_eq!(summary.env_steps, 200 + 6 * 40);
    assert_eq!(a.real_buffer().len(), 2 * Pendulum::MAX_STEPS as usize, "the unfinished path is not stored");
    assert_eq!(a.sac_updates(), 6 * 40);
    assert!(summary.epochs.iter().all(|e| e.eval_return.is_finite() && e.model_loss.is_some()));
}

/// Sets the stop flag at epoch 1, step 10.
struct StopAt<'a> {
    inner: FixedScheduler,
    stop: &'a AtomicBool,
}

impl Scheduler for StopAt<'_> {
    fn initial_knobs(&self) -> Knobs {
        self.inner.initial_knobs()
    }
    fn before_step(&mut self, ctx: &StepContext, agent: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        if ctx.epoch == 1 && ctx.step_in_epoch == 9 {
            self.stop.store(true, Ordering::Relaxed);
        }
        self.inner.before_step(ctx, agent, knobs)
    }
    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> Result<()> {
        self.inner.after_epoch(epoch, eval_return, stats)
    }
}

#[test]
fn stop_flag_ends_the_run_incomplete() {
    let config = tiny();
    let stop = AtomicBool::new(false);
    let mut scheduler = StopAt { inner: FixedScheduler::new(&config.mbpo), stop: &stop };
    let mut a = agent(&config, 2);
    let summary = driver::run(&mut a, &mut Pendulum::new(), &mut eval_set(), &mut scheduler, 5, &stop).unwrap();
    assert!(!summary.complete);
    assert_eq!(summary.epochs.len(), 1);
    assert_eq!(summary.env_steps, 200 + 40 + 10);
}

/// Pendulum that loses itself on its `lose_at`-th step call and returns NaN on `nan_at`.
struct Flaky {
    inner: Pendulum,
    calls: u32,
    resets: u32,
    lose_at: u32,
    nan_at: u32,
}

impl Env for Flaky {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        self.resets += 1;
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Transition> {
        self.calls += 1;
        if self.calls == self.lose_at {
            return Err(Error::EnvLost("server went away".into()));
        }
        let mut t = self.inner.step(action)?;
        if self.calls == self.nan_at {
            t.obs[1] = f32::NAN;
        }
        Ok(t)
    }
}

#[test]
fn lost_env_ends_the_episode_and_the_run_goes_on() {
    let config = tiny();
    let mut env = Flaky { inner: Pendulum::new(), calls: 0, resets: 0, lose_at: 25, nan_at: 0 };
    let mut a = agent(&config, 3);
    let mut scheduler = FixedScheduler::new(&config.mbpo);
    let summary = driver::run(&mut a, &mut env, &mut eval_set(), &mut scheduler, 1, &AtomicBool::new(false)).unwrap();
    assert!(summary.complete);
    assert_eq!(summary.failovers, 1);
    // The loss ends the first path after 24 steps (stored, as truncated); exploration goes on to
    // the end of the next, whole path, then one epoch of 40 steps on a new path.
    assert_eq!(summary.env_steps, 24 + 200 + 40);
    assert_eq!(a.real_buffer().len(), 24 + 200);
    assert_eq!(env.resets, 3, "the initial reset, the one after the loss, the one after the 200-step path");
}

#[test]
fn bad_inputs_are_typed_errors() {
    let config = tiny();
    let mut a = agent(&config, 4);
    assert!(matches!(a.act(&[0.0, 1.0]), Err(Error::Dim { .. })));
    assert!(matches!(a.act(&[0.0, f32::NAN, 1.0]), Err(Error::NonFinite { .. })));
    assert!(matches!(a.store(&[0.0; 3], &[0.0, 0.0], 0.0, &[0.0; 3], false, 0.0), Err(Error::Dim { .. })));
    assert!(matches!(a.rollout(1), Err(Error::Invalid { .. })));
    assert!(matches!(a.rollout(0), Err(Error::Invalid { .. })));
    assert!(matches!(a.update_policy(0.5), Err(Error::NotEnoughData { .. })));
    assert!(matches!(Agent::new(&config, 3, 1, "CartPole-v1", Compute::cpu(1), 0), Err(Error::UnknownEnv(_))));
    let mut declared = config.clone();
    declared.env.termination =
        TerminationConfig { rule: TerminationRule::Bounds, bounds: vec![ObsBound::open(3, -1.0, 1.0)] };
    let mismatch = Agent::new(&declared, 3, 1, "Mine", Compute::cpu(1), 0);
    assert!(
        matches!(&mismatch, Err(Error::Invalid { field, .. }) if field == "env.termination.bounds"),
        "{mismatch:?}"
    );

    let mut env = Flaky { inner: Pendulum::new(), calls: 0, resets: 0, lose_at: 0, nan_at: 7 };
    let mut scheduler = FixedScheduler::new(&config.mbpo);
    let out = driver::run(&mut a, &mut env, &mut eval_set(), &mut scheduler, 1, &AtomicBool::new(false));
    assert!(matches!(out, Err(Error::NonFinite { what: "observation" })), "{out:?}");

    let bad_knobs = Knobs::with(&[(Knob::Ratio, 1.5), (Knob::Policy, 1.0), (Knob::Rollout, 1.0)]);
    struct Bad(Knobs);
    impl Scheduler for Bad {
        fn initial_knobs(&self) -> Knobs {
            self.0
        }
        fn before_step(&mut self, _: &StepContext, _: &mut Agent, _: &mut Knobs) -> Result<StepDecision> {
            Ok(StepDecision::default())
        }
        fn after_epoch(&mut self, _: u32, _: f64, _: &EpochStats) -> Result<()> {
            Ok(())
        }
    }
    let mut b = agent(&config, 4);
    let out =
        driver::run(&mut b, &mut Pendulum::new(), &mut eval_set(), &mut Bad(bad_knobs), 1, &AtomicBool::new(false));
    assert!(matches!(out, Err(Error::Invalid { .. })), "{out:?}");
}

#[test]
fn hyper_state_measurements() {
    let config = tiny();
    let mut a = agent(&config, 8);
    assert_eq!(a.model_loss(), None);
    fill(&mut a, 150);
    // Exploration actions were uniform (density 1/2 on [-1, 1]); the fresh policy differs.
    let shift_uniform = a.policy_shift().unwrap();
    assert!(shift_uniform > 0.0 && shift_uniform <= config.hyper.policy_shift_clip as f64);
    // Transitions collected by the current policy: π_old = π_new.
    let mut env = Pendulum::new();
    let mut obs = env.reset(Some(9)).unwrap();
    for _ in 0..120 {
        let (act, logp) = a.act(&obs).unwrap();
        let t = env.step(&env.spec().scale_action(&act).unwrap()).unwrap();
        a.store(&obs, &act, t.reward, &t.obs, t.terminated, logp).unwrap();
        obs = t.obs;
    }
    assert!(a.policy_shift().unwrap().abs() < 1e-6);
    a.update_policy(1.0).unwrap();
    a.update_policy(1.0).unwrap();
    assert!(a.policy_shift().unwrap() > 0.0);

    let stats = a.train_model().unwrap().clone();
    assert_eq!(a.model_loss(), Some(stats.model_loss));
    assert_eq!(stats.train_samples + stats.holdout_samples, 270);
    let before = a.value_loss(0.5).unwrap();
    assert!(before.is_finite() && before >= 0.0);
    a.rollout(1).unwrap();
    let mixed = a.value_loss(0.05).unwrap();
    assert!(mixed.is_finite() && mixed >= 0.0);
}

/// Pendulum whose episodes end after a length drawn from the reset seed (19–73 steps), so that
/// evaluation envs finish at different times.
struct Uneven {
    inner: Pendulum,
    len: u32,
    t: u32,
}

impl Env for Uneven {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        if let Some(seed) = seed {
            self.len = 19 + (seed % 7) as u32 * 9;
        }
        self.t = 0;
        self.inner.reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<Transition> {
        let mut t = self.inner.step(action)?;
        self.t += 1;
        t.truncated = self.t >= self.len;
        Ok(t)
    }
}

#[test]
fn evaluation_rounds_give_each_episode_its_own_return() {
    let mut config = tiny();
    config.env.eval_episodes = 5;
    let eval_return = |envs: usize| {
        let mut a = agent(&config, 4);
        let mut scheduler = FixedScheduler::new(&config.mbpo);
        let mut eval =
            LocalEnvSet::new((0..envs).map(|_| Uneven { inner: Pendulum::new(), len: 0, t: 0 }).collect()).unwrap();
        let summary =
            driver::run(&mut a, &mut Pendulum::new(), &mut eval, &mut scheduler, 1, &AtomicBool::new(false)).unwrap();
        summary.epochs[0].eval_return
    };
    // Five envs run the five episodes together, finishing at different steps; one env runs the
    // same seeds one episode at a time, three envs in a round of three and one of two. (The
    // policy's batched matmul rounds differently for other batch sizes: equal to 1e-6.)
    let together = eval_return(5);
    assert!(together.is_finite());
    for rounds in [eval_return(1), eval_return(3)] {
        assert!((together - rounds).abs() <= 1e-6 * together.abs(), "{together} together, {rounds} in rounds");
    }
}

/// Watches the real buffer before every step of a plain-MBPO run.
struct BufferWatch {
    inner: FixedScheduler,
    seen: Vec<(u64, usize)>,
}

impl Scheduler for BufferWatch {
    fn initial_knobs(&self) -> Knobs {
        self.inner.initial_knobs()
    }
    fn before_step(&mut self, ctx: &StepContext, agent: &mut Agent, knobs: &mut Knobs) -> Result<StepDecision> {
        self.seen.push((ctx.total_steps, agent.real_buffer().len()));
        self.inner.before_step(ctx, agent, knobs)
    }
    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> Result<()> {
        self.inner.after_epoch(epoch, eval_return, stats)
    }
}

/// Softlearning's sampler adds whole paths: the buffer grows only when an episode ends
/// (Pendulum truncates at 200 steps), never step by step.
#[test]
fn real_transitions_enter_the_buffer_when_their_path_ends() {
    let config = tiny();
    let mut scheduler = BufferWatch { inner: FixedScheduler::new(&config.mbpo), seen: Vec::new() };
    let mut a = agent(&config, 9);
    driver::run(&mut a, &mut Pendulum::new(), &mut eval_set(), &mut scheduler, 6, &AtomicBool::new(false)).unwrap();
    for &(steps, stored) in &scheduler.seen {
        let finished_paths = steps as usize / Pendulum::MAX_STEPS as usize;
        assert_eq!(stored, finished_paths * Pendulum::MAX_STEPS as usize, "after {steps} steps");
    }
    assert_eq!(scheduler.seen.first(), Some(&(200, 200)));
    assert_eq!(scheduler.seen.last(), Some(&(439, 400)));
}

#[test]
fn exploration_log_prob_is_the_authors_uniform_policy_one() {
    let mut a = Agent::new(&tiny(), 3, 3, "Pendulum-v1", Compute::cpu(1), 0).unwrap();
    let (action, logp) = a.random_action();
    assert_eq!(action.len(), 3);
    assert_eq!(logp, -std::f32::consts::LN_2, "log(1/2) for any action dimension");
}

/// Answers every hyper-state with "skip the model training, keep β", keeping the requests.
struct Recorder(Arc<Mutex<Vec<ActRequest>>>);

impl ActClient for Recorder {
    fn act(&mut self, request: &ActRequest) -> ActOutcome {
        self.0.lock().unwrap().push(request.clone());
        let keep = ControllerAction { heads: vec![0, 1], logps: vec![-0.7, -1.1] };
        ActOutcome::Answered(ActReply { actions: vec![keep], policy_version: 1 })
    }
}

/// The AutoMBPO code trains the model and evaluates the policy after exploration, before the
/// first epoch: the first hyper-state carries that model loss and that return.
#[test]
fn autombpo_trains_the_model_and_evaluates_before_the_first_epoch() {
    let mut config = tiny();
    config.hyper.hyper_step = 20;
    let requests = Arc::new(Mutex::new(Vec::new()));
    let client = Box::new(Recorder(requests.clone()));
    let sink = Box::new(|_: autombpo_proto::MetricsRecord| {});
    let mut scheduler = HyperScheduler::new(&config, 0, 1, vec![0.0], client, sink);
    let mut a = agent(&config, 6);
    driver::run(&mut a, &mut Pendulum::new(), &mut eval_set(), &mut scheduler, 1, &AtomicBool::new(false)).unwrap();
    let requests = requests.lock().unwrap();
    assert_eq!(requests.len(), 2, "two hyper-steps in a 40-step epoch");
    // [progress, model loss, value loss, policy shift, return, β]
    let first = &requests[0].states[0].0;
    assert!(first[1] > 0.0, "the warm-start model's holdout loss: {first:?}");
    assert!(first[4] < 0.0, "the untrained policy's (negative) Pendulum return: {first:?}");
    assert_eq!(a.model_trainings(), 1, "trained once before the epoch; the controller skipped after");
    // The first value loss is on one SAC batch of real data: no rollout has run yet.
    assert!(first[2] > 0.0 && first[2].is_finite());
}
