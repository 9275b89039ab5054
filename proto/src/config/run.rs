//! `RunConfig`: every section of a run's config, and the checks that span sections.

use serde::{Deserialize, Serialize};

use super::validate::require;
use super::{EnvConfig, HyperConfig, LearnerConfig, MbpoConfig, ModelConfig, PbtConfig, SacConfig};
use crate::error::Result;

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

impl RunConfig {
    /// Rejects out-of-range values, naming the field.
    pub fn validate(&self) -> Result<()> {
        self.env.check()?;
        self.mbpo.check()?;
        self.sac.check()?;
        self.model.check()?;
        self.hyper.check()?;
        require(
            self.mbpo.epoch_length.is_multiple_of(self.hyper.hyper_step),
            "hyper.hyper_step",
            "must divide mbpo.epoch_length",
        )?;
        self.learner.check()?;
        require(
            (self.learner.frozen_controllers as usize) < self.hyper.controllers.len(),
            "learner.frozen_controllers",
            "must leave at least one controller to train",
        )?;
        self.pbt.check()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TerminationRule;
    use crate::error::ConfigError;

    #[test]
    fn invalid_values_name_the_field() {
        for (item, field) in [
            ("hyper.initial_real_ratio=1.5", "hyper.initial_real_ratio"),
            ("mbpo.fixed.real_ratio=0.0", "mbpo.fixed.real_ratio"),
            ("model.elites=9", "model.elites"),
            ("sac.nonexistent=1", "sac.nonexistent"),
            ("hyper.hyper_step=7", "hyper.hyper_step"),
            ("env.name=CartPole-v1", "env.termination"),
            ("env.termination.rule=bounds", "env.termination.bounds"),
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
        assert!(matches!(RunConfig::preset("paper-cartpole"), Err(ConfigError::UnknownPreset { .. })));
    }

    #[test]
    fn any_env_runs_once_its_termination_is_declared() {
        let refused = RunConfig::resolve("smoke", None, &["env.name=Swimmer-v5".into()]).unwrap_err().to_string();
        assert!(refused.contains("Swimmer-v5") && refused.contains("[env.termination]"), "{refused}");
        assert!(refused.contains("env.termination.rule=never"), "the error says how to declare one: {refused}");
        let never =
            RunConfig::resolve("smoke", None, &["env.name=Swimmer-v5".into(), "env.termination.rule=never".into()]);
        assert_eq!(never.unwrap().env.termination.rule, TerminationRule::Never);
        let toml_text = "[env]\nname = \"point\"\n[env.termination]\nrule = \"bounds\"\n\
                         bounds = [{ index = 0, min = -2.0, max = 2.0 }, { index = 1, max = 2.0 }]\n";
        let bounded = RunConfig::resolve("smoke", Some(toml_text), &[]).unwrap();
        let b = &bounded.env.termination.bounds;
        assert_eq!((b.len(), b[1].min, b[1].max), (2, f32::NEG_INFINITY, 2.0));
        let back = RunConfig::resolve("smoke", Some(&bounded.to_toml()), &[]).unwrap();
        assert_eq!(back, bounded, "a declared rule survives the resolved config's TOML");
        let reversed = "[env]\nname = \"point\"\n[env.termination]\nrule = \"bounds\"\nbounds = [{ index = 0, min = 1.0, max = 0.0 }]\n";
        assert!(matches!(
            RunConfig::resolve("smoke", Some(reversed), &[]),
            Err(ConfigError::Invalid { field, .. }) if field == "env.termination.bounds"
        ));
        let stray = ["env.termination.bounds=[{ index = 0, max = 1.0 }]".to_string()];
        assert!(RunConfig::resolve("paper-hopper", None, &stray).is_err(), "bounds without rule = bounds");
    }
}
