//! Run configuration shared by learner and workers (docs/ARCHITECTURE.md §4–7).
//!
//! One serde struct per component, defaults in one place (the `paper_hopper`
//! numbers are the defaults), one `preset` constructor per published setting.
//! The learner resolves preset + TOML file + `key=value` overrides, validates
//! the result and ships it to workers inside every assignment.

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, Result};

/// Hyperparameters the hyper-controller can schedule (docs/ARCHITECTURE.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Knob {
    /// Train the dynamics model now or skip (2 actions).
    Model,
    /// Real ratio β: ÷1.2, keep, ×1.2 (3 actions).
    Ratio,
    /// SAC updates per real step G: −1, keep, +1 (3 actions).
    Policy,
    /// Rollout length k: −1, keep, +1, applied once per epoch (3 actions).
    Rollout,
}

impl Knob {
    /// Number of discrete actions of this knob's head.
    pub fn n_actions(self) -> usize {
        match self {
            Knob::Model => 2,
            Knob::Ratio | Knob::Policy | Knob::Rollout => 3,
        }
    }
}

/// Everything one training run needs; sent to workers in the assignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Preset this config started from (informational).
    pub preset: String,
    pub env: EnvConfig,
    pub mbpo: MbpoConfig,
    pub sac: SacConfig,
    pub model: ModelConfig,
    pub hyper: HyperConfig,
    pub learner: LearnerConfig,
    pub pbt: PbtConfig,
}

/// Which environment the env servers make for this run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Env-server name: a paper env (`Hopper`, `HopperBullet`, ...) or a gymnasium id.
    pub name: String,
    /// Evaluation episodes run (in parallel, through step-many) at the end of each epoch.
    pub eval_episodes: u32,
}

/// The MBPO loop around SAC and the model (docs/ARCHITECTURE.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MbpoConfig {
    /// Real steps per epoch.
    pub epoch_length: u32,
    /// Epochs in one training run (one hyper-MDP episode).
    pub n_epochs: u32,
    /// Epochs of an evaluation run (`eval` mode, docs/ARCHITECTURE.md §6).
    pub eval_epochs: u32,
    /// Uniform-random exploration steps before the first epoch.
    pub init_exploration_steps: u32,
    /// Real replay buffer capacity (preallocated).
    pub real_buffer_capacity: u32,
    /// Real steps between model rollouts.
    pub rollout_every: u32,
    /// Start states per rollout batch.
    pub rollout_batch_size: u32,
    /// Epochs of rollouts the model pool keeps.
    pub model_pool_epochs: u32,
    /// Plain MBPO only: real steps between model trainings.
    pub fixed_model_train_every: u32,
    /// Plain-MBPO runs store a snapshot of the whole worker state every this many epochs, and
    /// a re-assigned run resumes from its newest one (0: never; for long runs).
    pub checkpoint_every: u32,
    /// Plain MBPO's schedule (fixed mode), and the knobs no controller schedules.
    pub fixed: FixedSchedule,
}

/// Plain MBPO's hand-tuned schedule: constant β and G, k linear in the epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FixedSchedule {
    pub real_ratio: f32,
    pub policy_updates: u32,
    /// k = `rollout_min` before `rollout_epoch_start`, `rollout_max` after
    /// `rollout_epoch_end`, linear in between (MBPO's `rollout_schedule`).
    pub rollout_epoch_start: u32,
    pub rollout_epoch_end: u32,
    pub rollout_min: u32,
    pub rollout_max: u32,
}

impl FixedSchedule {
    /// Rollout length at `epoch` (integer part of the linear ramp, as MBPO does).
    pub fn rollout_length(&self, epoch: u32) -> u32 {
        if epoch <= self.rollout_epoch_start || self.rollout_epoch_end <= self.rollout_epoch_start {
            return self.rollout_min;
        }
        if epoch >= self.rollout_epoch_end {
            return self.rollout_max;
        }
        let progress =
            (epoch - self.rollout_epoch_start) as f64 / (self.rollout_epoch_end - self.rollout_epoch_start) as f64;
        let span = self.rollout_max as f64 - self.rollout_min as f64;
        (self.rollout_min as f64 + progress * span).floor() as u32
    }
}

/// Soft Actor-Critic (docs/ARCHITECTURE.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    pub hidden: Vec<u32>,
    pub lr: f64,
    pub batch_size: u32,
    pub gamma: f32,
    pub tau: f32,
    /// Target entropy of automatic temperature tuning.
    pub target_entropy: f32,
    pub init_alpha: f32,
}

/// Probabilistic ensemble dynamics model and its trainer (docs/ARCHITECTURE.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub ensemble_size: u32,
    pub elites: u32,
    pub hidden: u32,
    pub hidden_layers: u32,
    /// One weight decay per linear layer, output layer last (hidden_layers + 1 values).
    pub weight_decay: Vec<f64>,
    pub lr: f64,
    pub holdout_ratio: f32,
    pub batch_size: u32,
    /// Stop once more than this many epochs in a row improved no member's holdout loss (the MBPO
    /// code's `max_epochs_since_update`: with 5, the sixth epoch without improvement stops).
    pub patience: u32,
    /// Upper bound on training epochs per model training (0 = none).
    pub max_train_epochs: u32,
}

