//! The learned dynamics model of MBPO (Janner et al. 2019, §4.1 and appendix C): a probabilistic
//! ensemble over normalised `obs ‖ act` predicting the Gaussian of `(Δobs, reward)`; a prediction
//! samples from the Gaussian of one chosen member, and `next_obs = obs + Δobs`.

use tch::{Device, Tensor};

use super::ensemble::{Ensemble, EnsembleSpec};
use super::error::{Error, Result};
use super::rng::Rng;
use super::snapshot::{to_usize, AgentState};
use super::tensor::KIND;

/// Ensemble + input normaliser + elite set.
#[derive(Debug)]
pub struct TransitionModel {
    ensemble: Ensemble,
    obs_dim: usize,
    act_dim: usize,
    /// `[1, obs+act]` mean and standard deviation of the training inputs.
    input_mean: Tensor,
    input_std: Tensor,
    elites: Vec<usize>,
}

impl TransitionModel {
    /// An untrained model; every member counts as an elite until the first training.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &autombpo_proto::config::ModelConfig,
        rng: &mut Rng,
        device: Device,
    ) -> Result<Self> {
        let spec = EnsembleSpec {
            members: config.ensemble_size as usize,
            in_dim: obs_dim + act_dim,
            out_dim: obs_dim + 1,
            hidden: config.hidden as usize,
            hidden_layers: config.hidden_layers as usize,
            weight_decay: config.weight_decay.clone(),
            lr: config.lr,
        };
        let members = spec.members;
        let ensemble = Ensemble::new(spec, rng, device)?;
        let in_dim = (obs_dim + act_dim) as i64;
        Ok(TransitionModel {
            ensemble,
            obs_dim,
            act_dim,
            input_mean: Tensor::zeros([1, in_dim], (KIND, device)),
            input_std: Tensor::ones([1, in_dim], (KIND, device)),
            elites: (0..members).collect(),
        })
    }

    pub fn ensemble(&self) -> &Ensemble {
        &self.ensemble
    }

    pub fn ensemble_mut(&mut self) -> &mut Ensemble {
        &mut self.ensemble
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn device(&self) -> Device {
        self.ensemble.device()
    }

    /// Members used for rollouts (best on holdout at the last training).
    pub fn elites(&self) -> &[usize] {
        &self.elites
    }

    /// Sets the rollout members without training (the benchmarks time an untrained model).
    pub fn set_elites(&mut self, elites: Vec<usize>) {
        self.elites = elites;
    }

    /// Ensemble, normaliser and elites into `state` (prefix `model.`).
    pub fn save_state(&self, state: &mut AgentState) -> Result<()> {
        self.ensemble.save_state(state)?;
        state.put_tensor("model.input_mean".into(), &self.input_mean)?;
        state.put_tensor("model.input_std".into(), &self.input_std)?;
        state.put_words("model.elites".into(), self.elites.iter().map(|&e| e as u64).collect());
        Ok(())
    }

    /// The inverse of [`TransitionModel::save_state`]; shapes must match.
    pub fn load_state(&mut self, state: &AgentState) -> Result<()> {
        self.ensemble.load_state(state)?;
        state.copy_into("model.input_mean", &self.input_mean)?;
        state.copy_into("model.input_std", &self.input_std)?;
        let members = self.ensemble.spec().members;
        let elites = state
            .words("model.elites")?
            .iter()
            .map(|&e| {
                to_usize("model.elites", e as i64).and_then(|e| {
                    if e < members {
                        Ok(e)
                    } else {
                        Err(Error::invalid("snapshot", format!("elite {e} of {members} members")))
                    }
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if elites.is_empty() {
            return Err(Error::invalid("snapshot", "no elites"));
        }
        self.elites = elites;
        Ok(())
    }

    /// Fits the normaliser to raw inputs `[N, obs+act]` (σ below 1e-12 is taken as 1, as MBPO).
    pub fn fit_normalizer(&mut self, inputs: &Tensor) {
        tch::no_grad(|| {
            self.input_mean = inputs.mean_dim(0, true, KIND);
            let std = inputs.std_dim(0, false, true);
            self.input_std = std.where_self(&std.ge(1e-12), &std.ones_like());
        });
    }

    /// Normalised model inputs `[N, obs+act]` from raw `obs ‖ act`.
    pub fn normalize(&self, inputs: &Tensor) -> Tensor {
        (inputs - &self.input_mean) / &self.input_std
    }

    /// Training targets `[N, obs+1]`: `(next_obs − obs, reward)`.
    pub fn targets(obs: &Tensor, reward: &Tensor, next_obs: &Tensor) -> Tensor {
        Tensor::cat(&[next_obs - obs, reward.view([-1, 1])], 1)
    }

    /// Samples `(next_obs [N, obs], reward [N, 1])` from member `member`'s Gaussian for raw
    /// `obs [N, obs]`, `act [N, act]`; `noise` is standard normal `[N, obs+1]`.
    pub fn sample_member(&self, member: usize, obs: &Tensor, act: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
        if member >= self.ensemble.spec().members {
            return Err(Error::Dim { what: "model member", expected: self.ensemble.spec().members, got: member });
        }
        Ok(tch::no_grad(|| {
            let x = self.normalize(&Tensor::cat(&[obs, act], 1));
            let (mean, logvar) = self.ensemble.forward_member(member, &x);
            let sample = mean + (logvar * 0.5).exp() * noise;
            let d = self.obs_dim as i64;
            (obs + sample.narrow(1, 0, d), sample.narrow(1, d, 1))
        }))
    }

    /// The mean of the elites' holdout MSE given per-member MSEs.
    pub(crate) fn elite_mean(&self, per_member: &[f64]) -> f64 {
        self.elites.iter().map(|&i| per_member[i]).sum::<f64>() / self.elites.len().max(1) as f64
    }
}
