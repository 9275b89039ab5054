//! What a learner process is told to do, resolved from its command line (`main.rs`).

use std::path::PathBuf;
use std::time::Duration;

use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::RunConfig;

use crate::coordinator::Plan;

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
    /// How long to keep answering `Finished` after the run ends (not between phases), or
    /// `Closed` after it stopped on a failed episode.
    pub linger: Duration,
    /// libtorch threads of the policy thread. The hyper-controller is small: more
    /// threads than one only spin in OpenMP between batches and take the CPU
    /// from the Zenoh threads that carry the answers.
    pub threads: usize,
    /// Record the run's metrics into `<run_dir>/tensorboard` and `<run_dir>/csv` ([`crate::record`]).
    pub record: bool,
    /// Another phase follows in this process ([`super::run_phases`]): once this plan is done, workers
    /// are told to wait rather than that the run is over, so they stay for the next phase.
    pub next_phase: bool,
    /// A file whose appearance asks the learner to drain and stop (`drain.rs`): the Slurm
    /// recipe writes it on the time-limit signal.
    pub drain_file: Option<PathBuf>,
}

/// An earlier run whose controllers, from one of its checkpoints, lead a new run's.
#[derive(Debug, Clone)]
pub struct Pretrained {
    /// The earlier run's resolved config.
    pub config: RunConfig,
    pub checkpoint: PathBuf,
}