/// Hyper-MDP (docs/ARCHITECTURE.md §5): state features, their scaling, actions, rewards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HyperConfig {
    /// Real steps per hyper-step (τ).
    pub hyper_step: u32,
    /// Knobs scheduled by each controller, in head order.
    pub controllers: Vec<Vec<Knob>>,
    /// Include training progress N_real in the state (off for AutoMBPO-SA).
    pub feature_progress: bool,
    /// Include the model loss in the state (off for AutoMBPO-SA).
    pub feature_model_loss: bool,
    /// Min-max scaling ranges [lo, hi] of the state features.
    pub model_loss_range: [f32; 2],
    pub value_loss_range: [f32; 2],
    pub policy_shift_range: [f32; 2],
    pub return_range: [f32; 2],
    /// Batch on which the value-loss feature is computed.
    pub value_loss_batch: u32,
    /// Recent real transitions over which the policy shift is measured.
    pub policy_shift_window: u32,
    /// Per-sample cap of |π_old(a|s) − π_new(a|s)|.
    pub policy_shift_clip: f32,
    pub initial_real_ratio: f32,
    pub initial_policy_updates: u32,
    pub initial_rollout_length: u32,
    pub ratio_factor: f32,
    pub policy_updates_min: u32,
    pub policy_updates_max: u32,
    pub rollout_max: u32,
    /// Per-epoch reward: (eval_return − baseline[epoch]) / reward_scale.
    pub reward_scale: f32,
    /// +bonus for skipping model training, −bonus for training.
    pub model_decision_bonus: f32,
}

impl HyperConfig {
    /// Knobs scheduled by any controller.
    pub fn scheduled(&self, knob: Knob) -> bool {
        self.controllers.iter().any(|c| c.contains(&knob))
    }

    /// Measured features every controller sees: progress and model loss (each optional), value
    /// loss, policy shift, return.
    pub fn measured_features(&self) -> usize {
        3 + usize::from(self.feature_progress) + usize::from(self.feature_model_loss)
    }

    /// The knobs whose current values controller `c` sees after the measured features, in head
    /// order: controller 0's, then, for a later controller, its own (the authors' `runner.py`
    /// and `mbpo.py` state layout). The model decision has no value to show.
    pub fn state_knobs(&self, c: usize) -> Vec<Knob> {
        let valued = |knobs: &[Knob]| knobs.iter().copied().filter(|k| *k != Knob::Model).collect::<Vec<_>>();
        let mut knobs = self.controllers.first().map(|k| valued(k)).unwrap_or_default();
        if c > 0 {
            knobs.extend(self.controllers.get(c).map(|k| valued(k)).unwrap_or_default());
        }
        knobs
    }

    /// Length of controller `c`'s state vector.
    pub fn state_dim(&self, c: usize) -> usize {
        self.measured_features() + self.state_knobs(c).len()
    }
}

/// Which learner trains the hyper-controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// AutoMBPO's PPO (docs/ARCHITECTURE.md §6).
    Ppo,
    /// RoR: value-based learning of the schedule (after Dong et al.), see `learner/src/ror.rs`.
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
    pub hidden: u32,
    pub init: ControllerInit,
    /// Standard deviation of the `normal` initialisation.
    pub init_std: f32,
    pub lr: f64,
    pub clip: f32,
    /// The first this many controllers act but are not trained: the authors' staged scheme, in
    /// which they come from an earlier run's `best` (`train --pretrained RUN_DIR` sets it).
    pub frozen_controllers: u32,
    /// Hyper-episodes per stage.
    pub episodes_per_stage: u32,
    /// Hyper-episodes in the whole run.
    pub total_episodes: u32,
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

/// Population-based training baseline (the paper's Appendix E, after Zhang et al. 2021):
/// after every epoch the bottom `truncation` of the members by evaluation return take a top
/// member's hyperparameters, networks and buffers, or re-draw their hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PbtConfig {
    /// Members trained side by side (the paper: 10).
    pub population: u32,
    /// Share of the population in the top and in the bottom group (the paper: 0.2).
    pub truncation: f32,
    /// Probability that a bottom member re-draws its hyperparameters instead of copying.
    pub resample_probability: f32,
    /// β is drawn log-uniformly from this range.
    pub real_ratio_range: [f32; 2],
    /// G is drawn uniformly from this inclusive range.
    pub policy_updates_range: [u32; 2],
    /// k is drawn uniformly from this inclusive range.
    pub rollout_range: [u32; 2],
    /// Real steps between model trainings, drawn from these.
    pub model_train_every: Vec<u32>,
    /// Every member also stores a snapshot every this many epochs, from which a re-assigned
    /// member resumes (0: snapshots only when a member is copied).
    pub checkpoint_every: u32,
    /// Bytes per snapshot chunk on the wire (every snapshot, PBT's and plain MBPO's).
    pub chunk_bytes: u32,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            preset: "paper-hopper".into(),
            env: EnvConfig::default(),
            mbpo: MbpoConfig::default(),
            sac: SacConfig::default(),
            model: ModelConfig::default(),
            hyper: HyperConfig::default(),
            learner: LearnerConfig::default(),
            pbt: PbtConfig::default(),
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        // The AutoMBPO code evaluates 10 episodes an epoch (softlearning's RLAlgorithm fixes
        // `_eval_n_episodes = 10` whatever the config says).
        Self { name: "Hopper".into(), eval_episodes: 10 }
    }
}

