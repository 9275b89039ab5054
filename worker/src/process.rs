//! The worker process (docs/ARCHITECTURE.md §2): join a run, take hyper-episodes from the
//! learner, run each as a whole MBPO instance against remote env servers, and
//! submit the trajectory until the learner acknowledges it.
//!
//! Each slot is a thread with its own MBPO instance. Nothing computed is
//! dropped because a peer was briefly away: assignment, hyper-action and
//! submission queries retry with backoff, and a trajectory is resubmitted
//! until it is acknowledged.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::keys::{Role, RunKeys};
use autombpo_proto::usage::Usage;
use autombpo_proto::*;
use tracing::{error, info, warn};
use zenoh::Wait;

use crate::checkpoint::{self, Checkpoints, SnapshotLink};
use crate::env_client::{wait_for_local_servers, EnvClient, RemoteEnv, RemoteEnvSet};
use crate::mbpo::compute::Kernels;
use crate::mbpo::{self, Agent, Compute, Env};
use crate::net::{open_local_session, open_session, query, QueryError};
use crate::schedulers::controller::{ActClient, ActOutcome, HyperScheduler};
use crate::schedulers::fixed::ReportingFixed;
use crate::schedulers::pbt::{self, PbtScheduler};
use crate::schedulers::record::{EpisodeRecord, EpisodeScheduler, MetricsSink, Superseded};

/// Everything the worker process needs.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    pub id: String,
    pub run: String,
    pub zenoh: ZenohArgs,
    pub slots: u32,
    pub device: String,
    /// libtorch threads for the whole process, split between slots (0: libtorch's default).
    pub threads: usize,
    /// Keep IEEE subnormals in Adam's CPU pass instead of treating them as zero.
    pub exact_subnormals: bool,
    /// Whose kernels run SAC and the model's training products.
    pub kernels: Kernels,
    pub env_timeout: Duration,
    /// How long a lost env waits for an env server to be reachable again.
    pub reconnect_window: Duration,
    /// Endpoints of env servers on this host, linked to directly ([`open_local_session`]).
    pub local_env: Vec<String>,
    pub act_timeout: Duration,
    /// Act attempts per hyper-step before going on without an answer.
    pub act_tries: u32,
    /// Stop after this many episodes per slot (0: until the learner says the run is over).
    pub max_episodes: u32,
}

struct Ctx {
    settings: WorkerSettings,
    keys: RunKeys,
    session: zenoh::Session,
    /// The router-free session to this host's env servers (`--local-env`).
    local: Option<zenoh::Session>,
    stop: Arc<AtomicBool>,
}

/// How long a starting worker waits for the env servers beside it (started at the same time by a
/// recipe) before it goes on without them.
const LOCAL_ENV_WAIT: Duration = Duration::from_secs(30);

/// Runs the worker until the learner reports the run finished or `stop` is set.
pub fn run(settings: WorkerSettings, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    keys::validate_chunk("worker id", &settings.id)?;
    let keys = RunKeys::new(&settings.run)?;
    let session = open_session(&settings.zenoh)?;
    let local = open_local_session(&settings.local_env)?;
    if let Some(local) = &local {
        let expected = settings.local_env.len();
        let seen = wait_for_local_servers(local, expected, LOCAL_ENV_WAIT, &stop);
        if seen < expected {
            warn!(seen, expected, "not every --local-env server is up yet; the others are used until they are");
        }
    }
    let token = session
        .liveliness()
        .declare_token(keys.alive(Role::Worker, &settings.id))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    let slots = settings.slots.max(1);
    let ctx = Arc::new(Ctx { settings, keys, session: session.clone(), local: local.clone(), stop });
    info!(worker = %ctx.settings.id, run = %ctx.settings.run, slots, "worker joined");
    let handles: Vec<_> = (0..slots)
        .map(|slot| {
            let ctx = ctx.clone();
            std::thread::Builder::new().name(format!("slot{slot}")).spawn(move || slot_loop(&ctx, slot))
        })
        .collect::<Result<_, _>>()?;
    for handle in handles {
        if handle.join().is_err() {
            error!("a slot thread panicked");
        }
    }
    drop(token);
    if let Some(local) = local {
        local.close().wait().map_err(|e| anyhow::anyhow!("closing the local session: {e}"))?;
    }
    session.close().wait().map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    match Usage::of_self() {
        Some(u) => info!(
            worker = %ctx.settings.id,
            cpu_secs = u.cpu_secs_rounded(),
            peak_rss_mib = u.peak_rss_mib_rounded(),
            "worker done"
        ),
        None => info!(worker = %ctx.settings.id, "worker done"),
    }
    Ok(())
}

