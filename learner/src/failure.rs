//! Why a run stopped short: kept in `state.json` and returned as the run's error, so it sits
//! below both the store and the error type.

use serde::{Deserialize, Serialize};

/// An episode that stopped the run: refused as final once, or failed alike on
/// [`crate::coordinator::FAILURES_TO_STOP`] attempts (docs/ARCHITECTURE.md §2, "Failed episodes").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFailure {
    pub stage: u32,
    pub episode: u64,
    /// The error as the worker reported it, the env server's message included.
    pub message: String,
    /// An env server refused to make the run's env: no attempt can succeed.
    pub fatal: bool,
    /// Attempts of the episode that failed with this message.
    pub failures: u32,
    /// The worker slots (`<worker>/<slot>`) they failed on.
    pub workers: Vec<String>,
    pub time_ms: u64,
}

impl std::fmt::Display for RunFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (episode, stage, message) = (self.episode, self.stage, &self.message);
        if self.fatal {
            write!(f, "episode {episode} of stage {stage} cannot run (another attempt gets the same answer): {message}")
        } else {
            let (n, on) = (self.failures, self.workers.join(", "));
            write!(f, "episode {episode} of stage {stage} failed {n} times alike (on {on}): {message}")
        }
    }
}
