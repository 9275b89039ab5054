//! The state the handlers of a learner process share (`mod.rs` builds it): its settings, run
//! dir and keys, the coordinator and run state under one lock, the snapshot store under another,
//! the way to the policy thread. A handler takes the parts it uses; only the two that can end a
//! stage or the run (submit, failure) take the whole.

use std::collections::BTreeSet;
use std::sync::{mpsc, Mutex, MutexGuard};

use autombpo_proto::keys::RunKeys;
use tokio_util::sync::CancellationToken;

use super::policy::PolicyMsg;
use super::settings::LearnerSettings;
use crate::coordinator::Coordinator;
use crate::pbt::{Population, SnapshotStore};
use crate::store::{RunDir, RunState};

pub(super) struct Shared {
    pub(super) coordinator: Coordinator,
    /// A PBT run's population.
    pub(super) population: Option<Population>,
    /// When PBT last warned that members wait for members no slot has taken.
    pub(super) starved_warning: Option<std::time::Instant>,
    pub(super) run_state: RunState,
    pub(super) workers: BTreeSet<String>,
    pub(super) stage_running: bool,
    /// Submitted trajectories refused for a value no sane worker sends.
    pub(super) refused_submissions: u64,
    /// The drain file was seen: no more episodes are handed out.
    pub(super) draining: bool,
    /// Drained: the serve loop ended with episodes of the run still to run.
    pub(super) drained: bool,
}

pub(super) struct Ctx {
    pub(super) settings: LearnerSettings,
    pub(super) keys: RunKeys,
    pub(super) dir: RunDir,
    pub(super) shared: Mutex<Shared>,
    /// Workers' snapshots: PBT exchanges and checkpoints of long runs. Apart from `shared`, so
    /// that their disk work (chunks of MiBs, fsync) never holds up assign, act or submit; taken
    /// after `shared` where both are needed, never the other way round.
    pub(super) snapshots: Mutex<SnapshotStore>,
    pub(super) policy: mpsc::Sender<PolicyMsg>,
    pub(super) session: zenoh::Session,
    pub(super) done: CancellationToken,
}

pub(super) fn lock(ctx: &Ctx) -> MutexGuard<'_, Shared> {
    lock_shared(&ctx.shared)
}

/// The run's state, for a handler given only it (most take only the parts of [`Ctx`] they use).
pub(super) fn lock_shared(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

pub(super) fn lock_snapshots(snapshots: &Mutex<SnapshotStore>) -> MutexGuard<'_, SnapshotStore> {
    snapshots.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
