//! The learner process: Zenoh queryables for assign / act / submit, worker
//! liveliness tracking, stage-end PPO updates and checkpoints (docs/ARCHITECTURE.md §2, §6).
//!
//! The controller lives on one policy thread: act queries that arrive together
//! are answered from one forward pass, and PPO updates run between stages on
//! the same thread, so no lock guards the tensors.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

use autombpo_proto::codec::{self, decode_with_limit, error_for};
use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::keys::{self, Role, RunKeys};
use autombpo_proto::*;
use tokio::sync::oneshot;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};
use zenoh::query::Query;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::controller::{HyperController, PpoStats, Sample};
use crate::coordinator::{Coordinator, Plan, Verdict};
use crate::error::{Error, Result};
use crate::pbt::{ChunkError, Population, SnapshotStore};
use crate::ror::{transitions_of, Transition};
use crate::store::{read_baseline, write_atomic, Baseline, RunDir, RunState, StageRecord};
use autombpo_proto::config::Algorithm;

/// Everything the learner process needs, resolved from the CLI.
#[derive(Debug, Clone)]
pub struct LearnerSettings {
    pub run: String,
    pub id: String,
    pub run_dir: PathBuf,
    pub config: RunConfig,
    pub plan: Plan,
    pub zenoh: ZenohArgs,
    /// Reward baseline file: read by train and eval, written by the baseline plan
    /// (default: `<run-dir>/baseline.json`).
    pub baseline: Option<PathBuf>,
    /// Controller to load before serving (eval, or a transfer).
    pub controller: Option<PathBuf>,
    /// Controllers of an earlier run that lead this run's and are not trained (staged scheme).
    pub pretrained: Option<Pretrained>,
    pub resume: bool,
    /// Start over in a run dir that already holds a run (refused without it).
    pub force: bool,
    pub seed: u64,
    pub max_payload: usize,
    /// How long to keep answering `Finished` after the run ends.
    pub linger: Duration,
    /// libtorch threads of the policy thread. The hyper-controller is small: more
    /// threads than one only spin in OpenMP between batches and take the CPU
    /// from the Zenoh threads that carry the answers.
    pub threads: usize,
    /// Record the run's metrics into `<run_dir>/tensorboard` and `<run_dir>/csv` ([`crate::record`]).
    pub record: bool,
}

/// An earlier run whose controllers, from one of its checkpoints, lead a new run's.
#[derive(Debug, Clone)]
pub struct Pretrained {
    /// The earlier run's resolved config.
    pub config: RunConfig,
    pub checkpoint: PathBuf,
}

enum PolicyMsg {
    Act { query: Query, request: ActRequest, epsilon: f32 },
    Update { samples: Vec<Sample>, steps: usize, minibatch: usize, done: oneshot::Sender<Result<PpoStats>> },
    TdUpdate { transitions: Vec<Transition>, steps: usize, minibatch: usize, done: oneshot::Sender<Result<PpoStats>> },
    Save { path: PathBuf, done: oneshot::Sender<Result<()>> },
}

struct Shared {
    coordinator: Coordinator,
    /// A PBT run's population.
    population: Option<Population>,
    /// Workers' snapshots: PBT exchanges and checkpoints of long runs.
    snapshots: SnapshotStore,
    /// When PBT last warned that members wait for members no slot has taken.
    starved_warning: Option<std::time::Instant>,
    run_state: RunState,
    workers: BTreeSet<String>,
    stage_running: bool,
    /// Submitted trajectories refused for a value no sane worker sends.
    refused_submissions: u64,
}

struct Ctx {
    settings: LearnerSettings,
    keys: RunKeys,
    dir: RunDir,
    shared: Mutex<Shared>,
    policy: mpsc::Sender<PolicyMsg>,
    session: zenoh::Session,
    done: CancellationToken,
}

