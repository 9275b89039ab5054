//! A resumed learner and the episodes its workers still run: a learner that crashed and came
//! back (the Slurm recipe restarts it in the job) reads from the assignments log which attempts
//! were handed out, and to which worker slot. Such an episode is not handed to another slot
//! while the slot's worker process is alive and the slot has not asked for another episode
//! (which it does only once it has given the old one up); the first act query of its attempt
//! makes it running on that slot again. Liveliness tokens arrive a moment after a start, so for
//! [`RESUME_SETTLE`] every such episode waits.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use super::{worker_process, Coordinator, Slot};
use crate::store::Issued;

/// How long after a resume an episode handed out before it waits even for a worker not (yet)
/// seen alive: the liveliness tokens of the workers come in just after the learner starts.
const RESUME_SETTLE: Duration = Duration::from_secs(5);

impl Coordinator {
    /// Re-learns attempts handed out before a restart: their submissions still count, and the
    /// episodes, pending (their workers are unknown now), wait a while for their workers to
    /// show themselves (`resume.rs`).
    pub fn restore_issued(&mut self, issued: &[Issued]) {
        let mut holders = Vec::new();
        for Issued { episode, attempt, slot } in issued {
            if !self.specs.contains_key(episode) {
                continue;
            }
            if !self.was_issued(*episode, *attempt) {
                self.issued.entry(*episode).or_default().push(*attempt);
            }
            if let Some(slot) = slot {
                holders.push((*episode, slot.clone()));
            }
        }
        self.hold_for_resume(holders);
    }

    /// Remembers which slot held each of `episodes` (of this stage, pending) before the resume.
    pub(super) fn hold_for_resume(&mut self, episodes: impl IntoIterator<Item = (u64, String)>) {
        self.resumed.extend(episodes);
        self.resume_settle = Some(Instant::now() + RESUME_SETTLE);
    }

    /// Whether `episode` waits for the slot that held it before the resume, while the worker
    /// processes `alive` are up.
    pub(super) fn held_for_resume(&self, episode: u64, alive: &BTreeSet<String>) -> bool {
        let Some(slot) = self.resumed.get(&episode) else { return false };
        alive.contains(worker_process(slot)) || self.resume_settle.is_some_and(|until| Instant::now() < until)
    }

    /// The slot `worker` asks for an episode: it holds none from before the resume any more.
    pub(super) fn slot_gave_up(&mut self, worker: &str) {
        self.resumed.retain(|_, slot| slot != worker);
    }

    /// An act query for `(episode, attempt)`: an episode handed out before the resume, with this
    /// attempt, runs on its slot again. Whether it was taken back just now.
    pub fn adopt(&mut self, episode: u64, attempt: u64) -> bool {
        if self.failure.is_some()
            || self.slots.get(&episode) != Some(&Slot::Pending)
            || !self.was_issued(episode, attempt)
        {
            return false;
        }
        let Some(worker) = self.resumed.remove(&episode) else { return false };
        self.slots.insert(episode, Slot::Running { worker, attempt, since: Instant::now() });
        true
    }
}
