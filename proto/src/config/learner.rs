//! `[learner]`: the PPO hyper-controller, the stages of a training run, and RoR.

use serde::{Deserialize, Serialize};

use super::validate::{positive, require};
use crate::error::Result;

/// Which learner trains the hyper-controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// AutoMBPO's PPO (docs/ARCHITECTURE.md §6).
    Ppo,
    /// RoR: value-based learning of the schedule (after Dong et al.), see `learner/src/controller/ror.rs`.
    Ror,
}

/// How a controller's layers are initialised (the authors' `CONTROLLERS_INIT`, chosen per env).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerInit {
    /// Every kernel drawn from N(0, `init_std`²), biases zero (the authors' Hopper and Humanoid).
    Normal,
    /// Glorot-uniform kernels, biases zero: TF1's `tf.layers.dense` default (the authors' Ant
    /// and PyBullet envs).
    GlorotUniform,
}

/// PPO hyper-controller and run coordinator (docs/ARCHITECTURE.md §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Hidden units of each head's network (one tanh layer).
    pub hidden: u32,
    /// How the heads' layers are initialised.
    pub init: ControllerInit,
    /// Standard deviation of the `normal` initialisation.
    pub init_std: f32,
    /// Adam learning rate of the PPO update.
    pub lr: f64,
    /// PPO's ratio clip ε.
    pub clip: f32,
    /// The first this many controllers act but are not trained: the authors' staged scheme, in
    /// which they come from an earlier run's `best` (`train --pretrained RUN_DIR` sets it).
    pub frozen_controllers: u32,
    /// Hyper-episodes per stage.
    pub episodes_per_stage: u32,
    /// Hyper-episodes in the whole run.
    pub total_episodes: u32,
    /// Samples per PPO minibatch step.
    pub minibatch_size: u32,
    /// PPO minibatch steps per episode of the stage.
    pub updates_per_episode: u32,
    /// ε = max(0, 1 − stage / epsilon_stages); 0 disables ε-greedy.
    pub epsilon_stages: u32,
    /// Beyond the paper: subtract a learned value baseline from the advantage.
    pub value_baseline: bool,
    /// Beyond the paper: normalise advantages per minibatch.
    pub normalize_advantage: bool,
    /// Plain-MBPO runs averaged into the reward baseline.
    pub baseline_runs: u32,
    /// Which learner trains the controller.
    pub algorithm: Algorithm,
    /// RoR: discount of the TD target over hyper-steps.
    pub ror_gamma: f32,
    /// RoR: minibatch TD steps between target-network copies.
    pub ror_target_every: u32,
    /// RoR: hyper-steps kept in the replay buffer (all stages so far, up to this many).
    pub ror_replay: u32,
    /// RoR: ε never goes below this while training.
    pub ror_min_epsilon: f32,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            init: ControllerInit::Normal,
            init_std: 0.04,
            lr: 3e-4,
            clip: 0.2,
            frozen_controllers: 0,
            episodes_per_stage: 10,
            total_episodes: 100,
            minibatch_size: 64,
            updates_per_episode: 30,
            epsilon_stages: 5,
            value_baseline: false,
            normalize_advantage: false,
            baseline_runs: 3,
            algorithm: Algorithm::Ppo,
            ror_gamma: 0.99,
            ror_target_every: 100,
            ror_replay: 100_000,
            ror_min_epsilon: 0.05,
        }
    }
}

impl LearnerConfig {
    /// Rejects out-of-range values of this section, naming the field.
    pub(super) fn check(&self) -> Result<()> {
        let l = self;
        require(l.hidden >= 1, "learner.hidden", "must be at least 1")?;
        require(l.init_std > 0.0 && l.init_std.is_finite(), "learner.init_std", "must be positive and finite")?;
        require(positive(l.lr), "learner.lr", "must be positive and finite")?;
        require(l.clip > 0.0 && l.clip < 1.0, "learner.clip", "must be in (0, 1)")?;
        require(l.episodes_per_stage >= 1, "learner.episodes_per_stage", "must be at least 1")?;
        require(l.total_episodes >= l.episodes_per_stage, "learner.total_episodes", "must be >= episodes_per_stage")?;
        require(l.minibatch_size >= 1, "learner.minibatch_size", "must be at least 1")?;
        require(l.baseline_runs >= 1, "learner.baseline_runs", "must be at least 1")?;
        require(l.ror_gamma >= 0.0 && l.ror_gamma <= 1.0, "learner.ror_gamma", "must be in [0, 1]")?;
        require(l.ror_target_every >= 1, "learner.ror_target_every", "must be at least 1")?;
        require(l.ror_replay >= 1, "learner.ror_replay", "must be at least 1")?;
        require((0.0..=1.0).contains(&l.ror_min_epsilon), "learner.ror_min_epsilon", "must be in [0, 1]")?;
        Ok(())
    }
}