/// Runs the learner until the plan is done (plus the linger time) or `shutdown`.
pub async fn run(settings: LearnerSettings, shutdown: CancellationToken) -> Result<()> {
    let keys = RunKeys::new(&settings.run)?;
    let dir = RunDir::open(&settings.run_dir)?;
    let config = settings.config.clone();
    config.validate()?;
    // Before any start-up work: a used run dir is refused, a finished one resumed is done.
    let stored = dir.read_state()?;
    if stored.is_some() && !settings.resume && !settings.force {
        return Err(Error::RunExists { dir: settings.run_dir.clone() });
    }
    if settings.resume && stored.as_ref().is_some_and(|s| s.finished) {
        info!(dir = %settings.run_dir.display(), "the run is finished: nothing to resume");
        return Ok(());
    }

    let baseline = match (&settings.plan, &settings.baseline) {
        (Plan::Baseline { .. } | Plan::Pbt { .. }, _) => Vec::new(),
        (_, path) => {
            let path = path.clone().unwrap_or_else(|| dir.baseline_path());
            let baseline = read_baseline(&path)?.ok_or_else(|| Error::MissingBaseline {
                path: path.clone(),
                preset: config.preset.clone(),
                dir: settings.run_dir.clone(),
            })?;
            check_baseline(&baseline, &config)?;
            if path != dir.baseline_path() {
                dir.write_baseline(&baseline)?;
            }
            baseline.curve
        }
    };

    let mut controller = HyperController::new(&config.hyper, &config.learner, settings.seed)?;
    info!(state_dims = ?controller.state_dims(), heads = ?controller.heads(), "hyper-controller built");
    let mut run_state = if settings.resume { stored.unwrap_or_default() } else { RunState::default() };
    run_state.run = settings.run.clone();
    run_state.seed = settings.seed;
    if settings.resume && dir.checkpoint("current").exists() {
        controller.load(&dir.checkpoint("current"))?;
        if config.learner.algorithm == Algorithm::Ror {
            // RoR replays every earlier stage: refill its memory from the persisted episodes.
            let done_before = run_state.stage as u64 * config.learner.episodes_per_stage as u64;
            let mut earlier: Vec<Trajectory> = dir
                .load_trajectories()?
                .into_iter()
                .filter(|t| t.complete && t.mode == RunMode::Train && t.episode < done_before)
                .collect();
            // A stale duplicate of an episode on disk is not replayed twice.
            earlier.sort_by_key(|t| t.episode);
            earlier.dedup_by_key(|t| t.episode);
            let refs: Vec<&Trajectory> = earlier.iter().collect();
            controller.remember(transitions_of(&refs, config.hyper.controllers.len()))?;
            info!(episodes = earlier.len(), "RoR replay memory refilled");
        }
    } else if let Some(pretrained) = &settings.pretrained {
        let loaded = controller.load_leading(&pretrained.config, &pretrained.checkpoint, &config.hyper)?;
        info!(checkpoint = %pretrained.checkpoint.display(), frozen = loaded, "leading controllers loaded from an earlier run");
    } else if let Some(path) = &settings.controller {
        controller.load(path)?;
    }
    run_state.policy_version = controller.version();
    dir.write_config(&config.to_toml())?;
    dir.write_state(&run_state)?;
    info!(run = %settings.run, dir = %settings.run_dir.display(), "resolved config:\n{}", config.to_toml());

    let mut plan = settings.plan.clone();
    let population = match plan {
        Plan::Pbt { .. } => {
            let state_path = pbt_state_path(&dir);
            let population = match std::fs::read_to_string(&state_path) {
                Ok(text) if settings.resume => Population::from_json(&text, &config).map_err(|e| match e {
                    Error::Corrupt(why) => Error::Corrupt(format!("{}: {why}", state_path.display())),
                    other => other,
                })?,
                _ => Population::new(&config, settings.seed),
            };
            write_atomic(&state_path, population.to_json()?.as_bytes())?;
            plan = Plan::Pbt { initial: population.initial_knobs().to_vec() };
            info!(members = population.members(), initial = ?population.initial_knobs(), "pbt population");
            Some(population)
        }
        _ => None,
    };
    let snapshots = SnapshotStore::open(&dir.root().join("snapshots"), config.pbt.chunk_bytes as usize)?;
    let mut coordinator =
        Coordinator::new(&settings.run, config.clone(), plan, baseline, settings.seed, run_state.stage);
    if settings.resume {
        coordinator.restore_issued(&dir.read_assignments()?);
        let restored = coordinator.restore(dir.load_trajectories()?);
        info!(stage = run_state.stage, restored, "resumed run");
    }

    let session = open_session(&settings.zenoh).await?;
    let (policy_tx, policy_rx) = mpsc::channel();
    let threads = settings.threads;
    let policy_thread = std::thread::Builder::new()
        .name("policy".into())
        .spawn(move || policy_loop(controller, policy_rx, threads))
        .map_err(|e| Error::Usage(format!("cannot start the policy thread: {e}")))?;

    let ctx = Arc::new(Ctx {
        settings: settings.clone(),
        keys: keys.clone(),
        dir,
        shared: Mutex::new(Shared {
            coordinator,
            population,
            snapshots,
            starved_warning: None,
            run_state,
            workers: BTreeSet::new(),
            stage_running: false,
            refused_submissions: 0,
        }),
        policy: policy_tx,
        session: session.clone(),
        done: CancellationToken::new(),
    });

    let _token =
        session.liveliness().declare_token(keys.alive(Role::Learner, &settings.id)).await.map_err(Error::zenoh)?;
    let assign = session.declare_queryable(keys.assign()).await.map_err(Error::zenoh)?;
    let act = session.declare_queryable(keys.act()).await.map_err(Error::zenoh)?;
    let submit = session.declare_queryable(keys.submit()).await.map_err(Error::zenoh)?;
    let pbt = session.declare_queryable(keys.pbt()).await.map_err(Error::zenoh)?;
    let snapshot = session.declare_queryable(keys.snapshot()).await.map_err(Error::zenoh)?;
    let workers = session
        .liveliness()
        .declare_subscriber(keys.alive_all(Role::Worker))
        .history(true)
        .await
        .map_err(Error::zenoh)?;
    info!(assign = %keys.assign(), "learner serving");
    let recording = CancellationToken::new();
    let recorder = settings.record.then(|| {
        let dir = settings.run_dir.clone();
        tokio::spawn(crate::record::record_run(session.clone(), keys.clone(), dir, recording.clone()))
    });

    // A resumed run whose stage was complete on disk trains on it right away.
    maybe_finish_stage(&ctx);

    let mut status = tokio::time::interval(Duration::from_secs(2));
    let outcome = loop {
        tokio::select! {
            _ = shutdown.cancelled() => break Ok(()),
            _ = ctx.done.cancelled() => break Ok(()),
            query = assign.recv_async() => match query {
                Ok(query) => handle_assign(&ctx, query).await,
                Err(e) => break Err(Error::zenoh(e)),
            },
            query = act.recv_async() => match query {
                Ok(query) => handle_act(&ctx, query).await,
                Err(e) => break Err(Error::zenoh(e)),
            },
            query = submit.recv_async() => match query {
                Ok(query) => handle_submit(&ctx, query).await,
                Err(e) => break Err(Error::zenoh(e)),
            },
            query = pbt.recv_async() => match query {
                Ok(query) => handle_pbt(&ctx, query).await,
                Err(e) => break Err(Error::zenoh(e)),
            },
            query = snapshot.recv_async() => match query {
                Ok(query) => handle_snapshot(&ctx, query).await,
                Err(e) => break Err(Error::zenoh(e)),
            },
            sample = workers.recv_async() => match sample {
                Ok(sample) => handle_liveliness(&ctx, sample.key_expr().as_str(), sample.kind()),
                Err(e) => break Err(Error::zenoh(e)),
            },
            _ = status.tick() => {
                requeue_ghosts(&ctx);
                publish_status(&ctx).await;
            }
        }
    };
    publish_status(&ctx).await;
    recording.cancel();
    if let Some(recorder) = recorder {
        match recorder.await {
            Ok(Err(e)) => warn!(error = %e, "the metrics recorder stopped"),
            Err(e) => warn!(error = %e, "the metrics recorder failed"),
            Ok(Ok(())) => {}
        }
    }
    // The policy thread ends when the last sender (inside `ctx`) is dropped.
    drop(policy_thread);
    drop(ctx);
    session.close().await.map_err(Error::zenoh)?;
    outcome
}

