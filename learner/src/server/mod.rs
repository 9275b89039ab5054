//! The learner process: Zenoh queryables for assign / act / submit, worker
//! liveliness tracking, stage-end PPO updates and checkpoints (docs/ARCHITECTURE.md §2, §6).
//!
//! The controller lives on one policy thread: act queries that arrive together
//! are answered from one forward pass, and PPO updates run between stages on
//! the same thread, so no lock guards the tensors.
//!
//! This module holds start-up, resume and the select loop; `settings.rs` what the process is
//! told, `ctx.rs` the state its handlers share, `handlers.rs` the queries, `stage.rs` the stage
//! ends, `drain.rs` the drain, `policy.rs` the policy thread, `wire.rs` the reply helpers.

mod ctx;
mod drain;
mod handlers;
mod policy;
mod settings;
mod stage;
mod wire;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::keys::{Role, RunKeys};
use autombpo_proto::*;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::controller::HyperController;
use crate::coordinator::{Coordinator, Plan};
use crate::error::{Error, Result};
use crate::pbt::{Population, SnapshotStore};
use crate::store::{read_baseline, write_atomic, Baseline, RunDir, RunState};

use ctx::{lock, Ctx, Shared};
use drain::{check_drain, maybe_drained};
use handlers::{
    handle_act, handle_assign, handle_failure, handle_liveliness, handle_pbt, handle_snapshot, handle_submit,
    pbt_state_path, requeue_ghosts,
};
use policy::policy_loop;
pub use settings::{LearnerSettings, Pretrained};
use stage::{maybe_finish_stage, publish_status};

/// Runs the learner until the plan is done (plus the linger time) or `shutdown`.
pub async fn run(settings: LearnerSettings, shutdown: CancellationToken) -> Result<()> {
    run_phases(vec![settings], shutdown).await
}

/// Runs plans one after another on one Zenoh session, as `launch` does (the baseline, then
/// training): workers keep their connection, and every phase but the last tells them to wait
/// when it is done. Each phase starts, resumes or finds itself finished as [`run`] does.
pub async fn run_phases(phases: Vec<LearnerSettings>, shutdown: CancellationToken) -> Result<()> {
    // Before any start-up work: a used run dir is refused, a finished one resumed is done.
    let mut pending = Vec::new();
    for settings in phases {
        settings.config.validate()?;
        let stored = RunDir::open(&settings.run_dir)?.read_state()?;
        if stored.is_some() && !settings.resume && !settings.force {
            return Err(Error::RunExists { dir: settings.run_dir.clone() });
        }
        if settings.resume && stored.as_ref().is_some_and(|s| s.finished) {
            info!(dir = %settings.run_dir.display(), "the run is finished: nothing to resume");
        } else {
            pending.push(settings);
        }
    }
    let phases = pending;
    let Some(last) = phases.last() else { return Ok(()) };
    let session = open_session(&last.zenoh).await?;
    // One liveliness token for the whole process: a monitor or probe sees the learner alive
    // between its phases too.
    let mut alive = BTreeSet::new();
    for phase in &phases {
        alive.insert(RunKeys::new(&phase.run)?.alive(Role::Learner, &phase.id));
    }
    let mut tokens = Vec::new();
    for key in alive {
        tokens.push(session.liveliness().declare_token(key).await.map_err(Error::zenoh)?);
    }
    let count = phases.len();
    let mut outcome = Ok(());
    for (i, mut settings) in phases.into_iter().enumerate() {
        settings.next_phase = i + 1 < count;
        let served = serve(settings, &session, &shutdown).await;
        let drained = matches!(served, Ok(Served::Drained));
        outcome = served.map(|_| ());
        // A drained phase leaves its episodes to the resumed run; the next phase waits for it.
        if outcome.is_err() || shutdown.is_cancelled() || drained {
            break;
        }
    }
    drop(tokens);
    session.close().await.map_err(Error::zenoh)?;
    outcome
}

/// How a phase's serving ended.
enum Served {
    /// Done, or stopped by a signal.
    Ended,
    /// Drained (`drain.rs`): the run is unfinished, and resumes from its run dir.
    Drained,
}

