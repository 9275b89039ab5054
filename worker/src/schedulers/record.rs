//! What every scheduler records, below the schedulers themselves: the metrics sink and the
//! records it takes, the error that abandons a superseded episode, and [`EpisodeScheduler`], the
//! one interface the worker runs an episode through.

use autombpo_proto::keys::Role;
use autombpo_proto::{HyperStep, MetricsRecord};

use crate::mbpo::{self, EpochStats, Scheduler};

/// Where metrics records go.
pub type MetricsSink = Box<dyn FnMut(MetricsRecord) + Send>;

/// The episode was superseded by another attempt.
#[derive(Debug, thiserror::Error)]
#[error("episode superseded: {0}")]
pub struct Superseded(pub String);

/// A scheduler's own failure, carried through the MBPO driver.
pub fn scheduler_error(e: impl std::error::Error + Send + Sync + 'static) -> mbpo::Error {
    mbpo::Error::Scheduler(Box::new(e))
}

/// What a scheduler hands in with the episode's trajectory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeRecord {
    /// The hyper-steps, under a controller only.
    pub steps: Vec<HyperStep>,
    /// Model error on the freshest τ transitions at each epoch's start.
    pub model_errors: Vec<f32>,
}

/// A worker's scheduler: [`Scheduler`] decides the knobs for the next step and epoch (and
/// records each epoch through its sink); when the run is over, [`EpisodeScheduler::finish`]
/// gives what goes into the trajectory.
pub trait EpisodeScheduler: Scheduler {
    fn finish(self: Box<Self>) -> EpisodeRecord;
}

/// A worker metrics record carrying `tags`; the sink fills in run and source.
pub fn worker_record(event: &str, tags: &[(String, String)]) -> MetricsRecord {
    tags.iter().fold(MetricsRecord::new("", Role::Worker.as_str(), "", event), |r, (k, v)| r.tag(k, v.clone()))
}

/// The per-epoch metrics of any mode.
pub fn epoch_record(record: MetricsRecord, stats: &EpochStats) -> MetricsRecord {
    let mut record = record
        .value("charts/epoch", stats.epoch as f64)
        .value("charts/env_steps", stats.env_steps as f64)
        .value("charts/eval_return", stats.eval_return)
        .value("charts/real_ratio", stats.knobs.real_ratio as f64)
        .value("charts/policy_updates", stats.knobs.policy_updates as f64)
        .value("charts/rollout_length", stats.knobs.rollout_length as f64)
        .value("charts/model_trainings", stats.model_trainings as f64)
        .value("charts/model_epochs", stats.model_epochs as f64)
        .value("losses/q", stats.q_loss)
        .value("losses/policy", stats.policy_loss)
        .value("charts/alpha", stats.alpha)
        .value("perf/sac_updates_per_sec", stats.sac_updates_per_sec)
        .value("perf/env_steps_per_sec", stats.env_steps_per_sec)
        .value("perf/epoch_seconds", stats.seconds)
        .value("perf/scheduler_seconds", stats.time.scheduler)
        .value("perf/model_training_seconds", stats.time.model_training)
        .value("perf/rollout_seconds", stats.time.rollouts)
        .value("perf/acting_seconds", stats.time.acting)
        .value("perf/env_seconds", stats.time.env)
        .value("perf/sac_seconds", stats.time.sac)
        .value("perf/evaluation_seconds", stats.time.evaluation)
        .value("charts/failovers", stats.failovers as f64);
    if let Some(loss) = stats.model_loss {
        record = record.value("losses/model", loss);
    }
    record
}