fn stopped(ctx: &Ctx) -> bool {
    ctx.stop.load(Ordering::Relaxed)
}

/// Sleeps `d` in small steps, returning early when stopped.
fn sleep_unless_stopped(ctx: &Ctx, d: Duration) {
    let until = Instant::now() + d;
    while Instant::now() < until && !stopped(ctx) {
        std::thread::sleep(Duration::from_millis(50).min(until - Instant::now()));
    }
}

fn slot_loop(ctx: &Ctx, slot: u32) {
    let mut episodes = 0;
    // After a failed episode the slot asks again (the learner then hands the episode out anew),
    // after a pause that grows while episodes keep failing: a failure that repeats itself costs
    // a retry every few seconds, not a busy loop.
    let mut after_failure = Backoff::new();
    while !stopped(ctx) {
        let Some(assignment) = next_assignment(ctx, slot) else { break };
        let episode = assignment.episode;
        match run_episode(ctx, slot, &assignment) {
            Ok(Some(trajectory)) => {
                submit_until_acked(ctx, trajectory);
                after_failure = Backoff::new();
            }
            Ok(None) => info!(episode, "episode abandoned: another attempt superseded it"),
            Err(e) if stopped(ctx) => info!(episode, error = %e, "stopped mid-episode; the learner hands it out again"),
            Err(e) => {
                let report = FailureReport {
                    episode,
                    attempt: assignment.attempt,
                    worker: ctx.settings.id.clone(),
                    slot,
                    fatal: is_fatal(&e),
                    message: format!("{e:#}"),
                };
                match report_failure(ctx, &report) {
                    Some(ack) if ack.run_stopped => {
                        error!(episode, error = %e, fatal = report.fatal, "episode failed; the learner stopped the run")
                    }
                    Some(ack) => {
                        error!(episode, error = %e, alike = ack.alike, "episode failed; the learner hands it out again");
                        sleep_unless_stopped(ctx, after_failure.next());
                    }
                    None => {
                        error!(episode, error = %e, "episode failed; the learner hands it out again when this slot asks");
                        sleep_unless_stopped(ctx, after_failure.next());
                    }
                }
            }
        }
        episodes += 1;
        if ctx.settings.max_episodes > 0 && episodes >= ctx.settings.max_episodes {
            break;
        }
    }
}

/// Whether no other attempt of the episode can succeed: an env server refused to make the run's
/// env, which every server of the run would answer alike (docs/YOUR_ENV.md).
fn is_fatal(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| matches!(cause.downcast_ref::<mbpo::Error>(), Some(mbpo::Error::EnvRefused { .. })))
}

/// Report attempts of a failed episode before the slot goes on without the learner's answer.
const REPORT_TRIES: u32 = 3;