async fn serve(settings: LearnerSettings, session: &zenoh::Session, shutdown: &CancellationToken) -> Result<Served> {
    let keys = RunKeys::new(&settings.run)?;
    let dir = RunDir::open(&settings.run_dir)?;
    let config = settings.config.clone();
    let stored = dir.read_state()?;
    let baseline = load_baseline(&settings, &dir)?;
    let (controller, run_state) = start_controller(&settings, &dir, stored)?;
    info!(run = %settings.run, dir = %settings.run_dir.display(), "resolved config:\n{}", config.to_toml());

    let (plan, population) = start_population(&settings, &dir)?;
    let snapshots = SnapshotStore::open(&dir.root().join("snapshots"), config.pbt.chunk_bytes as usize)?;
    let mut coordinator =
        Coordinator::new(&settings.run, config.clone(), plan, baseline, settings.seed, run_state.stage);
    if settings.resume {
        coordinator.restore_issued(&dir.read_assignments()?);
        let restored = coordinator.restore(dir.load_trajectories()?);
        info!(stage = run_state.stage, restored, "resumed run");
    }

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
            starved_warning: None,
            run_state,
            workers: BTreeSet::new(),
            stage_running: false,
            refused_submissions: 0,
            draining: false,
            drained: false,
        }),
        snapshots: Mutex::new(snapshots),
        policy: policy_tx,
        session: session.clone(),
        done: CancellationToken::new(),
    });

    let recording = CancellationToken::new();
    let recorder = settings.record.then(|| {
        let dir = settings.run_dir.clone();
        tokio::spawn(crate::record::record_run(session.clone(), keys.clone(), dir, recording.clone()))
    });
    let outcome = answer_queries(&ctx, session, &keys, shutdown).await;
    publish_status(&ctx).await;
    let (failure, drained) = {
        let shared = lock(&ctx);
        (shared.coordinator.failure().cloned(), shared.drained)
    };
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
    match (outcome, failure) {
        (Ok(()), Some(failure)) => Err(Error::RunFailed(failure)),
        (Ok(()), None) if drained => Ok(Served::Drained),
        (outcome, _) => outcome.map(|()| Served::Ended),
    }
}

/// The reward baseline of a plan that needs one, checked against the run and kept in the run
/// dir; none for the baseline and PBT plans.
fn load_baseline(settings: &LearnerSettings, dir: &RunDir) -> Result<Vec<f32>> {
    if matches!(settings.plan, Plan::Baseline { .. } | Plan::Pbt { .. }) {
        return Ok(Vec::new());
    }
    let config = &settings.config;
    let path = settings.baseline.clone().unwrap_or_else(|| dir.baseline_path());
    let baseline = read_baseline(&path)?.ok_or_else(|| Error::MissingBaseline {
        path: path.clone(),
        preset: config.preset.clone(),
        dir: settings.run_dir.clone(),
    })?;
    check_baseline(&baseline, config)?;
    if path != dir.baseline_path() {
        dir.write_baseline(&baseline)?;
    }
    Ok(baseline.curve)
}

/// The hyper-controller as the run starts or resumes: built from the seed, then the run's own
/// `current` checkpoint (resume), an earlier run's leading controllers (staged scheme) or a
/// given checkpoint (transfer, eval). A fresh training run keeps its untrained parameters as
/// `initial`. Writes the resolved config and the run state.
fn start_controller(
    settings: &LearnerSettings,
    dir: &RunDir,
    stored: Option<RunState>,
) -> Result<(HyperController, RunState)> {
    let config = &settings.config;
    let mut controller = HyperController::new(&config.hyper, &config.learner, settings.seed)?;
    info!(state_dims = ?controller.state_dims(), heads = ?controller.heads(), "hyper-controller built");
    let mut run_state = if settings.resume { stored.unwrap_or_default() } else { RunState::default() };
    if let Some(failed) = run_state.failed.take() {
        // Resumed after the cause was dealt with (the env server fixed, say): said, not silent.
        warn!(
            episode = failed.episode,
            stage = failed.stage,
            reason = %failed.message,
            "resuming a run that stopped on a failed episode; the episode runs again"
        );
    }
    run_state.run = settings.run.clone();
    run_state.seed = settings.seed;
    if settings.resume {
        dir.settle_next(run_state.policy_version)?;
    }
    if settings.resume && dir.checkpoint("current").exists() {
        controller.load(&dir.checkpoint("current"))?;
        controller.resume(&mut || earlier_stages(dir, config, run_state.stage))?;
    } else if let Some(pretrained) = &settings.pretrained {
        let loaded = controller.load_leading(&pretrained.config, &pretrained.checkpoint, &config.hyper)?;
        info!(checkpoint = %pretrained.checkpoint.display(), frozen = loaded, "leading controllers loaded from an earlier run");
    } else if let Some(path) = &settings.controller {
        controller.load(path)?;
    }
    if let Plan::Eval { acting, .. } = settings.plan {
        controller.set_acting(acting);
    }
    if matches!(settings.plan, Plan::Train) && !settings.resume {
        // The untrained controller, kept for evaluation beside the trained ones.
        let path = dir.checkpoint("initial");
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        controller.save(&path)?;
    }
    run_state.policy_version = controller.version();
    dir.write_config(&config.to_toml())?;
    dir.write_state(&run_state)?;
    Ok((controller, run_state))
}

/// The persisted complete training episodes of the stages before `stage`, each once.
fn earlier_stages(dir: &RunDir, config: &RunConfig, stage: u32) -> Result<Vec<Trajectory>> {
    let done_before = stage as u64 * config.learner.episodes_per_stage as u64;
    let mut earlier: Vec<Trajectory> = dir
        .load_trajectories()?
        .into_iter()
        .filter(|t| t.complete && t.mode == RunMode::Train && t.episode < done_before)
        .collect();
    // A stale duplicate of an episode on disk is not replayed twice.
    earlier.sort_by_key(|t| t.episode);
    earlier.dedup_by_key(|t| t.episode);
    Ok(earlier)
}