fn check_baseline(baseline: &Baseline, config: &RunConfig) -> Result<()> {
    if baseline.env != config.env.name {
        return Err(Error::Usage(format!(
            "baseline is for env {} but the run is on {}: make one for this env",
            baseline.env, config.env.name
        )));
    }
    if baseline.curve.is_empty() || baseline.curve.iter().any(|x| !x.is_finite()) {
        return Err(Error::Usage("baseline curve is empty or not finite".into()));
    }
    Ok(())
}

pub async fn open_session(args: &ZenohArgs) -> Result<zenoh::Session> {
    let mut config = match &args.config_file {
        Some(path) => zenoh::Config::from_file(path).map_err(Error::zenoh)?,
        None => zenoh::Config::default(),
    };
    for (key, value) in args.config_entries() {
        config.insert_json5(key, &value).map_err(|e| Error::Zenoh(format!("zenoh config {key}: {e}")))?;
    }
    zenoh::open(config).await.map_err(Error::zenoh)
}

fn policy_loop(mut controller: HyperController, rx: mpsc::Receiver<PolicyMsg>, threads: usize) {
    // OpenMP's thread count is per calling thread: set it where the ops run.
    tch::set_num_threads(i32::try_from(threads.max(1)).unwrap_or(i32::MAX));
    while let Ok(first) = rx.recv() {
        let mut acts = Vec::new();
        let mut others = Vec::new();
        for msg in std::iter::once(first).chain(rx.try_iter()) {
            match msg {
                PolicyMsg::Act { query, request, epsilon } => acts.push((query, request, epsilon)),
                other => others.push(other),
            }
        }
        if !acts.is_empty() {
            answer_acts(&mut controller, acts);
        }
        for msg in others {
            match msg {
                PolicyMsg::Update { samples, steps, minibatch, done } => {
                    let _ = done.send(controller.ppo_update(&samples, steps, minibatch));
                }
                PolicyMsg::TdUpdate { transitions, steps, minibatch, done } => {
                    let _ = done.send(controller.td_update(transitions, steps, minibatch));
                }
                PolicyMsg::Save { path, done } => {
                    let _ = done.send(controller.save(&path));
                }
                PolicyMsg::Act { .. } => {}
            }
        }
    }
}

fn answer_acts(controller: &mut HyperController, acts: Vec<(Query, ActRequest, f32)>) {
    let states: Vec<Vec<Vec<f32>>> =
        acts.iter().map(|(_, r, _)| r.states.iter().map(|s| s.0.clone()).collect()).collect();
    let epsilon: Vec<f32> = acts.iter().map(|(_, _, e)| *e).collect();
    match controller.act_batch(&states, &epsilon) {
        Ok(actions) => {
            for ((query, _, _), actions) in acts.into_iter().zip(actions) {
                let reply = ActReply { actions, policy_version: controller.version() };
                reply_frame(&query, codec::encode(&reply));
            }
        }
        Err(_) => {
            // One bad state must not fail the others: answer one by one.
            for (query, request, epsilon) in acts {
                let states = vec![request.states.iter().map(|s| s.0.clone()).collect()];
                let frame = match controller.act_batch(&states, &[epsilon]) {
                    Ok(mut actions) => codec::encode(&ActReply {
                        actions: actions.pop().unwrap_or_default(),
                        policy_version: controller.version(),
                    }),
                    Err(e) => codec::encode(&ErrorReply { code: ErrorCode::InvalidArgument, message: e.to_string() }),
                };
                reply_frame(&query, frame);
            }
        }
    }
}

