//! Saving and loading a controller's parameters, loading an earlier run's leading controllers,
//! and in-memory parameter snapshots.

use std::path::Path;

use autombpo_proto::config::{Algorithm, HyperConfig};
use autombpo_proto::RunConfig;
use tch::Tensor;

use super::HyperController;
use crate::error::{Error, Result};

impl HyperController {
    /// Loads the controllers of an earlier run that lead this run's list (the authors' staged
    /// scheme: `runner.py` restores them from `controller<i>/best`) from `checkpoint`, written
    /// by a run with `config`; returns how many were loaded.
    pub fn load_leading(&mut self, config: &RunConfig, checkpoint: &Path, own: &HyperConfig) -> Result<usize> {
        let earlier = &config.hyper;
        let n = earlier.controllers.len();
        let leading = own.controllers.get(..n).is_some_and(|c| c == earlier.controllers.as_slice());
        if !leading
            || earlier.feature_progress != own.feature_progress
            || earlier.feature_model_loss != own.feature_model_loss
        {
            return Err(Error::Usage(format!(
                "{}: its controllers {:?} (progress {}, model loss {}) do not lead this run's {:?}",
                checkpoint.display(),
                earlier.controllers,
                earlier.feature_progress,
                earlier.feature_model_loss,
                own.controllers
            )));
        }
        let mut learner = config.learner.clone();
        learner.algorithm = Algorithm::Ppo;
        learner.value_baseline = false;
        let mut donor = HyperController::new(earlier, &learner, 0)?;
        donor.networks.vs.load(checkpoint)?;
        let ours = self.networks.vs.variables();
        let prefixes: Vec<String> = (0..n).map(|c| format!("controller{c}.")).collect();
        let mut copied = Vec::new();
        for (name, value) in donor.snapshot() {
            if !prefixes.iter().any(|p| name.starts_with(p)) || name.contains(".value.") {
                continue;
            }
            match ours.get(&name) {
                Some(var) if var.size() == value.size() => copied.push((name, value)),
                _ => return Err(Error::Usage(format!("{}: {name} does not fit this run", checkpoint.display()))),
            }
        }
        self.restore(&copied);
        Ok(n)
    }

    /// Writes the parameters and version atomically (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp");
        self.networks.vs.save(&tmp)?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
        crate::store::write_atomic(
            &path.with_extension("json"),
            format!("{{\"version\": {}}}\n", self.version).as_bytes(),
        )
    }

    /// Loads parameters (and version) written by [`save`](Self::save).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.networks.vs.load(path)?;
        self.rule.loaded(&self.networks)?;
        let meta = std::fs::read_to_string(path.with_extension("json")).map_err(|e| Error::io(path, e))?;
        let meta: serde_json::Value =
            serde_json::from_str(&meta).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))?;
        self.version = meta["version"].as_u64().unwrap_or(0);
        Ok(())
    }

    /// Copies of every parameter, to restore with [`restore`](Self::restore).
    pub fn snapshot(&self) -> Vec<(String, Tensor)> {
        let mut params: Vec<(String, Tensor)> =
            self.networks.vs.variables().into_iter().map(|(name, t)| (name, t.detach().copy())).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        params
    }

    pub fn restore(&mut self, snapshot: &[(String, Tensor)]) {
        let mut vars = self.networks.vs.variables();
        tch::no_grad(|| {
            for (name, value) in snapshot {
                if let Some(var) = vars.get_mut(name) {
                    var.copy_(value);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::ppo::Ppo;
    use crate::controller::Sample;
    use autombpo_proto::Knob;

    /// The staged scheme: controllers loaded from an earlier run act with its parameters and
    /// are not trained; the new controller is.
    #[test]
    fn leading_controllers_load_from_an_earlier_run_and_stay_frozen() {
        let dir = std::env::temp_dir().join(format!("autombpo-staged-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = RunConfig::preset("paper-hopper").unwrap();
        let earlier = HyperController::new(&first.hyper, &first.learner, 3).unwrap();
        let path = dir.join("best.ot");
        earlier.save(&path).unwrap();

        let mut second = first.clone();
        second.hyper.controllers.push(vec![Knob::Policy]);
        second.learner.frozen_controllers = 1;
        let mut staged = HyperController::new(&second.hyper, &second.learner, 4).unwrap();
        assert_eq!(staged.load_leading(&first, &path, &second.hyper).unwrap(), 1);
        let loaded = staged.snapshot();
        for ((name, a), (_, b)) in
            earlier.snapshot().iter().zip(loaded.iter().filter(|(n, _)| n.starts_with("controller0.")))
        {
            assert!(a.allclose(b, 0.0, 0.0, false), "{name} was not loaded");
        }
        let samples: Vec<Sample> = (0..2)
            .map(|c| Sample {
                controller: c,
                state: vec![0.3; second.hyper.state_dim(c)],
                heads: vec![1; second.hyper.controllers[c].len()],
                old_logps: vec![-1.0; second.hyper.controllers[c].len()],
                return_to_go: 1.0,
            })
            .collect();
        Ppo::new(&second.learner).update(&mut staged.networks, &samples, 5, 2).unwrap();
        for ((name, before), (_, after)) in loaded.iter().zip(staged.snapshot().iter()) {
            let same = before.allclose(after, 0.0, 0.0, false);
            assert_eq!(same, name.starts_with("controller0."), "{name}");
        }
        let mismatched = RunConfig::preset("paper-hopperbullet").unwrap();
        assert!(staged.load_leading(&mismatched, &path, &second.hyper).is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn save_load_restores_parameters_and_version() {
        let config = RunConfig::preset("smoke").unwrap();
        let dir = std::env::temp_dir().join(format!("autombpo-ctl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut a = HyperController::new(&config.hyper, &config.learner, 3).unwrap();
        let samples = vec![Sample {
            controller: 0,
            state: vec![0.5; config.hyper.state_dim(0)],
            heads: vec![1, 2],
            old_logps: vec![-0.7, -1.1],
            return_to_go: 1.0,
        }];
        Ppo::new(&config.learner).update(&mut a.networks, &samples, 3, 1).unwrap();
        a.version = 1;
        let path = dir.join("current.ot");
        a.save(&path).unwrap();
        let mut b = HyperController::new(&config.hyper, &config.learner, 4).unwrap();
        b.load(&path).unwrap();
        assert_eq!(b.version(), 1);
        for ((na, ta), (_, tb)) in a.snapshot().iter().zip(b.snapshot().iter()) {
            assert!(ta.allclose(tb, 0.0, 0.0, false), "{na} differs");
        }
        std::fs::remove_dir_all(dir).unwrap();
    }
}