/// A PBT run's population, drawn afresh or reloaded when resuming, and the plan carrying its
/// members' initial knobs; other plans as they are.
fn start_population(settings: &LearnerSettings, dir: &RunDir) -> Result<(Plan, Option<Population>)> {
    let Plan::Pbt { .. } = settings.plan else { return Ok((settings.plan.clone(), None)) };
    let config = &settings.config;
    let state_path = pbt_state_path(dir);
    let population = match std::fs::read_to_string(&state_path) {
        Ok(text) if settings.resume => Population::from_json(&text, config).map_err(|e| match e {
            Error::Corrupt(why) => Error::Corrupt(format!("{}: {why}", state_path.display())),
            other => other,
        })?,
        _ => Population::new(config, settings.seed),
    };
    write_atomic(&state_path, population.to_json()?.as_bytes())?;
    let plan = Plan::Pbt { initial: population.initial_knobs().to_vec() };
    info!(members = population.members(), initial = ?population.initial_knobs(), "pbt population");
    Ok((plan, Some(population)))
}

/// Declares the learner's queryables and answers them until the plan is done or `shutdown`.
async fn answer_queries(
    ctx: &Arc<Ctx>,
    session: &zenoh::Session,
    keys: &RunKeys,
    shutdown: &CancellationToken,
) -> Result<()> {
    let assign = session.declare_queryable(keys.assign()).await.map_err(Error::zenoh)?;
    let act = session.declare_queryable(keys.act()).await.map_err(Error::zenoh)?;
    let submit = session.declare_queryable(keys.submit()).await.map_err(Error::zenoh)?;
    let failure = session.declare_queryable(keys.failure()).await.map_err(Error::zenoh)?;
    let pbt = session.declare_queryable(keys.pbt()).await.map_err(Error::zenoh)?;
    let snapshot = session.declare_queryable(keys.snapshot()).await.map_err(Error::zenoh)?;
    let workers = session
        .liveliness()
        .declare_subscriber(keys.alive_all(Role::Worker))
        .history(true)
        .await
        .map_err(Error::zenoh)?;
    info!(assign = %keys.assign(), "learner serving");
    // The workers' tokens can come back from now on: the episodes they ran before a resume
    // wait for them from here.
    lock(ctx).coordinator.serving_since(Instant::now());

    // A resumed run whose stage was complete on disk trains on it right away.
    maybe_finish_stage(ctx);

    let mut status = tokio::time::interval(Duration::from_secs(2));
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return Ok(()),
            _ = ctx.done.cancelled() => return Ok(()),
            query = assign.recv_async() => match query {
                Ok(query) => handle_assign(&ctx.shared, &ctx.dir, ctx.settings.max_payload, ctx.settings.next_phase, query),
                Err(e) => return Err(Error::zenoh(e)),
            },
            query = act.recv_async() => match query {
                Ok(query) => handle_act(&ctx.shared, &ctx.policy, ctx.settings.max_payload, query),
                Err(e) => return Err(Error::zenoh(e)),
            },
            query = submit.recv_async() => match query {
                Ok(query) => handle_submit(ctx, query).await,
                Err(e) => return Err(Error::zenoh(e)),
            },
            query = failure.recv_async() => match query {
                Ok(query) => handle_failure(ctx, query).await,
                Err(e) => return Err(Error::zenoh(e)),
            },
            query = pbt.recv_async() => match query {
                Ok(query) => handle_pbt(&ctx.shared, &ctx.dir, ctx.settings.max_payload, query),
                Err(e) => return Err(Error::zenoh(e)),
            },
            query = snapshot.recv_async() => match query {
                Ok(query) => handle_snapshot(ctx, query),
                Err(e) => return Err(Error::zenoh(e)),
            },
            sample = workers.recv_async() => match sample {
                Ok(sample) => handle_liveliness(&ctx.shared, &ctx.keys, sample.key_expr().as_str(), sample.kind()),
                Err(e) => return Err(Error::zenoh(e)),
            },
            _ = status.tick() => {
                requeue_ghosts(&ctx.shared);
                check_drain(&ctx.shared, ctx.settings.drain_file.as_deref());
                maybe_drained(&ctx.shared, &ctx.done);
                publish_status(ctx).await;
            }
        }
    }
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
    zenoh::open(args.zenoh_config()?).await.map_err(Error::zenoh)
}

/// `D/best` or `D` → `D/checkpoints/best.ot`; a file path is taken as is.
pub fn resolve_controller(path: &Path) -> PathBuf {
    if path.is_file() {
        return path.to_path_buf();
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match name.as_str() {
        "best" | "current" | "initial" => {
            path.parent().unwrap_or(Path::new(".")).join("checkpoints").join(format!("{name}.ot"))
        }
        _ => path.join("checkpoints").join("best.ot"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn controller_paths_resolve_like_the_cli_documents() {
        assert_eq!(resolve_controller(Path::new("runs/a/best")), PathBuf::from("runs/a/checkpoints/best.ot"));
        assert_eq!(resolve_controller(Path::new("runs/a")), PathBuf::from("runs/a/checkpoints/best.ot"));
    }
}