fn reply_frame(query: &Query, frame: Vec<u8>) {
    if let Err(e) = query.reply(query.key_expr().clone(), frame).wait() {
        warn!(error = %e, "reply failed");
    }
}

fn reply_error(query: &Query, code: ErrorCode, message: String) {
    warn!(key = %query.key_expr(), ?code, %message, "request refused");
    reply_frame(query, codec::encode(&ErrorReply { code, message }));
}

fn payload_of(ctx: &Ctx, query: &Query) -> Option<Vec<u8>> {
    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    if bytes.len() > ctx.settings.max_payload {
        reply_error(
            query,
            ErrorCode::TooLarge,
            format!("{} bytes over the {} limit", bytes.len(), ctx.settings.max_payload),
        );
        return None;
    }
    Some(bytes)
}

fn decode_query<M: Message>(ctx: &Ctx, query: &Query) -> Option<M> {
    decode_payload(ctx, query, &payload_of(ctx, query)?)
}

/// Decodes `bytes`, answering the query with the decode error when it fails.
fn decode_payload<M: Message>(ctx: &Ctx, query: &Query, bytes: &[u8]) -> Option<M> {
    match decode_with_limit::<M>(bytes, ctx.settings.max_payload) {
        Ok(message) => Some(message),
        Err(e) => {
            let reply = error_for(&e);
            reply_error(query, reply.code, reply.message);
            None
        }
    }
}

async fn handle_assign(ctx: &Arc<Ctx>, query: Query) {
    let Some(request) = decode_query::<AssignRequest>(ctx, &query) else { return };
    if let Err(e) = keys::validate_chunk("worker id", &request.worker) {
        return reply_error(&query, ErrorCode::InvalidArgument, e.to_string());
    }
    let reply = {
        let mut shared = lock(ctx);
        shared.coordinator.assign(&format!("{}/{}", request.worker, request.slot))
    };
    if let AssignReply::Assigned(a) = &reply {
        if let Err(e) = ctx.dir.append_assignment(a.episode, a.attempt) {
            warn!(error = %e, "could not record the assignment; a resumed learner would not know it");
        }
        info!(episode = a.episode, worker = %request.worker, mode = ?a.mode, seed = a.seed, "assigned");
    }
    reply_frame(&query, codec::encode(&reply));
}

async fn handle_act(ctx: &Arc<Ctx>, query: Query) {
    let Some(request) = decode_query::<ActRequest>(ctx, &query) else { return };
    let epsilon = {
        let shared = lock(ctx);
        if !shared.coordinator.is_live(request.episode, request.attempt) {
            drop(shared);
            return reply_error(
                &query,
                ErrorCode::NotAssigned,
                format!("episode {} attempt {:x} is not running here", request.episode, request.attempt),
            );
        }
        shared.coordinator.epsilon_of(request.episode)
    };
    if ctx.policy.send(PolicyMsg::Act { query, request, epsilon }).is_err() {
        warn!("policy thread is gone");
    }
}

async fn handle_submit(ctx: &Arc<Ctx>, query: Query) {
    let Some(frame) = payload_of(ctx, &query) else { return };
    let Some(SubmitRequest { trajectory }) = decode_payload(ctx, &query, &frame) else { return };
    let verdict = lock(ctx).coordinator.verdict(&trajectory);
    let status = match verdict {
        Verdict::Unknown => {
            return reply_error(
                &query,
                ErrorCode::NotAssigned,
                format!(
                    "episode {} attempt {:x} was never assigned by this run",
                    trajectory.episode, trajectory.attempt
                ),
            )
        }
        Verdict::Duplicate => SubmitStatus::Duplicate,
        Verdict::Stale => SubmitStatus::Stale,
        Verdict::Count | Verdict::Incomplete => {
            if let Err(why) = crate::validate::check_trajectory(&ctx.settings.config, &trajectory) {
                {
                    let mut shared = lock(ctx);
                    shared.refused_submissions += 1;
                    shared.coordinator.refused(trajectory.episode, trajectory.attempt);
                }
                return reply_error(
                    &query,
                    ErrorCode::InvalidArgument,
                    format!("episode {} refused, not stored (it runs again): {why}", trajectory.episode),
                );
            }
            if let Err(e) = ctx.dir.write_trajectory(&trajectory, &frame) {
                // Not persisted, so not acknowledged: the worker keeps it and retries.
                return reply_error(&query, ErrorCode::Unavailable, format!("could not persist the trajectory: {e}"));
            }
            let mut shared = lock(ctx);
            // Re-check: a concurrent submit of the same episode may have won meanwhile.
            let verdict = shared.coordinator.verdict(&trajectory);
            // A PBT member's snapshots stay: another member may still be copying one.
            if verdict == Verdict::Count && shared.population.is_none() {
                shared.snapshots.remove_member(trajectory.episode);
            }
            shared.coordinator.record(trajectory.clone(), verdict);
            match verdict {
                Verdict::Duplicate => SubmitStatus::Duplicate,
                Verdict::Stale | Verdict::Unknown => SubmitStatus::Stale,
                Verdict::Count | Verdict::Incomplete => SubmitStatus::Accepted,
            }
        }
    };
    info!(episode = trajectory.episode, ?status, complete = trajectory.complete, "submission");
    let ack = SubmitAck { episode: trajectory.episode, attempt: trajectory.attempt, status };
    reply_frame(&query, codec::encode(&ack));
    maybe_finish_stage(ctx);
}

