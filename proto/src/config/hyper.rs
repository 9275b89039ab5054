//! `[hyper]`: the hyper-MDP's settings (Lai et al. 2021, §3; docs/ARCHITECTURE.md §5): state
//! features and their scaling, the action heads' steps and bounds, the reward's terms. The
//! formulas that use them are in the worker's `hyper::mdp`.

use serde::{Deserialize, Serialize};

use super::validate::{in_ratio, require};
use crate::error::Result;

/// Hyperparameters the hyper-controller can schedule (docs/ARCHITECTURE.md §1); what each one
/// is and does is the knob table, `knob.rs`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Knob {
    /// Train the dynamics model now or skip.
    Model,
    /// Real ratio β.
    Ratio,
    /// SAC updates per real step G.
    Policy,
    /// Rollout length k.
    Rollout,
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
    /// Min-max scaling range [lo, hi] of the model-loss feature (the env's, `calibrate`
    /// measures it).
    pub model_loss_range: [f32; 2],
    /// Scaling range of the value-loss feature.
    pub value_loss_range: [f32; 2],
    /// Scaling range of the policy-shift feature.
    pub policy_shift_range: [f32; 2],
    /// Scaling range of the evaluation-return feature.
    pub return_range: [f32; 2],
    /// Batch on which the value-loss feature is computed.
    pub value_loss_batch: u32,
    /// Recent real transitions over which the policy shift is measured.
    pub policy_shift_window: u32,
    /// Per-sample cap of |π_old(a|s) − π_new(a|s)|.
    pub policy_shift_clip: f32,
    /// β at a run's start when a controller schedules it.
    pub initial_real_ratio: f32,
    /// G at a run's start when a controller schedules it.
    pub initial_policy_updates: u32,
    /// k at a run's start when a controller schedules it.
    pub initial_rollout_length: u32,
    /// The ratio head's step: β ÷ or × this.
    pub ratio_factor: f32,
    /// Lowest G the policy head reaches.
    pub policy_updates_min: u32,
    /// Highest G the policy head reaches; G / this is G's state feature.
    pub policy_updates_max: u32,
    /// Longest k the rollout head reaches; k / this is k's state feature.
    pub rollout_max: u32,
    /// Per-epoch reward: (eval_return − baseline[epoch]) / reward_scale.
    pub reward_scale: f32,
    /// +bonus for skipping model training, −bonus for training.
    pub model_decision_bonus: f32,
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

impl HyperConfig {
    /// Rejects out-of-range values of this section, naming the field.
    pub(super) fn check(&self) -> Result<()> {
        let h = self;
        require(h.hyper_step >= 1, "hyper.hyper_step", "must be at least 1")?;
        require(!h.controllers.is_empty(), "hyper.controllers", "needs at least one controller")?;
        require(
            h.controllers.iter().all(|c| !c.is_empty()),
            "hyper.controllers",
            "a controller needs at least one knob",
        )?;
        let mut seen = Vec::new();
        for knob in h.controllers.iter().flatten() {
            require(!seen.contains(knob), "hyper.controllers", &format!("{knob:?} is scheduled twice"))?;
            seen.push(*knob);
        }
        for (name, range) in [
            ("hyper.model_loss_range", h.model_loss_range),
            ("hyper.value_loss_range", h.value_loss_range),
            ("hyper.policy_shift_range", h.policy_shift_range),
            ("hyper.return_range", h.return_range),
        ] {
            require(range[0].is_finite() && range[1].is_finite() && range[1] > range[0], name, "needs finite lo < hi")?;
        }
        require(h.value_loss_batch >= 1, "hyper.value_loss_batch", "must be at least 1")?;
        require(h.policy_shift_window >= 1, "hyper.policy_shift_window", "must be at least 1")?;
        require(h.policy_shift_clip > 0.0, "hyper.policy_shift_clip", "must be positive")?;
        require(in_ratio(h.initial_real_ratio), "hyper.initial_real_ratio", "must be in (0, 1]")?;
        require(h.ratio_factor > 1.0 && h.ratio_factor.is_finite(), "hyper.ratio_factor", "must be > 1")?;
        require(h.policy_updates_min >= 1, "hyper.policy_updates_min", "must be at least 1")?;
        require(
            h.policy_updates_max >= h.policy_updates_min,
            "hyper.policy_updates_max",
            "must be >= policy_updates_min",
        )?;
        require(
            (h.policy_updates_min..=h.policy_updates_max).contains(&h.initial_policy_updates),
            "hyper.initial_policy_updates",
            "must be within [policy_updates_min, policy_updates_max]",
        )?;
        require(h.rollout_max >= 1, "hyper.rollout_max", "must be at least 1")?;
        require(
            (1..=h.rollout_max).contains(&h.initial_rollout_length),
            "hyper.initial_rollout_length",
            "must be within [1, rollout_max]",
        )?;
        require(h.reward_scale > 0.0, "hyper.reward_scale", "must be positive")?;
        require(h.model_decision_bonus.is_finite(), "hyper.model_decision_bonus", "must be finite")?;
        Ok(())
    }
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
        let valued = |knobs: &[Knob]| knobs.iter().copied().filter(|k| k.valued()).collect::<Vec<_>>();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunConfig;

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
}
