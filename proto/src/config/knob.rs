//! The hyperparameters the hyper-controller schedules, one discrete head each.

use serde::{Deserialize, Serialize};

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
    /// The knob's name as the config writes it (its serde name), which also names its head's
    /// parameters in a controller checkpoint.
    pub fn name(self) -> &'static str {
        match self {
            Knob::Model => "model",
            Knob::Ratio => "ratio",
            Knob::Policy => "policy",
            Knob::Rollout => "rollout",
        }
    }

    /// Number of discrete actions of this knob's head.
    pub fn n_actions(self) -> usize {
        match self {
            Knob::Model => 2,
            Knob::Ratio | Knob::Policy | Knob::Rollout => 3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_knobs_name_is_its_serde_name() {
        for knob in [Knob::Model, Knob::Ratio, Knob::Policy, Knob::Rollout] {
            assert_eq!(serde_json::to_string(&knob).unwrap(), format!("\"{}\"", knob.name()));
        }
    }
}