fn pbt_state_path(dir: &RunDir) -> PathBuf {
    dir.root().join("pbt-state.json")
}

fn not_pbt(query: &Query) {
    reply_error(query, ErrorCode::NotAssigned, "this run is not a PBT run".into());
}

async fn handle_pbt(ctx: &Arc<Ctx>, query: Query) {
    let Some(report) = decode_query::<PbtReport>(ctx, &query) else { return };
    let outcome = {
        let mut guard = lock(ctx);
        let shared = &mut *guard;
        if !shared.coordinator.is_live(report.episode, report.attempt) {
            drop(guard);
            return reply_error(
                &query,
                ErrorCode::NotAssigned,
                format!("episode {} attempt {:x} is not running here", report.episode, report.attempt),
            );
        }
        let Some(population) = shared.population.as_mut() else { return not_pbt(&query) };
        // Only a decision changes what must survive a restart; a Wait is not worth a write.
        let outcome = population.report(&report).map(|reply| {
            let state = matches!(reply, PbtReply::Go { .. }).then(|| population.to_json()).transpose();
            (reply, state)
        });
        let (pending, running, _) = shared.coordinator.counts();
        let waiting = matches!(outcome, Ok((PbtReply::Wait { .. }, _)));
        if waiting && pending > 0 && shared.starved_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(30)) {
            shared.starved_warning = Some(std::time::Instant::now());
            warn!(
                pending,
                running, "PBT members wait for members no worker slot has taken: give the run one slot per member"
            );
        }
        outcome
    };
    match outcome {
        Ok((_, Err(e))) => reply_error(&query, ErrorCode::Internal, e.to_string()),
        Ok((reply, Ok(state))) => {
            if let Some(state) = state {
                // Decisions are persisted before any member acts on them.
                if let Err(e) = write_atomic(&pbt_state_path(&ctx.dir), state.as_bytes()) {
                    return reply_error(&query, ErrorCode::Unavailable, format!("could not persist the decision: {e}"));
                }
            }
            reply_frame(&query, codec::encode(&reply));
        }
        Err(e) => reply_error(&query, ErrorCode::InvalidArgument, e.to_string()),
    }
}

async fn handle_snapshot(ctx: &Arc<Ctx>, query: Query) {
    let Some(request) = decode_query::<SnapshotRequest>(ctx, &query) else { return };
    let mut guard = lock(ctx);
    let shared = &mut *guard;
    if let SnapshotRequest::Put { attempt, chunk } = &request {
        if !shared.coordinator.is_live(chunk.id.episode, *attempt) {
            drop(guard);
            return reply_error(
                &query,
                ErrorCode::NotAssigned,
                format!("member {} is not running here", chunk.id.episode),
            );
        }
    }
    let store = &mut shared.snapshots;
    let reply = match request {
        SnapshotRequest::Put { chunk, .. } => match store.put(chunk) {
            Ok(complete) => Ok(SnapshotReply::Stored { complete }),
            Err(e @ ChunkError::Io(_)) => Err((ErrorCode::Unavailable, e.to_string())),
            Err(e) => Err((ErrorCode::InvalidArgument, e.to_string())),
        },
        SnapshotRequest::Get { id, index } => match store.get(id, index) {
            Ok(Some(chunk)) => Ok(SnapshotReply::Chunk(chunk)),
            Ok(None) => Ok(SnapshotReply::Missing),
            Err(e) => Err((ErrorCode::Unavailable, e.to_string())),
        },
        SnapshotRequest::Latest { episode } => Ok(match store.latest(episode) {
            Some((id, chunks)) => SnapshotReply::Found { id, chunks },
            None => SnapshotReply::Missing,
        }),
    };
    drop(guard);
    match reply {
        Ok(reply) => reply_frame(&query, codec::encode(&reply)),
        Err((code, message)) => reply_error(&query, code, message),
    }
}

