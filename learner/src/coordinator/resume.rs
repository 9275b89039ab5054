//! A resumed learner and the episodes its workers still run: a learner that crashed and came
//! back (the Slurm recipe restarts it in the job) reads from the assignments log which attempts
//! were handed out, and to which worker slot. Such an episode is not handed to another slot
//! while the slot's worker process is alive and the slot has not asked for another episode
//! (which it does only once it has given the old one up); the first act query of its attempt
//! makes it running on that slot again. The learner is the workers' router: its workers' tokens
//! come back only once they have reconnected (Zenoh's reconnect backoff, up to 4 s between tries,
//! then the TLS handshake), so for [`TOKEN_GRACE`] after the learner starts serving every such
//! episode waits, as long as an episode handed to a worker never seen alive does.

use std::collections::BTreeSet;
use std::time::Instant;

use super::{worker_process, Coordinator, Slot, TOKEN_GRACE};
use crate::store::Issued;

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
    }

    /// The learner serves from `since` on: the workers' tokens can come back from then, and the
    /// episodes of `resumed` wait for them [`TOKEN_GRACE`] from then.
    pub fn serving_since(&mut self, since: Instant) {
        self.resume_settle = Some(since + TOKEN_GRACE);
    }

    /// Whether `episode` waits for the slot that held it before the resume, while the worker
    /// processes `alive` are up. Before the learner serves it always does.
    pub(super) fn held_for_resume(&self, episode: u64, alive: &BTreeSet<String>) -> bool {
        let Some(slot) = self.resumed.get(&episode) else { return false };
        alive.contains(worker_process(slot)) || self.resume_settle.is_none_or(|until| Instant::now() < until)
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
