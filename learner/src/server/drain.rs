//! Draining before a requeue: once the drain file appears (the Slurm recipe writes it on the
//! time-limit signal), no episode is handed out, the ones workers hold run to their end, and
//! the learner stops once none is left and no stage end is under way. What was handed in stays
//! in the run dir, so the resumed run goes on from it and runs no finished episode again.

use std::path::Path;
use std::sync::Mutex;

use tokio_util::sync::CancellationToken;
use tracing::info;

use super::ctx::{lock_shared, Shared};

/// Whether the drain file is there; said once, with the episodes still to come in.
pub(super) fn check_drain(shared: &Mutex<Shared>, drain_file: Option<&Path>) {
    let Some(file) = drain_file else { return };
    let mut shared = lock_shared(shared);
    if shared.draining || !file.exists() {
        return;
    }
    shared.draining = true;
    info!(
        file = %file.display(),
        stage = shared.coordinator.stage(),
        in_flight = ?shared.coordinator.running(),
        "draining: no more episodes handed out; stopping once those in flight are handed in"
    );
}

/// Ends the serve loop once a drain has nothing left to wait for. A finished run ends as
/// usual (its linger), not as a drained one.
pub(super) fn maybe_drained(shared: &Mutex<Shared>, serve_loop: &CancellationToken) {
    let mut shared = lock_shared(shared);
    if !shared.draining || shared.drained || shared.coordinator.is_finished() {
        return;
    }
    if shared.stage_running || shared.coordinator.stage_complete() || !shared.coordinator.running().is_empty() {
        return;
    }
    shared.drained = true;
    let (pending, _, done) = shared.coordinator.counts();
    info!(stage = shared.coordinator.stage(), pending, done, "drained: nothing in flight; stopping for the requeue");
    drop(shared);
    serve_loop.cancel();
}