/// Tells the learner why the slot's episode failed; `None` when it did not answer (it then
/// re-queues the episode, uncounted, when the slot asks for another) or no longer runs it.
fn report_failure(ctx: &Ctx, report: &FailureReport) -> Option<FailureAck> {
    let mut backoff = Backoff::new();
    for attempt in 0..REPORT_TRIES {
        match query::<_, FailureAck>(&ctx.session, &ctx.keys.failure(), report, ctx.settings.act_timeout) {
            Ok(ack) => return Some(ack),
            Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::NotAssigned => {
                info!(episode = report.episode, %reply, "the learner no longer runs this attempt");
                return None;
            }
            Err(e) => {
                warn!(episode = report.episode, attempt, error = %e, "failure report not acknowledged");
                if attempt + 1 < REPORT_TRIES {
                    sleep_unless_stopped(ctx, backoff.next());
                }
            }
        }
    }
    None
}

fn next_assignment(ctx: &Ctx, slot: u32) -> Option<Assignment> {
    let request = AssignRequest { worker: ctx.settings.id.clone(), slot };
    let mut backoff = Backoff::new();
    while !stopped(ctx) {
        match query::<_, AssignReply>(&ctx.session, &ctx.keys.assign(), &request, ctx.settings.act_timeout) {
            Ok(AssignReply::Assigned(a)) => {
                info!(episode = a.episode, mode = ?a.mode, env = %a.config.env.name, seed = a.seed, "assignment");
                return Some(*a);
            }
            Ok(AssignReply::Finished) => {
                info!("the learner says the run is over");
                return None;
            }
            Ok(AssignReply::Wait { retry_after_ms }) => {
                sleep_unless_stopped(ctx, Duration::from_millis(retry_after_ms.clamp(50, 10_000) as u64));
            }
            // The run stopped on an episode that cannot run: the reply says why.
            Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::Closed => {
                error!(reason = %reply.message, "the learner stopped the run");
                return None;
            }
            Err(e) => {
                warn!(error = %e, "no assignment yet");
                sleep_unless_stopped(ctx, backoff.next());
            }
        }
    }
    None
}

/// Exponential backoff from 200 ms to 5 s.
struct Backoff(Duration);

impl Backoff {
    fn new() -> Self {
        Backoff(Duration::from_millis(200))
    }

    fn next(&mut self) -> Duration {
        let d = self.0;
        self.0 = (self.0 * 2).min(Duration::from_secs(5));
        d
    }
}

fn metrics_sink(ctx: &Ctx, n_epochs: u32) -> MetricsSink {
    let session = ctx.session.clone();
    let key = ctx.keys.metrics(Role::Worker, &ctx.settings.id);
    let run = ctx.settings.run.clone();
    let source = ctx.settings.id.clone();
    Box::new(move |mut record: MetricsRecord| {
        record.run = run.clone();
        record.source = source.clone();
        if record.event == "epoch" {
            if let (Some(epoch), Some(secs)) =
                (record.values.get("charts/epoch").copied(), record.values.get("perf/epoch_seconds").copied())
            {
                let eta = (n_epochs as f64 - epoch - 1.0).max(0.0) * secs;
                record.values.insert("perf/eta_seconds".into(), eta);
            }
        }
        if let Err(e) = session.put(&key, record.to_json()).wait() {
            warn!(error = %e, "metrics put failed");
        }
    })
}

struct ZenohActClient {
    session: zenoh::Session,
    key: String,
    timeout: Duration,
    tries: u32,
}

impl ZenohActClient {
    /// The learner's act queryable, with the worker's timeout and tries.
    fn of(ctx: &Ctx) -> Self {
        ZenohActClient {
            session: ctx.session.clone(),
            key: ctx.keys.act(),
            timeout: ctx.settings.act_timeout,
            tries: ctx.settings.act_tries,
        }
    }
}

impl ActClient for ZenohActClient {
    fn act(&mut self, request: &ActRequest) -> ActOutcome {
        let mut backoff = Backoff::new();
        for attempt in 0..self.tries.max(1) {
            match query::<_, ActReply>(&self.session, &self.key, request, self.timeout) {
                Ok(reply) => return ActOutcome::Answered(reply),
                Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::NotAssigned => {
                    return ActOutcome::Superseded(reply.message)
                }
                Err(e) => {
                    warn!(attempt, error = %e, "no hyper-action");
                    if attempt + 1 < self.tries {
                        std::thread::sleep(backoff.next());
                    }
                }
            }
        }
        ActOutcome::Unanswered
    }
}

