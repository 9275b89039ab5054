//! The query handlers (assign, act, submit, failure, pbt, snapshot) and worker liveliness.

use std::path::PathBuf;
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

use autombpo_proto::codec;
use autombpo_proto::keys::{self, Role, RunKeys};
use autombpo_proto::*;
use tracing::{error, info, warn};
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use super::ctx::{lock, lock_shared, lock_snapshots, Ctx, Shared};
use super::policy::PolicyMsg;
use super::stage::{maybe_finish_stage, publish, start_linger};
use super::wire::{decode_payload, decode_query, payload_of, reply_error, reply_frame};
use crate::controller::DrawKey;
use crate::coordinator::{FailureVerdict, Verdict, TOKEN_GRACE};
use crate::pbt::{ChunkError, SnapshotStore};
use crate::store::{write_atomic, RunDir, RunFailure};

/// `next_phase`: a phase follows this one on the same session (launch), so a finished run
/// tells its workers to wait rather than stop.
pub(super) fn handle_assign(shared: &Mutex<Shared>, dir: &RunDir, max_payload: usize, next_phase: bool, query: Query) {
    let Some(request) = decode_query::<AssignRequest>(max_payload, &query) else { return };
    if let Err(e) = keys::validate_chunk("worker id", &request.worker) {
        return reply_error(&query, ErrorCode::InvalidArgument, e.to_string());
    }
    let slot = format!("{}/{}", request.worker, request.slot);
    let (released, reply) = {
        let mut guard = lock_shared(shared);
        let shared = &mut *guard;
        if let Some(failure) = shared.coordinator.failure() {
            let message = format!("the run stopped: {failure}");
            drop(guard);
            return reply_error(&query, ErrorCode::Closed, message);
        }
        let released = shared.coordinator.release_slot(&slot);
        // Draining: the worker waits (and is stopped with the job) rather than start an episode
        // the requeue would cut short.
        let reply = if shared.draining && !shared.coordinator.is_finished() {
            AssignReply::Wait { retry_after_ms: 1000 }
        } else {
            match shared.coordinator.assign(&slot, &shared.workers) {
                AssignReply::Finished if next_phase => AssignReply::Wait { retry_after_ms: 1000 },
                reply => reply,
            }
        };
        (released, reply)
    };
    if !released.is_empty() {
        warn!(worker = %slot, episodes = ?released, "a worker slot asked again without submitting; its episodes run again");
    }
    if let AssignReply::Assigned(a) = &reply {
        if let Err(e) = dir.append_assignment(a.episode, a.attempt, &slot) {
            warn!(error = %e, "could not record the assignment; a resumed learner would not know it");
        }
        info!(episode = a.episode, worker = %request.worker, mode = ?a.mode, seed = a.seed, "assigned");
    }
    reply_frame(&query, codec::encode(&reply));
}

pub(super) fn handle_act(shared: &Mutex<Shared>, policy: &mpsc::Sender<PolicyMsg>, max_payload: usize, query: Query) {
    let Some(request) = decode_query::<ActRequest>(max_payload, &query) else { return };
    let (epsilon, draw) = {
        let mut shared = lock_shared(shared);
        let live = shared.coordinator.is_live(request.episode, request.attempt);
        let Some(run_seed) = shared.coordinator.seed_of(request.episode).filter(|_| live) else {
            drop(shared);
            return not_running(&query, request.episode, request.attempt);
        };
        if shared.coordinator.adopt(request.episode, request.attempt) {
            info!(
                episode = request.episode,
                "a worker still runs this episode, handed out before the resume: it runs there again"
            );
        }
        let draw = DrawKey { run_seed, hyper_step: request.hyper_step };
        (shared.coordinator.epsilon_of(request.episode), draw)
    };
    if policy.send(PolicyMsg::Act { query, request, epsilon, draw }).is_err() {
        warn!("policy thread is gone");
    }
}