fn handle_liveliness(ctx: &Arc<Ctx>, key: &str, kind: SampleKind) {
    let Some(id) = ctx.keys.id_from_alive(Role::Worker, key) else { return };
    let mut shared = lock(ctx);
    match kind {
        SampleKind::Put => {
            shared.workers.insert(id.to_string());
            info!(worker = id, "worker joined");
        }
        SampleKind::Delete => {
            shared.workers.remove(id);
            let lost = shared.coordinator.worker_lost(id);
            warn!(worker = id, ?lost, "worker left; its episodes go back to the queue");
        }
    }
}

/// An episode handed to a worker whose liveliness token never showed up (or
/// vanished unseen) goes back to the queue after this long.
const GHOST_GRACE: Duration = Duration::from_secs(30);

fn requeue_ghosts(ctx: &Ctx) {
    let mut shared = lock(ctx);
    let alive = shared.workers.clone();
    let lost = shared.coordinator.requeue_unseen(&alive, GHOST_GRACE);
    if !lost.is_empty() {
        warn!(?lost, "episodes of workers without a liveliness token go back to the queue");
    }
}

fn lock(ctx: &Ctx) -> std::sync::MutexGuard<'_, Shared> {
    ctx.shared.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Starts the end-of-stage work once every episode of the stage is in.
fn maybe_finish_stage(ctx: &Arc<Ctx>) {
    {
        let mut shared = lock(ctx);
        if shared.coordinator.is_finished() {
            drop(shared);
            start_linger(ctx);
            return;
        }
        if shared.stage_running || !shared.coordinator.stage_complete() {
            return;
        }
        shared.stage_running = true;
    }
    let ctx = ctx.clone();
    tokio::spawn(async move {
        if let Err(e) = finish_stage(&ctx).await {
            warn!(error = %e, "stage end failed; retrying in {STAGE_RETRY:?}");
            tokio::time::sleep(STAGE_RETRY).await;
        }
        lock(&ctx).stage_running = false;
        maybe_finish_stage(&ctx);
    });
}

/// Whether a recorded decision fits controller `c` of this run (a malformed trajectory must not
/// stop the run's training; its bad steps are left out).
fn fits_controller(config: &RunConfig, c: usize, state: &[f32], heads: &[u32]) -> bool {
    let Some(knobs) = config.hyper.controllers.get(c) else { return false };
    state.len() == config.hyper.state_dim(c)
        && state.iter().all(|x| x.is_finite())
        && heads.len() == knobs.len()
        && heads.iter().zip(knobs).all(|(&h, k)| (h as usize) < k.n_actions())
}

/// A stage end that failed (a full disk, say) is retried after this long.
const STAGE_RETRY: Duration = Duration::from_secs(5);

fn start_linger(ctx: &Arc<Ctx>) {
    let ctx = ctx.clone();
    tokio::spawn(async move {
        tokio::time::sleep(ctx.settings.linger).await;
        ctx.done.cancel();
    });
}

/// Mean over the stage's episodes of their mean per-epoch evaluation return.
fn mean_return(trajectories: &[&Trajectory]) -> f64 {
    let per_episode: Vec<f64> = trajectories
        .iter()
        .filter(|t| !t.epoch_returns.is_empty())
        .map(|t| t.epoch_returns.0.iter().map(|&r| r as f64).sum::<f64>() / t.epoch_returns.len() as f64)
        .collect();
    if per_episode.is_empty() {
        return 0.0;
    }
    per_episode.iter().sum::<f64>() / per_episode.len() as f64
}

/// PPO samples of trajectories: every answered controller action, with the
/// undiscounted return-to-go of the hyper-episode as its advantage.
pub fn samples_of(trajectories: &[&Trajectory], n_controllers: usize) -> Vec<Sample> {
    let mut samples = Vec::new();
    for t in trajectories {
        let mut to_go = 0.0f32;
        let mut returns = vec![0.0f32; t.steps.len()];
        for (i, step) in t.steps.iter().enumerate().rev() {
            to_go += step.reward;
            returns[i] = to_go;
        }
        for (step, return_to_go) in t.steps.iter().zip(returns) {
            if !step.answered || step.actions.len() != n_controllers || step.states.len() != n_controllers {
                continue;
            }
            for (c, action) in step.actions.iter().enumerate() {
                if action.heads.is_empty() {
                    continue;
                }
                samples.push(Sample {
                    controller: c,
                    state: step.states[c].0.clone(),
                    heads: action.heads.clone(),
                    old_logps: action.logps.clone(),
                    return_to_go,
                });
            }
        }
    }
    samples
}

async fn call_policy<T>(ctx: &Ctx, make: impl FnOnce(oneshot::Sender<Result<T>>) -> PolicyMsg) -> Result<T> {
    let (tx, rx) = oneshot::channel();
    ctx.policy.send(make(tx)).map_err(|_| Error::Usage("policy thread is gone".into()))?;
    rx.await.map_err(|_| Error::Usage("policy thread dropped a request".into()))?
}