/// Makes the training env, waiting (with backoff) for an env server to appear.
fn make_env(ctx: &Ctx, client: &Arc<EnvClient>, name: &str) -> anyhow::Result<RemoteEnv> {
    let mut backoff = Backoff::new();
    loop {
        match RemoteEnv::make(client.clone(), name) {
            Ok(env) => return Ok(env),
            Err(mbpo::Error::EnvLost(why)) if !stopped(ctx) => {
                warn!(env = name, why, "no env server yet");
                sleep_unless_stopped(ctx, backoff.next());
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Runs one hyper-episode; `None` when it was superseded.
fn run_episode(ctx: &Ctx, slot: u32, a: &Assignment) -> anyhow::Result<Option<Trajectory>> {
    let config = &a.config;
    config.validate()?;
    let client_id = format!("{}/{slot}", ctx.settings.id);
    let client = EnvClient::new(
        ctx.session.clone(),
        &client_id,
        ctx.settings.env_timeout,
        ctx.settings.reconnect_window,
        ctx.local.clone(),
        ctx.stop.clone(),
    );
    let mut env = make_env(ctx, &client, &config.env.name)?;
    let mut eval = RemoteEnvSet::make(client.clone(), &config.env.name, config.env.eval_episodes as usize, env.spec())?;
    let mut agent = new_agent(ctx, a, env.spec())?;
    let tags = episode_tags(a, slot);
    let sink = metrics_sink(ctx, a.n_epochs);
    let started = Instant::now();
    let snapshots = SnapshotLink {
        session: ctx.session.clone(),
        key: ctx.keys.snapshot(),
        timeout: ctx.settings.act_timeout.max(SUBMIT_TIMEOUT),
        chunk_bytes: config.pbt.chunk_bytes as usize,
        stop: ctx.stop.clone(),
    };
    // A re-assigned plain-MBPO run or PBT member goes on from its newest snapshot, when the
    // learner keeps one (long runs store them every `checkpoint_every` epochs).
    let resumed = match a.mode {
        RunMode::Fixed | RunMode::Pbt => checkpoint::resume(&snapshots, &mut agent, a.episode)?,
        RunMode::Train | RunMode::Eval => None,
    };
    let (start, history) = match &resumed {
        Some(r) => (r.start, r.epoch_returns.clone()),
        None => (mbpo::RunStart::FRESH, Vec::new()),
    };
    let mut scheduler: Box<dyn EpisodeScheduler> = match a.mode {
        RunMode::Fixed => {
            let checkpoints =
                Checkpoints::new(snapshots, a.episode, a.attempt, config.mbpo.checkpoint_every, history.clone());
            Box::new(ReportingFixed::new(config, sink, tags, checkpoints))
        }
        RunMode::Train | RunMode::Eval => {
            let act = ZenohActClient::of(ctx);
            Box::new(
                HyperScheduler::new(config, a.episode, a.attempt, a.baseline.0.clone(), Box::new(act), sink)
                    .with_tags(tags),
            )
        }
        RunMode::Pbt => {
            let knobs = match &resumed {
                Some(r) => pbt::knobs_of(&r.state)?,
                None => pbt::assigned_knobs(config),
            };
            let checkpoints = Checkpoints::new(snapshots, a.episode, a.attempt, 0, history.clone());
            Box::new(PbtScheduler::new(knobs, a, ctx.keys.pbt(), ctx.settings.act_timeout, checkpoints, sink, tags))
        }
    };
    let summary = mbpo::run_from(&mut agent, &mut env, &mut eval, &mut *scheduler, start, a.n_epochs, &ctx.stop);
    let EpisodeRecord { steps, model_errors } = scheduler.finish();
    let summary = match summary {
        Ok(summary) => summary,
        Err(mbpo::Error::Scheduler(e)) if e.downcast_ref::<Superseded>().is_some() => return Ok(None),
        Err(e) => return Err(e.into()),
    };
    info!(
        episode = a.episode,
        complete = summary.complete,
        env_steps = summary.env_steps,
        secs = started.elapsed().as_secs_f64(),
        "episode done"
    );
    let epoch_returns = history.iter().copied().chain(summary.epochs.iter().map(|e| e.eval_return as f32)).collect();
    Ok(Some(Trajectory {
        run: a.run.clone(),
        episode: a.episode,
        attempt: a.attempt,
        worker: client_id,
        mode: a.mode,
        env: config.env.name.clone(),
        seed: a.seed,
        complete: summary.complete,
        steps,
        epoch_returns: F32s(epoch_returns),
        env_failovers: summary.failovers.max(client.failovers()),
        model_errors: F32s(model_errors),
    }))
}

/// The episode's MBPO instance, with this slot's share of the worker's CPU threads.
fn new_agent(ctx: &Ctx, a: &Assignment, spec: &mbpo::EnvSpec) -> anyhow::Result<Agent> {
    let threads =
        if ctx.settings.threads == 0 { 0 } else { (ctx.settings.threads / ctx.settings.slots.max(1) as usize).max(1) };
    let compute = Compute::new(&ctx.settings.device, threads)?
        .exact_subnormals(ctx.settings.exact_subnormals)
        .kernels(ctx.settings.kernels);
    Ok(Agent::new(&a.config, spec.obs_dim, spec.act_dim, &a.config.env.name, compute, a.seed)?)
}

/// The tags of every metrics record of the episode.
fn episode_tags(a: &Assignment, slot: u32) -> Vec<(String, String)> {
    vec![
        ("env".to_string(), a.config.env.name.clone()),
        ("mode".to_string(), format!("{:?}", a.mode).to_lowercase()),
        ("slot".to_string(), slot.to_string()),
        ("episode".to_string(), a.episode.to_string()),
        ("attempt".to_string(), a.attempt.to_string()),
        ("n_epochs".to_string(), a.n_epochs.to_string()),
    ]
}

/// How long a stopping worker keeps trying to hand in its trajectory.
const STOP_SUBMIT_GRACE: Duration = Duration::from_secs(10);

fn submit_until_acked(ctx: &Ctx, trajectory: Trajectory) {
    let request = SubmitRequest { trajectory };
    let episode = request.trajectory.episode;
    let mut backoff = Backoff::new();
    let mut stop_deadline: Option<Instant> = None;
    loop {
        match query::<_, SubmitAck>(
            &ctx.session,
            &ctx.keys.submit(),
            &request,
            ctx.settings.act_timeout.max(SUBMIT_TIMEOUT),
        ) {
            Ok(ack) => {
                info!(episode, status = ?ack.status, "trajectory acknowledged");
                return;
            }
            Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::NotAssigned => {
                warn!(episode, %reply, "the learner does not know this episode; dropping the trajectory");
                return;
            }
            Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::InvalidArgument => {
                warn!(episode, %reply, "the learner refused the trajectory's values; dropping it");
                return;
            }
            Err(e) => warn!(episode, error = %e, "submission not acknowledged; retrying"),
        }
        if stopped(ctx) {
            let deadline = *stop_deadline.get_or_insert_with(|| Instant::now() + STOP_SUBMIT_GRACE);
            if Instant::now() > deadline {
                warn!(episode, "stopping without an acknowledgement");
                return;
            }
            std::thread::sleep(Duration::from_millis(500));
        } else {
            std::thread::sleep(backoff.next());
        }
    }
}

/// Persisting a long trajectory takes the learner longer than answering an act query.
const SUBMIT_TIMEOUT: Duration = Duration::from_secs(20);
