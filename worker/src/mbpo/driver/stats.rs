//! What a run reports: per-epoch statistics and timings, and the run's summary.

use autombpo_proto::Knobs;

/// Summary of one epoch, passed to [`Scheduler::after_epoch`](super::Scheduler::after_epoch).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EpochStats {
    pub epoch: u32,
    /// Real env steps so far, exploration included.
    pub env_steps: u64,
    /// Mean return of the deterministic evaluation episodes.
    pub eval_return: f64,
    /// Knobs at the end of the epoch (k: the one used during it).
    pub knobs: Knobs,
    /// Model trainings during this epoch.
    pub model_trainings: u32,
    /// Passes over the model's training data those trainings took together (each stops at
    /// its own holdout convergence, so this sets the epoch's model-training time).
    pub model_epochs: u32,
    /// Elites' mean holdout MSE at the last training, if any.
    pub model_loss: Option<f64>,
    /// Means over this epoch's SAC updates.
    pub q_loss: f64,
    pub policy_loss: f64,
    pub alpha: f64,
    /// SAC updates per second spent updating.
    pub sac_updates_per_sec: f64,
    /// Real env steps per second of the whole epoch (all work included, evaluation excluded).
    pub env_steps_per_sec: f64,
    /// Transitions the model rollouts wrote this epoch.
    pub rollout_transitions: u64,
    /// Training episodes finished this epoch and their mean return.
    pub episodes: u32,
    pub train_return: Option<f64>,
    /// Lost envs recovered from this epoch (training and evaluation).
    pub failovers: u32,
    pub seconds: f64,
    /// Where the epoch's time went (seconds): the scheduler (hyper-state, controller queries),
    /// model training, model rollouts, acting, real env steps (the env server round trips
    /// included), SAC updates, evaluation.
    pub time: EpochTime,
}

/// Seconds spent in each part of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpochTime {
    pub scheduler: f64,
    pub model_training: f64,
    pub rollouts: f64,
    pub acting: f64,
    pub env: f64,
    pub sac: f64,
    pub evaluation: f64,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// All epochs ran (false: the stop flag ended it early).
    pub complete: bool,
    pub epochs: Vec<EpochStats>,
    pub env_steps: u64,
    pub failovers: u32,
}

/// Per-epoch accumulators.
#[derive(Default)]
pub(super) struct Tally {
    pub(super) q_loss: f64,
    pub(super) policy_loss: f64,
    pub(super) alpha: f64,
    pub(super) updates: u64,
    pub(super) update_secs: f64,
    pub(super) model_trainings: u32,
    pub(super) model_epochs: u32,
    pub(super) rollout_transitions: u64,
    pub(super) episodes: u32,
    pub(super) episode_returns: f64,
    pub(super) failovers: u32,
    pub(super) time: EpochTime,
}

impl Tally {
    /// The epoch's statistics that come from the tally alone; the caller fills in the rest.
    pub(super) fn epoch_stats(&self) -> EpochStats {
        let per_update = |x: f64| x / self.updates.max(1) as f64;
        EpochStats {
            model_trainings: self.model_trainings,
            model_epochs: self.model_epochs,
            q_loss: per_update(self.q_loss),
            policy_loss: per_update(self.policy_loss),
            alpha: per_update(self.alpha),
            sac_updates_per_sec: self.updates as f64 / self.update_secs.max(1e-9),
            rollout_transitions: self.rollout_transitions,
            episodes: self.episodes,
            train_return: (self.episodes > 0).then(|| self.episode_returns / self.episodes as f64),
            failovers: self.failovers,
            time: self.time,
            ..EpochStats::default()
        }
    }
}
