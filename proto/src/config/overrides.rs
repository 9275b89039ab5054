//! Layering a preset, a TOML document and `section.field=value` (`--set`) overrides.

use super::RunConfig;
use crate::error::{ConfigError, Result};

impl RunConfig {
    /// Preset, then a TOML document of overrides, then `section.field=value` overrides.
    pub fn resolve(preset: &str, toml_text: Option<&str>, overrides: &[String]) -> Result<Self> {
        Self::resolve_over(Self::preset(preset)?, toml_text, overrides)
    }

    /// As [`RunConfig::resolve`], from `base` instead of a named preset (a preset file).
    pub fn resolve_over(base: RunConfig, toml_text: Option<&str>, overrides: &[String]) -> Result<Self> {
        let mut value = toml::Value::try_from(&base).map_err(|e| ConfigError::Toml(e.to_string()))?;
        // A default `env.termination` is left out of the text form; `--set env.termination.*`
        // needs its table to be there.
        if let Some(env) = value.get_mut("env").and_then(toml::Value::as_table_mut) {
            if !env.contains_key("termination") {
                let rule =
                    toml::Value::try_from(&base.env.termination).map_err(|e| ConfigError::Toml(e.to_string()))?;
                env.insert("termination".into(), rule);
            }
        }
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
            let omitted = path.strip_prefix("pbt.").is_some_and(|f| super::pbt::OMITTED_AT_DEFAULT.contains(&f));
            if !table.contains_key(*part) && !omitted {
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
    use crate::config::Knob;

    #[test]
    fn fields_left_out_at_their_defaults_can_still_be_set() {
        let sets = ["pbt.perturb_probability=1".into(), "pbt.start_model_train_every=[25, 50]".into()];
        let c = RunConfig::resolve("study-pendulum", None, &sets).unwrap();
        assert_eq!((c.pbt.perturb_probability, c.pbt.start_model_train_every), (1.0, Some(vec![25, 50])));
        let err = RunConfig::resolve("study-pendulum", None, &["pbt.perturbed=1".into()]).unwrap_err();
        assert!(err.to_string().contains("pbt.perturbed"), "{err}");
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
    fn resolved_config_shows_the_trained_controllers() {
        let shown = |preset: &str| RunConfig::preset(preset).unwrap().to_toml();
        assert!(shown("paper-hopper").contains(r#"controllers = [["model", "ratio"]]"#), "{}", shown("paper-hopper"));
        assert!(shown("paper-hopperbullet").contains(r#"controllers = [["model", "policy", "ratio"]]"#));
    }

    #[test]
    fn a_default_termination_is_left_out_of_the_printed_config() {
        for name in crate::config::PRESETS {
            let text = RunConfig::preset(name).unwrap().to_toml();
            assert!(!text.contains("termination"), "{name} prints as before [env.termination] existed:\n{text}");
        }
        let declared = RunConfig::resolve("smoke", None, &["env.termination.rule=never".into()]).unwrap();
        assert!(declared.to_toml().contains("[env.termination]\nrule = \"never\""), "{}", declared.to_toml());
    }

    #[test]
    fn config_round_trips_through_toml() {
        let c = RunConfig::preset("paper-ant").unwrap();
        let back = RunConfig::resolve("paper-hopper", Some(&c.to_toml()), &[]).unwrap();
        assert_eq!(back, c);
    }
}