async fn finish_stage(ctx: &Arc<Ctx>) -> Result<()> {
    let (stage, epsilon, trajectories, mut run_state) = {
        let shared = lock(ctx);
        let trajectories: Vec<Trajectory> = shared.coordinator.stage_trajectories().into_iter().cloned().collect();
        (shared.coordinator.stage(), shared.coordinator.epsilon(), trajectories, shared.run_state.clone())
    };
    let refs: Vec<&Trajectory> = trajectories.iter().collect();
    let mean = mean_return(&refs);
    let config = &ctx.settings.config;
    let mut stats = PpoStats::default();
    match &ctx.settings.plan {
        Plan::Train => {
            if run_state.best_return.is_none_or(|best| mean > best) {
                // `best` holds the parameters that produced the best stage, i.e. before its update.
                let path = ctx.dir.checkpoint("best");
                call_policy(ctx, |done| PolicyMsg::Save { path, done }).await?;
                run_state.best_return = Some(mean);
                run_state.best_stage = Some(stage);
            }
            let n_controllers = config.hyper.controllers.len();
            let steps = (config.learner.updates_per_episode as usize) * trajectories.len();
            let minibatch = config.learner.minibatch_size as usize;
            stats = match config.learner.algorithm {
                Algorithm::Ppo => {
                    let mut samples = samples_of(&refs, n_controllers);
                    samples.retain(|s| {
                        fits_controller(config, s.controller, &s.state, &s.heads)
                            && s.old_logps.len() == s.heads.len()
                            && s.old_logps.iter().all(|l| l.is_finite() && *l <= 0.0)
                            && s.return_to_go.is_finite()
                    });
                    call_policy(ctx, |done| PolicyMsg::Update { samples, steps, minibatch, done }).await?
                }
                Algorithm::Ror => {
                    let mut transitions = transitions_of(&refs, n_controllers);
                    transitions.retain(|t| {
                        fits_controller(config, t.controller, &t.state, &t.heads)
                            && t.next_state.as_ref().is_none_or(|s| fits_controller(config, t.controller, s, &t.heads))
                            && t.reward.is_finite()
                    });
                    call_policy(ctx, |done| PolicyMsg::TdUpdate { transitions, steps, minibatch, done }).await?
                }
            };
            let path = ctx.dir.checkpoint("current");
            call_policy(ctx, |done| PolicyMsg::Save { path, done }).await?;
            run_state.policy_version += 1;
        }
        Plan::Baseline { .. } => write_baseline_curve(ctx, &refs)?,
        Plan::Eval { .. } => write_eval(ctx, &refs)?,
        Plan::Pbt { .. } => write_pbt(ctx, &refs)?,
    }
    let record = StageRecord {
        stage,
        episodes: trajectories.iter().map(|t| t.episode).collect(),
        epsilon,
        mean_return: mean,
        best_return: run_state.best_return.unwrap_or(mean),
        ppo_loss: stats.loss,
        clip_fraction: stats.clip_fraction,
        policy_version: run_state.policy_version,
        time_ms: autombpo_proto::metrics::now_ms(),
    };
    ctx.dir.append_stage(&record)?;
    run_state.stage = stage + 1;
    run_state.finished = run_state.stage >= lock(ctx).coordinator.total_stages();
    ctx.dir.write_state(&run_state)?;
    info!(stage, mean_return = mean, ppo_loss = stats.loss, clip_fraction = stats.clip_fraction, "stage done");
    let metrics = MetricsRecord::new(&ctx.settings.run, Role::Learner.as_str(), &ctx.settings.id, "stage")
        .value("charts/stage", stage as f64)
        .value("charts/hyper_episodes", record.episodes.iter().map(|e| e + 1).max().unwrap_or(0) as f64)
        .value("charts/epsilon", epsilon as f64)
        .value("charts/stage_mean_return", mean)
        .value("charts/best_return", record.best_return)
        .value(
            match config.learner.algorithm {
                Algorithm::Ppo => "losses/ppo",
                Algorithm::Ror => "losses/td",
            },
            stats.loss,
        )
        .value("losses/clip_fraction", stats.clip_fraction)
        .value("charts/policy_version", run_state.policy_version as f64);
    publish(ctx, metrics).await;
    let mut shared = lock(ctx);
    shared.run_state = run_state;
    shared.coordinator.begin_stage(stage + 1);
    Ok(())
}

fn write_baseline_curve(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let runs: Vec<Vec<f32>> = trajectories.iter().map(|t| t.epoch_returns.0.clone()).collect();
    let epochs = runs.iter().map(Vec::len).min().unwrap_or(0);
    let curve = (0..epochs).map(|e| runs.iter().map(|r| r[e]).sum::<f32>() / runs.len() as f32).collect();
    let config = &ctx.settings.config;
    let baseline = Baseline { preset: config.preset.clone(), env: config.env.name.clone(), curve, runs };
    let path = ctx.settings.baseline.clone().unwrap_or_else(|| ctx.dir.baseline_path());
    crate::store::write_baseline(&path, &baseline)?;
    info!(path = %path.display(), "baseline curve written");
    Ok(())
}