pub(super) async fn handle_submit(ctx: &Arc<Ctx>, query: Query) {
    let Some(frame) = payload_of(ctx.settings.max_payload, &query) else { return };
    let Some(SubmitRequest { trajectory }) = decode_payload(ctx.settings.max_payload, &query, &frame) else { return };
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
                lock_snapshots(&ctx.snapshots).remove_member(trajectory.episode);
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

/// A worker slot's report of a failed episode: counted, and the run stopped on it when it cannot
/// run (docs/ARCHITECTURE.md §2, "Failed episodes").
pub(super) async fn handle_failure(ctx: &Arc<Ctx>, query: Query) {
    let Some(report) = decode_query::<FailureReport>(ctx.settings.max_payload, &query) else { return };
    if let Err(e) = keys::validate_chunk("worker id", &report.worker) {
        return reply_error(&query, ErrorCode::InvalidArgument, e.to_string());
    }
    let slot = format!("{}/{}", report.worker, report.slot);
    let verdict = {
        let mut guard = lock(ctx);
        let shared = &mut *guard;
        let verdict = shared.coordinator.failed(
            report.episode,
            report.attempt,
            &slot,
            report.fatal,
            &report.message,
            &shared.workers,
        );
        if let FailureVerdict::Stop(failure) = &verdict {
            shared.run_state.failed = Some(failure.clone());
        }
        verdict
    };
    let (alike, stopped) = match verdict {
        FailureVerdict::Unknown => return not_running(&query, report.episode, report.attempt),
        FailureVerdict::Retry { alike } => {
            warn!(
                episode = report.episode,
                worker = %slot,
                alike,
                reason = %report.message,
                "episode failed on a worker; it runs again"
            );
            (alike, None)
        }
        FailureVerdict::Stop(failure) => (failure.failures, Some(failure)),
    };
    let ack = FailureAck { episode: report.episode, attempt: report.attempt, alike, run_stopped: stopped.is_some() };
    reply_frame(&query, codec::encode(&ack));
    if let Some(failure) = stopped {
        stop_run(ctx, failure).await;
    }
}

/// Ends the run on an episode that cannot run: the cause into `state.json`, the log and a
/// `failed` record for the monitor; the learner exits non-zero after its linger (during which
/// `assign` answers `Closed` with the cause).
async fn stop_run(ctx: &Arc<Ctx>, failure: RunFailure) {
    error!(
        episode = failure.episode,
        stage = failure.stage,
        fatal = failure.fatal,
        failures = failure.failures,
        workers = ?failure.workers,
        reason = %failure.message,
        "the run stopped: an episode cannot run"
    );
    let state = lock(ctx).run_state.clone();
    if let Err(e) = ctx.dir.write_state(&state) {
        error!(error = %e, "could not record the failure in state.json");
    }
    let record = MetricsRecord::new(&ctx.settings.run, Role::Learner.as_str(), &ctx.settings.id, "failed")
        .value("charts/stage", failure.stage as f64)
        .value("charts/failures", failure.failures as f64)
        .tag("episode", failure.episode.to_string())
        .tag("fatal", failure.fatal.to_string())
        .tag("workers", failure.workers.join(","))
        .tag("reason", failure.message.clone());
    publish(ctx, record).await;
    // Between phases too (launch): no phase follows a stopped one, and the workers learn why.
    start_linger(ctx, ctx.settings.linger);
}

pub(super) fn pbt_state_path(dir: &RunDir) -> PathBuf {
    dir.root().join("pbt-state.json")
}

/// The refusal of a query from an attempt this learner is not running (superseded, or unknown).
fn not_running(query: &Query, episode: u64, attempt: u64) {
    reply_error(query, ErrorCode::NotAssigned, format!("episode {episode} attempt {attempt:x} is not running here"));
}

fn not_pbt(query: &Query) {
    reply_error(query, ErrorCode::NotAssigned, "this run is not a PBT run".into());
}

pub(super) fn handle_pbt(shared: &Mutex<Shared>, dir: &RunDir, max_payload: usize, query: Query) {
    let Some(report) = decode_query::<PbtReport>(max_payload, &query) else { return };
    let outcome = {
        let mut guard = lock_shared(shared);
        let shared = &mut *guard;
        if !shared.coordinator.is_live(report.episode, report.attempt) {
            drop(guard);
            return not_running(&query, report.episode, report.attempt);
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
                if let Err(e) = write_atomic(&pbt_state_path(dir), state.as_bytes()) {
                    return reply_error(&query, ErrorCode::Unavailable, format!("could not persist the decision: {e}"));
                }
            }
            reply_frame(&query, codec::encode(&reply));
        }
        Err(e) => reply_error(&query, ErrorCode::InvalidArgument, e.to_string()),
    }
}

/// Snapshot chunks go to and from disk on a blocking thread, under the store's own lock: the
/// select loop goes on serving assign, act and submit meanwhile.
pub(super) fn handle_snapshot(ctx: &Arc<Ctx>, query: Query) {
    let ctx = ctx.clone();
    tokio::task::spawn_blocking(move || serve_snapshot(&ctx.shared, &ctx.snapshots, ctx.settings.max_payload, &query));
}

fn serve_snapshot(shared: &Mutex<Shared>, snapshots: &Mutex<SnapshotStore>, max_payload: usize, query: &Query) {
    let Some(request) = decode_query::<SnapshotRequest>(max_payload, query) else { return };
    if let SnapshotRequest::Put { attempt, chunk } = &request {
        if !lock_shared(shared).coordinator.is_live(chunk.id.episode, *attempt) {
            return reply_error(
                query,
                ErrorCode::NotAssigned,
                format!("member {} is not running here", chunk.id.episode),
            );
        }
    }
    let mut store = lock_snapshots(snapshots);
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
    drop(store);
    match reply {
        Ok(reply) => reply_frame(query, codec::encode(&reply)),
        Err((code, message)) => reply_error(query, code, message),
    }
}

pub(super) fn handle_liveliness(shared: &Mutex<Shared>, keys: &RunKeys, key: &str, kind: SampleKind) {
    let Some(id) = keys.id_from_alive(Role::Worker, key) else { return };
    let mut shared = lock_shared(shared);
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

pub(super) fn requeue_ghosts(shared: &Mutex<Shared>) {
    let mut shared = lock_shared(shared);
    let alive = shared.workers.clone();
    let lost = shared.coordinator.requeue_unseen(&alive, TOKEN_GRACE);
    if !lost.is_empty() {
        warn!(?lost, "episodes of workers without a liveliness token go back to the queue");
    }
}