impl Default for MbpoConfig {
    fn default() -> Self {
        Self {
            epoch_length: 1000,
            n_epochs: 50,
            // The authors' eval.py: 95 epochs after 5000 exploration steps, 100k steps in all.
            eval_epochs: 95,
            init_exploration_steps: 5000,
            real_buffer_capacity: 1_000_000,
            rollout_every: 125,
            rollout_batch_size: 50_000,
            model_pool_epochs: 1,
            fixed_model_train_every: 250,
            checkpoint_every: 0,
            fixed: FixedSchedule::default(),
        }
    }
}

impl Default for FixedSchedule {
    fn default() -> Self {
        Self {
            real_ratio: 0.05,
            policy_updates: 20,
            rollout_epoch_start: 20,
            rollout_epoch_end: 150,
            rollout_min: 1,
            rollout_max: 15,
        }
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 5e-3,
            target_entropy: -1.0,
            init_alpha: 1.0,
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            ensemble_size: 7,
            elites: 5,
            hidden: 200,
            hidden_layers: 4,
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            lr: 1e-3,
            holdout_ratio: 0.2,
            batch_size: 256,
            patience: 5,
            max_train_epochs: 0,
        }
    }
}

impl Default for HyperConfig {
    fn default() -> Self {
        Self {
            hyper_step: 125,
            // The authors' train.py on MuJoCo: one controller; G stays at n_train_repeat and k
            // follows MBPO's ramp.
            controllers: vec![vec![Knob::Model, Knob::Ratio]],
            feature_progress: true,
            feature_model_loss: true,
            model_loss_range: [0.0, 0.01],
            value_loss_range: [0.0, 100.0],
            policy_shift_range: [0.0, 10.0],
            return_range: [0.0, 3000.0],
            value_loss_batch: 100_000,
            policy_shift_window: 5000,
            policy_shift_clip: 100.0,
            initial_real_ratio: 0.05,
            initial_policy_updates: 10,
            initial_rollout_length: 1,
            ratio_factor: 1.2,
            policy_updates_min: 1,
            policy_updates_max: 20,
            rollout_max: 15,
            reward_scale: 300.0,
            model_decision_bonus: 0.05,
        }
    }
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

impl Default for PbtConfig {
    fn default() -> Self {
        Self {
            population: 10,
            truncation: 0.2,
            resample_probability: 0.25,
            real_ratio_range: [0.01, 1.0],
            policy_updates_range: [1, 20],
            rollout_range: [1, 15],
            model_train_every: vec![125, 250, 500, 1000],
            checkpoint_every: 5,
            chunk_bytes: 4 << 20,
        }
    }
}

/// Env names a run may use: those with a Rust termination function for model
/// rollouts (the worker checks that each one has one).
pub const MODEL_ENVS: &[&str] = &[
    "Hopper",
    "Ant",
    "Humanoid",
    "HopperBullet",
    "Walker2dBullet",
    "HalfCheetahBullet",
    "Hopper-v5",
    "Ant-v5",
    "Humanoid-v5",
    "Walker2d-v5",
    "HalfCheetah-v5",
    "InvertedPendulum-v5",
    "Pendulum-v1",
    "HopperBulletEnv-v0",
    "Walker2DBulletEnv-v0",
    "HalfCheetahBulletEnv-v0",
];

/// Names accepted by [`RunConfig::preset`].
pub const PRESETS: &[&str] = &[
    "paper-hopper",
    "paper-ant",
    "paper-humanoid",
    "paper-hopperbullet",
    "paper-walker2dbullet",
    "paper-halfcheetahbullet",
    "smoke",
    "study-pendulum",
];

impl RunConfig {
    /// The named preset (docs/ARCHITECTURE.md §4–7), or [`ConfigError::UnknownPreset`].
    pub fn preset(name: &str) -> Result<Self> {
        let mut c = RunConfig { preset: name.to_string(), ..RunConfig::default() };
        match name {
            "paper-hopper" => {}
            "paper-ant" => {
                c.env.name = "Ant".into();
                c.sac.target_entropy = -4.0;
                c.mbpo.fixed.rollout_epoch_end = 100;
                c.mbpo.fixed.rollout_max = 25;
                c.hyper.rollout_max = 25;
                c.hyper.model_loss_range = [0.0, 1.0];
                c.hyper.value_loss_range = [0.0, 20.0];
                c.hyper.policy_shift_range = [0.0, 80.0];
                c.mbpo.eval_epochs = 145;
                c.learner.init = ControllerInit::GlorotUniform;
            }
            "paper-humanoid" => {
                c.env.name = "Humanoid".into();
                c.sac.target_entropy = -2.0;
                c.model.hidden = 400;
                c.mbpo.rollout_every = 250;
                c.mbpo.rollout_batch_size = 25_000;
                c.mbpo.model_pool_epochs = 5;
                c.mbpo.n_epochs = 100;
                c.mbpo.eval_epochs = 295;
                // MBPO's Humanoid config trains the model every 1000 steps.
                c.mbpo.fixed_model_train_every = 1000;
                c.mbpo.fixed.rollout_epoch_end = 300;
                c.mbpo.fixed.rollout_max = 25;
                c.hyper.hyper_step = 500;
                c.hyper.rollout_max = 25;
                c.hyper.model_loss_range = [0.0, 1.0];
                c.hyper.value_loss_range = [0.0, 100.0];
                c.hyper.policy_shift_range = [0.0, 10.0];
                c.learner.total_episodes = 200;
            }
            "paper-hopperbullet" => {
                pybullet(&mut c, "HopperBullet", -1.0, [0.0, 0.03], [0.0, 50.0], [0.0, 10.0]);
                c.mbpo.n_epochs = 30;
                c.learner.total_episodes = 200;
            }
            "paper-walker2dbullet" => {
                pybullet(&mut c, "Walker2dBullet", -3.0, [0.0, 0.03], [0.0, 100.0], [0.0, 50.0]);
                c.mbpo.n_epochs = 50;
                c.learner.total_episodes = 200;
            }
            "paper-halfcheetahbullet" => {
                pybullet(&mut c, "HalfCheetahBullet", -3.0, [0.0, 0.06], [0.0, 100.0], [0.0, 50.0]);
                c.mbpo.n_epochs = 20;
                c.mbpo.eval_epochs = 45;
                c.learner.total_episodes = 100;
            }
            "smoke" => smoke(&mut c),
            "study-pendulum" => study_pendulum(&mut c),
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        }
        // PBT searches the ranges the hyper-controller can reach on this env.
        if name != "smoke" && name != "study-pendulum" {
            c.pbt.rollout_range = [1, c.hyper.rollout_max];
            c.pbt.policy_updates_range = [c.hyper.policy_updates_min, c.hyper.policy_updates_max];
        }
        Ok(c)
    }