fn write_eval(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let curves = |mode: RunMode| -> Vec<serde_json::Value> {
        trajectories
            .iter()
            .filter(|t| t.mode == mode)
            .map(|t| serde_json::json!({"seed": t.seed, "returns": t.epoch_returns.0}))
            .collect()
    };
    let report = serde_json::json!({
        "env": ctx.settings.config.env.name,
        "controller": ctx.settings.controller.as_ref().map(|p| p.display().to_string()),
        "controller_runs": curves(RunMode::Eval),
        "fixed_runs": curves(RunMode::Fixed),
    });
    let path = ctx.dir.root().join("eval.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| Error::serialize("eval.json", e))?;
    crate::store::write_atomic(&path, text.as_bytes())?;
    info!(path = %path.display(), "evaluation curves written");
    Ok(())
}

fn write_pbt(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let report = {
        let shared = lock(ctx);
        let Some(p) = shared.population.as_ref() else { return Ok(()) };
        serde_json::json!({
            "env": ctx.settings.config.env.name,
            "population": p.members(),
            "best_curve": p.best_curve(),
            "members": p.curves().iter().enumerate().map(|(m, curve)| serde_json::json!({
                "member": m,
                "initial": p.initial_knobs()[m],
                "final": p.knobs(m as u64),
                "returns": curve,
            })).collect::<Vec<_>>(),
            "events": p.events(),
            "trajectories": trajectories.iter().map(|t| serde_json::json!({
                "member": t.episode, "seed": t.seed, "returns": t.epoch_returns.0,
            })).collect::<Vec<_>>(),
        })
    };
    let path = ctx.dir.root().join("pbt.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| Error::serialize("pbt.json", e))?;
    write_atomic(&path, text.as_bytes())?;
    info!(path = %path.display(), "pbt curves written");
    Ok(())
}

async fn publish(ctx: &Ctx, record: MetricsRecord) {
    let key = ctx.keys.metrics(Role::Learner, &ctx.settings.id);
    if let Err(e) = ctx.session.put(key, record.to_json()).await {
        warn!(error = %e, "metrics put failed");
    }
}

async fn publish_status(ctx: &Ctx) {
    let record = {
        let shared = lock(ctx);
        let (pending, running, done) = shared.coordinator.counts();
        MetricsRecord::new(&ctx.settings.run, Role::Learner.as_str(), &ctx.settings.id, "status")
            .value("charts/stage", shared.coordinator.stage() as f64)
            .value("charts/stages_total", shared.coordinator.total_stages() as f64)
            .value("charts/epsilon", shared.coordinator.epsilon() as f64)
            .value("charts/episodes_pending", pending as f64)
            .value("charts/episodes_running", running as f64)
            .value("charts/episodes_done", done as f64)
            .value("charts/workers_alive", shared.workers.len() as f64)
            .value("charts/submissions_refused", shared.refused_submissions as f64)
            .value("charts/best_return", shared.run_state.best_return.unwrap_or(f64::NAN))
            .value("charts/policy_version", shared.run_state.policy_version as f64)
            .tag("finished", shared.coordinator.is_finished().to_string())
    };
    publish(ctx, record).await;
}

/// `D/best` or `D` → `D/checkpoints/best.ot`; a file path is taken as is.
pub fn resolve_controller(path: &Path) -> PathBuf {
    if path.is_file() {
        return path.to_path_buf();
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match name.as_str() {
        "best" | "current" => path.parent().unwrap_or(Path::new(".")).join("checkpoints").join(format!("{name}.ot")),
        _ => path.join("checkpoints").join("best.ot"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(reward: f32, answered: bool, heads: Vec<Vec<u32>>) -> HyperStep {
        HyperStep {
            epoch: 0,
            env_steps: 0,
            states: heads.iter().map(|_| F32s(vec![0.0; 8])).collect(),
            actions: heads.into_iter().map(|h| ControllerAction { logps: vec![-1.0; h.len()], heads: h }).collect(),
            answered,
            policy_version: 0,
            reward,
            real_ratio: 0.05,
            policy_updates: 10,
            rollout_length: 1,
            model_trained: false,
        }
    }

    #[test]
    fn samples_carry_undiscounted_returns_to_go_and_skip_unanswered_steps() {
        let t = Trajectory {
            run: "r".into(),
            episode: 0,
            attempt: 1,
            worker: "w".into(),
            mode: RunMode::Train,
            env: "Hopper".into(),
            seed: 0,
            complete: true,
            steps: vec![
                step(1.0, true, vec![vec![1, 0], vec![2]]),
                step(-0.5, false, vec![vec![], vec![]]),
                step(2.0, true, vec![vec![0, 1], vec![]]),
            ],
            epoch_returns: F32s(vec![100.0]),
            env_failovers: 0,
            model_errors: F32s::default(),
        };
        let samples = samples_of(&[&t], 2);
        let got: Vec<(usize, f32)> = samples.iter().map(|s| (s.controller, s.return_to_go)).collect();
        assert_eq!(got, vec![(0, 2.5), (1, 2.5), (0, 2.0)]);
    }

    #[test]
    fn controller_paths_resolve_like_the_cli_documents() {
        assert_eq!(resolve_controller(Path::new("runs/a/best")), PathBuf::from("runs/a/checkpoints/best.ot"));
        assert_eq!(resolve_controller(Path::new("runs/a")), PathBuf::from("runs/a/checkpoints/best.ot"));
    }
}