    /// Preset, then a TOML document of overrides, then `section.field=value` overrides.
    pub fn resolve(preset: &str, toml_text: Option<&str>, overrides: &[String]) -> Result<Self> {
        let base = Self::preset(preset)?;
        let mut value = toml::Value::try_from(&base).map_err(|e| ConfigError::Toml(e.to_string()))?;
        if let Some(text) = toml_text {
            let file: toml::Value = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
            merge(&mut value, file);
        }
        for item in overrides {
            apply_override(&mut value, item)?;
        }
        let config: RunConfig = value.try_into().map_err(|e: toml::de::Error| ConfigError::Toml(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// The config as TOML, arrays on one line (written next to every checkpoint, printed by
    /// `autombpo-learner config`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# config could not be rendered: {e}\n"))
    }

    /// Rejects out-of-range values, naming the field.
    pub fn validate(&self) -> Result<()> {
        let c = self;
        check(
            MODEL_ENVS.contains(&c.env.name.as_str()),
            "env.name",
            &format!(
                "`{}` has no termination function for model rollouts (known: {})",
                c.env.name,
                MODEL_ENVS.join(", ")
            ),
        )?;
        check(c.env.eval_episodes >= 1, "env.eval_episodes", "must be at least 1")?;
        let m = &c.mbpo;
        check(m.epoch_length >= 1, "mbpo.epoch_length", "must be at least 1")?;
        check(m.n_epochs >= 1, "mbpo.n_epochs", "must be at least 1")?;
        check(m.eval_epochs >= 1, "mbpo.eval_epochs", "must be at least 1")?;
        check(m.rollout_every >= 1, "mbpo.rollout_every", "must be at least 1")?;
        check(m.rollout_batch_size >= 1, "mbpo.rollout_batch_size", "must be at least 1")?;
        check(m.model_pool_epochs >= 1, "mbpo.model_pool_epochs", "must be at least 1")?;
        check(m.fixed_model_train_every >= 1, "mbpo.fixed_model_train_every", "must be at least 1")?;
        let needed = m.init_exploration_steps as u64 + m.epoch_length as u64 * m.eval_epochs.max(m.n_epochs) as u64;
        check(
            m.real_buffer_capacity as u64 >= m.init_exploration_steps as u64 + m.epoch_length as u64,
            "mbpo.real_buffer_capacity",
            &format!("must hold at least the exploration steps and one epoch (a run takes {needed})"),
        )?;
        check(in_ratio(m.fixed.real_ratio), "mbpo.fixed.real_ratio", "must be in (0, 1]")?;
        check(m.fixed.policy_updates >= 1, "mbpo.fixed.policy_updates", "must be at least 1")?;
        check(m.fixed.rollout_min >= 1, "mbpo.fixed.rollout_min", "must be at least 1")?;
        check(m.fixed.rollout_max >= m.fixed.rollout_min, "mbpo.fixed.rollout_max", "must be >= rollout_min")?;
        let s = &c.sac;
        check(
            !s.hidden.is_empty() && s.hidden.iter().all(|&h| h >= 1),
            "sac.hidden",
            "needs at least one layer, each >= 1",
        )?;
        check(positive(s.lr), "sac.lr", "must be positive and finite")?;
        check(s.batch_size >= 1, "sac.batch_size", "must be at least 1")?;
        check((0.0..=1.0).contains(&s.gamma), "sac.gamma", "must be in [0, 1]")?;
        check(s.tau > 0.0 && s.tau <= 1.0, "sac.tau", "must be in (0, 1]")?;
        check(s.target_entropy.is_finite(), "sac.target_entropy", "must be finite")?;
        check(s.init_alpha > 0.0 && s.init_alpha.is_finite(), "sac.init_alpha", "must be positive")?;
        let md = &c.model;
        check(md.ensemble_size >= 1, "model.ensemble_size", "must be at least 1")?;
        check(md.elites >= 1 && md.elites <= md.ensemble_size, "model.elites", "must be in [1, ensemble_size]")?;
        check(md.hidden >= 1, "model.hidden", "must be at least 1")?;
        check(md.hidden_layers >= 1, "model.hidden_layers", "must be at least 1")?;
        check(
            md.weight_decay.len() == md.hidden_layers as usize + 1,
            "model.weight_decay",
            "needs one value per linear layer (hidden_layers + 1)",
        )?;
        check(md.weight_decay.iter().all(|w| *w >= 0.0 && w.is_finite()), "model.weight_decay", "values must be >= 0")?;
        check(positive(md.lr), "model.lr", "must be positive and finite")?;
        check(md.holdout_ratio > 0.0 && md.holdout_ratio < 1.0, "model.holdout_ratio", "must be in (0, 1)")?;
        check(md.batch_size >= 1, "model.batch_size", "must be at least 1")?;
        check(md.patience >= 1, "model.patience", "must be at least 1")?;
        let h = &c.hyper;
        check(h.hyper_step >= 1, "hyper.hyper_step", "must be at least 1")?;
        check(m.epoch_length.is_multiple_of(h.hyper_step), "hyper.hyper_step", "must divide mbpo.epoch_length")?;
        check(!h.controllers.is_empty(), "hyper.controllers", "needs at least one controller")?;
        check(
            h.controllers.iter().all(|c| !c.is_empty()),
            "hyper.controllers",
            "a controller needs at least one knob",
        )?;
        let mut seen = Vec::new();
        for knob in h.controllers.iter().flatten() {
            check(!seen.contains(knob), "hyper.controllers", &format!("{knob:?} is scheduled twice"))?;
            seen.push(*knob);
        }
        for (name, range) in [
            ("hyper.model_loss_range", h.model_loss_range),
            ("hyper.value_loss_range", h.value_loss_range),
            ("hyper.policy_shift_range", h.policy_shift_range),
            ("hyper.return_range", h.return_range),
        ] {
            check(range[0].is_finite() && range[1].is_finite() && range[1] > range[0], name, "needs finite lo < hi")?;
        }
        check(h.value_loss_batch >= 1, "hyper.value_loss_batch", "must be at least 1")?;
        check(h.policy_shift_window >= 1, "hyper.policy_shift_window", "must be at least 1")?;
        check(h.policy_shift_clip > 0.0, "hyper.policy_shift_clip", "must be positive")?;
        check(in_ratio(h.initial_real_ratio), "hyper.initial_real_ratio", "must be in (0, 1]")?;
        check(h.ratio_factor > 1.0 && h.ratio_factor.is_finite(), "hyper.ratio_factor", "must be > 1")?;
        check(h.policy_updates_min >= 1, "hyper.policy_updates_min", "must be at least 1")?;
        check(
            h.policy_updates_max >= h.policy_updates_min,
            "hyper.policy_updates_max",
            "must be >= policy_updates_min",
        )?;
        check(
            (h.policy_updates_min..=h.policy_updates_max).contains(&h.initial_policy_updates),
            "hyper.initial_policy_updates",
            "must be within [policy_updates_min, policy_updates_max]",
        )?;
        check(h.rollout_max >= 1, "hyper.rollout_max", "must be at least 1")?;
        check(
            (1..=h.rollout_max).contains(&h.initial_rollout_length),
            "hyper.initial_rollout_length",
            "must be within [1, rollout_max]",
        )?;
        check(h.reward_scale > 0.0, "hyper.reward_scale", "must be positive")?;
        check(h.model_decision_bonus.is_finite(), "hyper.model_decision_bonus", "must be finite")?;
        let l = &c.learner;
        check(l.hidden >= 1, "learner.hidden", "must be at least 1")?;
        check(l.init_std > 0.0 && l.init_std.is_finite(), "learner.init_std", "must be positive and finite")?;
        check(
            (l.frozen_controllers as usize) < h.controllers.len(),
            "learner.frozen_controllers",
            "must leave at least one controller to train",
        )?;
        check(positive(l.lr), "learner.lr", "must be positive and finite")?;
        check(l.clip > 0.0 && l.clip < 1.0, "learner.clip", "must be in (0, 1)")?;
        check(l.episodes_per_stage >= 1, "learner.episodes_per_stage", "must be at least 1")?;
        check(l.total_episodes >= l.episodes_per_stage, "learner.total_episodes", "must be >= episodes_per_stage")?;
        check(l.minibatch_size >= 1, "learner.minibatch_size", "must be at least 1")?;
        check(l.baseline_runs >= 1, "learner.baseline_runs", "must be at least 1")?;
        check(l.ror_gamma >= 0.0 && l.ror_gamma <= 1.0, "learner.ror_gamma", "must be in [0, 1]")?;
        check(l.ror_target_every >= 1, "learner.ror_target_every", "must be at least 1")?;
        check(l.ror_replay >= 1, "learner.ror_replay", "must be at least 1")?;
        check((0.0..=1.0).contains(&l.ror_min_epsilon), "learner.ror_min_epsilon", "must be in [0, 1]")?;
        let p = &c.pbt;
        check(p.population >= 2, "pbt.population", "must be at least 2")?;
        check(p.truncation > 0.0 && p.truncation <= 0.5, "pbt.truncation", "must be in (0, 0.5]")?;
        check((0.0..=1.0).contains(&p.resample_probability), "pbt.resample_probability", "must be in [0, 1]")?;
        check(
            in_ratio(p.real_ratio_range[0])
                && in_ratio(p.real_ratio_range[1])
                && p.real_ratio_range[0] <= p.real_ratio_range[1],
            "pbt.real_ratio_range",
            "needs 0 < lo <= hi <= 1",
        )?;
        for (name, [lo, hi]) in
            [("pbt.policy_updates_range", p.policy_updates_range), ("pbt.rollout_range", p.rollout_range)]
        {
            check(lo >= 1 && lo <= hi, name, "needs 1 <= lo <= hi")?;
        }
        check(
            !p.model_train_every.is_empty() && p.model_train_every.iter().all(|&n| n >= 1),
            "pbt.model_train_every",
            "needs at least one value, each >= 1",
        )?;
        check(p.chunk_bytes >= 1024 && p.chunk_bytes <= 8 << 20, "pbt.chunk_bytes", "must be in [1 KiB, 8 MiB]")?;
        Ok(())
    }
}

fn pybullet(c: &mut RunConfig, env: &str, entropy: f32, model: [f32; 2], value: [f32; 2], shift: [f32; 2]) {
    c.env.name = env.into();
    c.sac.target_entropy = entropy;
    c.hyper.controllers = vec![vec![Knob::Model, Knob::Policy, Knob::Ratio]];
    c.hyper.model_loss_range = model;
    c.hyper.value_loss_range = value;
    c.hyper.policy_shift_range = shift;
    // The PyBullet runs keep k = 1 and use no ε-greedy exploration.
    c.hyper.rollout_max = 1;
    c.mbpo.fixed.rollout_max = 1;
    c.learner.epsilon_stages = 0;
    c.learner.init = ControllerInit::GlorotUniform;
}

/// The compute-scaled study problem: AutoMBPO's algorithm, hyper-MDP and PPO as the PyBullet
/// presets run them (one `[model, policy, ratio]` controller, no ε-greedy, Glorot
/// initialisation, k = 1), on gymnasium's Pendulum-v1 (200-step episodes). What sizes the
/// problem is scaled to a 200-step epoch, a fifth of the paper's: exploration (5 epochs), τ and
/// the rollout cadence (8 a epoch), plain MBPO's model-training interval (4 a epoch), the
/// rollout batch, the policy-shift window (5 epochs); the networks are narrower, the runs
/// shorter, the hyper-episodes fewer. Six epochs: plain MBPO reaches Pendulum's ceiling
/// (about −150) near 2400 real steps, so a run of 2200 ends while the schedule still decides
/// its return. Feature ranges are Pendulum's (the model loss as measured in such a run).
///
/// G starts at its maximum, 20 (MBPO's value), not the authors' 10: their walk of ±1 a
/// hyper-step from 10 takes 1 % of a paper run's ~800 hyper-steps but a fifth of a study run's
/// 48, and the first study run (docs/study/README.md) lost its return there. The paper's own
/// ablation varies these starting values. Stages of 20 hyper-episodes, as a run's final return
/// is bimodal and a stage mean of 10 could not tell stages apart.
fn study_pendulum(c: &mut RunConfig) {
    pybullet(c, "Pendulum-v1", -1.0, [0.0, 0.2], [0.0, 100.0], [0.0, 10.0]);
    c.hyper.return_range = [-1600.0, 0.0];
    c.sac.hidden = vec![64, 64];
    c.model.hidden = 64;
    c.mbpo.epoch_length = 200;
    c.mbpo.n_epochs = 6;
    c.mbpo.eval_epochs = 6;
    c.mbpo.init_exploration_steps = 1000;
    c.mbpo.real_buffer_capacity = 20_000;
    c.mbpo.rollout_every = 25;
    c.mbpo.rollout_batch_size = 10_000;
    c.mbpo.fixed_model_train_every = 50;
    c.hyper.hyper_step = 25;
    c.hyper.policy_shift_window = 1000;
    c.hyper.initial_policy_updates = 20;
    c.learner.total_episodes = 100;
    c.learner.episodes_per_stage = 20;
    c.learner.baseline_runs = 5;
    c.pbt.rollout_range = [1, 1];
    c.pbt.policy_updates_range = [c.hyper.policy_updates_min, c.hyper.policy_updates_max];
    c.pbt.model_train_every = vec![25, 50, 100, 200];
}

/// A run of the whole pipeline in minutes on 2 cores.
fn smoke(c: &mut RunConfig) {
    c.env.name = "InvertedPendulum-v5".into();
    c.env.eval_episodes = 2;
    c.sac.hidden = vec![64, 64];
    c.sac.batch_size = 64;
    c.sac.target_entropy = -1.0;
    c.model.ensemble_size = 3;
    c.model.elites = 2;
    c.model.hidden = 32;
    c.model.hidden_layers = 2;
    c.model.weight_decay = vec![2.5e-5, 5e-5, 1e-4];
    c.model.batch_size = 64;
    c.model.max_train_epochs = 5;
    c.mbpo.epoch_length = 200;
    c.mbpo.n_epochs = 2;
    c.mbpo.eval_epochs = 3;
    c.mbpo.init_exploration_steps = 200;
    c.mbpo.real_buffer_capacity = 10_000;
    c.mbpo.rollout_every = 50;
    c.mbpo.rollout_batch_size = 256;
    c.mbpo.fixed_model_train_every = 100;
    c.mbpo.fixed = FixedSchedule {
        real_ratio: 0.5,
        policy_updates: 2,
        rollout_epoch_start: 0,
        rollout_epoch_end: 2,
        rollout_min: 1,
        rollout_max: 3,
    };
    c.hyper.hyper_step = 50;
    c.hyper.rollout_max = 3;
    c.hyper.initial_real_ratio = 0.5;
    c.hyper.initial_policy_updates = 2;
    c.hyper.policy_updates_max = 4;
    c.hyper.value_loss_batch = 1000;
    c.hyper.policy_shift_window = 200;
    c.hyper.return_range = [0.0, 1000.0];
    c.hyper.model_loss_range = [0.0, 0.1];
    c.learner.hidden = 32;
    c.learner.episodes_per_stage = 2;
    c.learner.total_episodes = 4;
    c.learner.minibatch_size = 8;
    c.learner.updates_per_episode = 5;
    c.learner.epsilon_stages = 2;
    c.learner.baseline_runs = 1;
    c.pbt.population = 3;
    c.pbt.truncation = 0.34;
    c.pbt.resample_probability = 0.0;
    c.pbt.policy_updates_range = [1, 4];
    c.pbt.rollout_range = [1, 3];
    c.pbt.model_train_every = vec![50, 100];
    c.pbt.checkpoint_every = 0;
    c.pbt.chunk_bytes = 64 << 10;
}

fn check(ok: bool, field: &str, reason: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid { field: field.to_string(), reason: reason.to_string() })
    }
}

fn in_ratio(x: f32) -> bool {
    x > 0.0 && x <= 1.0
}

fn positive(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}

fn merge(base: &mut toml::Value, overlay: toml::Value) {
    match (base, overlay) {
        (toml::Value::Table(base), toml::Value::Table(overlay)) => {
            for (key, value) in overlay {
                match base.get_mut(&key) {
                    Some(existing) => merge(existing, value),
                    None => {
                        base.insert(key, value);
                    }
                }
            }
        }
        (slot, value) => *slot = value,
    }
}

/// Applies `a.b.c=value`, where value is TOML (`0.1`, `true`, `"Hopper"`, `[64, 64]`)
/// or, failing that, a bare string.
fn apply_override(root: &mut toml::Value, item: &str) -> Result<()> {
    let (path, raw) = item
        .split_once('=')
        .ok_or_else(|| ConfigError::Override(format!("`{item}` is not of the form section.field=value")))?;
    let path = path.trim();
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let mut node = root;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let table = node
            .as_table_mut()
            .ok_or_else(|| ConfigError::Override(format!("`{path}`: `{part}` is not inside a section")))?;
        if i + 1 == parts.len() {
            if !table.contains_key(*part) {
                return Err(ConfigError::Invalid { field: path.to_string(), reason: "no such field".into() });
            }
            table.insert(part.to_string(), value);
            return Ok(());
        }
        node = table
            .get_mut(*part)
            .ok_or_else(|| ConfigError::Invalid { field: path.to_string(), reason: "no such section".into() })?;
    }
    Err(ConfigError::Override(format!("`{item}` names no field")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_valid() {
        for name in PRESETS {
            RunConfig::preset(name).unwrap().validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn paper_numbers_are_exact() {
        let hopper = RunConfig::preset("paper-hopper").unwrap();
        assert_eq!(hopper.model.ensemble_size, 7);
        assert_eq!(hopper.model.elites, 5);
        assert_eq!(hopper.model.hidden, 200);
        assert_eq!(hopper.model.weight_decay, vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]);
        assert_eq!(hopper.hyper.hyper_step, 125);
        assert_eq!(hopper.hyper.controllers, vec![vec![Knob::Model, Knob::Ratio]]);
        assert_eq!((hopper.learner.init, hopper.learner.init_std), (ControllerInit::Normal, 0.04));
        assert_eq!((hopper.mbpo.fixed.policy_updates, hopper.mbpo.eval_epochs), (20, 95));
        assert_eq!(RunConfig::preset("paper-ant").unwrap().learner.init, ControllerInit::GlorotUniform);
        assert_eq!(hopper.mbpo.fixed.rollout_length(20), 1);
        assert_eq!(hopper.mbpo.fixed.rollout_length(150), 15);
        assert_eq!(hopper.mbpo.fixed.rollout_length(85), 8);
        let humanoid = RunConfig::preset("paper-humanoid").unwrap();
        assert_eq!((humanoid.hyper.hyper_step, humanoid.model.hidden, humanoid.mbpo.model_pool_epochs), (500, 400, 5));
        assert_eq!((humanoid.mbpo.rollout_every, humanoid.mbpo.rollout_batch_size), (250, 25_000));
        assert_eq!(humanoid.mbpo.fixed_model_train_every, 1000);
        let cheetah = RunConfig::preset("paper-halfcheetahbullet").unwrap();
        assert_eq!(cheetah.hyper.controllers, vec![vec![Knob::Model, Knob::Policy, Knob::Ratio]]);
        assert_eq!((cheetah.mbpo.fixed.policy_updates, cheetah.learner.epsilon_stages), (20, 0));
        assert_eq!(cheetah.learner.init, ControllerInit::GlorotUniform);
        assert_eq!(cheetah.hyper.model_loss_range, [0.0, 0.06]);
    }

    #[test]
    fn each_controller_sees_controller_zeros_knobs_then_its_own() {
        let hopper = RunConfig::preset("paper-hopper").unwrap().hyper;
        assert_eq!((hopper.state_knobs(0), hopper.state_dim(0)), (vec![Knob::Ratio], 6));
        let bullet = RunConfig::preset("paper-hopperbullet").unwrap().hyper;
        assert_eq!((bullet.state_knobs(0), bullet.state_dim(0)), (vec![Knob::Policy, Knob::Ratio], 7));
        let staged = HyperConfig {
            controllers: vec![vec![Knob::Model, Knob::Ratio], vec![Knob::Policy], vec![Knob::Rollout]],
            ..hopper
        };
        assert_eq!(staged.state_knobs(1), vec![Knob::Ratio, Knob::Policy]);
        assert_eq!((staged.state_knobs(2), staged.state_dim(2)), (vec![Knob::Ratio, Knob::Rollout], 7));
    }

    #[test]
    fn overrides_and_toml_apply_in_order() {
        let toml_text = "[sac]\nbatch_size = 128\n[env]\nname = \"Walker2d-v5\"\n";
        let c = RunConfig::resolve(
            "smoke",
            Some(toml_text),
            &["sac.batch_size=32".into(), "hyper.controllers=[[\"model\"]]".into(), "env.name=Ant".into()],
        )
        .unwrap();
        assert_eq!(c.sac.batch_size, 32);
        assert_eq!(c.env.name, "Ant");
        assert_eq!(c.hyper.controllers, vec![vec![Knob::Model]]);
    }

    #[test]
    fn invalid_values_name_the_field() {
        for (item, field) in [
            ("hyper.initial_real_ratio=1.5", "hyper.initial_real_ratio"),
            ("mbpo.fixed.real_ratio=0.0", "mbpo.fixed.real_ratio"),
            ("model.elites=9", "model.elites"),
            ("sac.nonexistent=1", "sac.nonexistent"),
            ("hyper.hyper_step=7", "hyper.hyper_step"),
            ("env.name=CartPole-v1", "env.name"),
        ] {
            match RunConfig::resolve("paper-hopper", None, &[item.to_string()]) {
                Err(ConfigError::Invalid { field: f, .. }) => assert_eq!(f, field, "{item}"),
                other => panic!("{item}: expected an Invalid error, got {other:?}"),
            }
        }
        assert!(matches!(
            RunConfig::resolve("paper-hopper", None, &["sac.batch_size=-3".into()]),
            Err(ConfigError::Toml(_))
        ));
        assert!(matches!(RunConfig::preset("paper-cartpole"), Err(ConfigError::UnknownPreset(_))));
    }

    #[test]
    fn resolved_config_shows_the_trained_controllers() {
        let shown = |preset: &str| RunConfig::preset(preset).unwrap().to_toml();
        assert!(shown("paper-hopper").contains(r#"controllers = [["model", "ratio"]]"#), "{}", shown("paper-hopper"));
        assert!(shown("paper-hopperbullet").contains(r#"controllers = [["model", "policy", "ratio"]]"#));
    }

    #[test]
    fn config_round_trips_through_toml() {
        let c = RunConfig::preset("paper-ant").unwrap();
        let back = RunConfig::resolve("paper-hopper", Some(&c.to_toml()), &[]).unwrap();
        assert_eq!(back, c);
    }
}
