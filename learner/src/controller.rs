//! The hyper-controller and its PPO update (Lai et al. 2021, §4 and Appendix C;
//! PPO's clipped objective from Schulman et al. 2017, §3).
//!
//! Each controller schedules a few knobs; each knob has its own network (one
//! hidden layer of tanh units → logits). A controller's action is one index
//! per head and its log-prob the sum of the heads' log-probs. As in the paper
//! there is no value function and no entropy bonus: the advantage is the
//! undiscounted return-to-go of the hyper-episode. A learned value baseline
//! and advantage normalisation are options, off by default.

use std::path::Path;

use autombpo_proto::config::{Algorithm, HyperConfig, LearnerConfig};
use autombpo_proto::{ControllerAction, Knob};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};

/// One training sample of one controller: a state, the action taken there,
/// its log-prob when taken, and the return-to-go that followed.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub controller: usize,
    pub state: Vec<f32>,
    pub heads: Vec<u32>,
    pub old_logp: f32,
    pub return_to_go: f32,
}

/// What one PPO update did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    pub loss: f64,
    pub clip_fraction: f64,
    pub value_loss: f64,
    pub steps: usize,
}

pub(crate) struct ControllerNet {
    pub(crate) heads: Vec<nn::Sequential>,
    pub(crate) n_actions: Vec<i64>,
    value: Option<nn::Sequential>,
}

/// All controllers of a run, their optimiser and a policy version.
pub struct HyperController {
    pub(crate) vs: nn::VarStore,
    pub(crate) nets: Vec<ControllerNet>,
    pub(crate) opt: nn::Optimizer,
    pub(crate) state_dim: usize,
    clip: f64,
    normalize_advantage: bool,
    pub(crate) version: u64,
    pub(crate) rng: StdRng,
    /// RoR's value learner state; `None` for PPO, whose heads are policies.
    pub(crate) ror: Option<crate::ror::RorState>,
}

/// One network per head of every controller (their outputs are logits for PPO, action
/// values for RoR).
pub(crate) fn build_nets(vs: &nn::VarStore, hyper: &HyperConfig, learner: &LearnerConfig) -> Vec<ControllerNet> {
    let state_dim = hyper.state_dim() as i64;
    let hidden = learner.hidden as i64;
    hyper
        .controllers
        .iter()
        .enumerate()
        .map(|(c, knobs)| {
            let root = vs.root() / format!("controller{c}");
            ControllerNet {
                heads: knobs
                    .iter()
                    .map(|knob| mlp(&root / knob_name(*knob), state_dim, hidden, knob.n_actions() as i64))
                    .collect(),
                n_actions: knobs.iter().map(|k| k.n_actions() as i64).collect(),
                value: (learner.value_baseline && learner.algorithm == Algorithm::Ppo)
                    .then(|| mlp(&root / "value", state_dim, hidden, 1)),
            }
        })
        .collect()
}

fn mlp(path: nn::Path, input: i64, hidden: i64, output: i64) -> nn::Sequential {
    nn::seq().add(nn::linear(&path / "hidden", input, hidden, Default::default())).add_fn(|x| x.tanh()).add(nn::linear(
        &path / "out",
        hidden,
        output,
        Default::default(),
    ))
}

impl HyperController {
    pub fn new(hyper: &HyperConfig, learner: &LearnerConfig, seed: u64) -> Result<Self> {
        tch::manual_seed(seed as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let state_dim = hyper.state_dim();
        let nets = build_nets(&vs, hyper, learner);
        let opt = nn::Adam::default().build(&vs, learner.lr)?;
        let ror = match learner.algorithm {
            Algorithm::Ppo => None,
            Algorithm::Ror => Some(crate::ror::RorState::new(&vs, hyper, learner)?),
        };
        Ok(Self {
            vs,
            nets,
            opt,
            state_dim,
            clip: learner.clip as f64,
            normalize_advantage: learner.normalize_advantage,
            version: 0,
            rng: StdRng::seed_from_u64(seed ^ 0x5eed),
            ror,
        })
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    /// Actions of each head, per controller.
    pub fn heads(&self) -> Vec<Vec<i64>> {
        self.nets.iter().map(|n| n.n_actions.clone()).collect()
    }

    pub fn n_controllers(&self) -> usize {
        self.nets.len()
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Samples actions for a batch of hyper-states in one forward pass per head.
    ///
    /// `requests[r][c]` is request r's state for controller c; `epsilon[r]` its
    /// ε-greedy rate. A random action's log-prob is the controller's own.
    pub fn act_batch(&mut self, requests: &[Vec<Vec<f32>>], epsilon: &[f32]) -> Result<Vec<Vec<ControllerAction>>> {
        for (r, states) in requests.iter().enumerate() {
            if states.len() != self.nets.len() {
                return Err(Error::BadState(format!(
                    "request {r} has {} states, the run has {} controllers",
                    states.len(),
                    self.nets.len()
                )));
            }
            for state in states {
                if state.len() != self.state_dim {
                    return Err(Error::BadState(format!(
                        "state has {} features, the controller takes {}",
                        state.len(),
                        self.state_dim
                    )));
                }
                if state.iter().any(|x| !x.is_finite()) {
                    return Err(Error::BadState("state has a non-finite feature".into()));
                }
            }
        }
        let mut out: Vec<Vec<ControllerAction>> =
            requests.iter().map(|_| Vec::with_capacity(self.nets.len())).collect();
        if requests.is_empty() {
            return Ok(out);
        }
        for c in 0..self.nets.len() {
            let flat: Vec<f32> = requests.iter().flat_map(|states| states[c].iter().copied()).collect();
            let states = Tensor::from_slice(&flat).reshape([requests.len() as i64, self.state_dim as i64]);
            let log_probs: Vec<Vec<f32>> = tch::no_grad(|| {
                self.nets[c]
                    .heads
                    .iter()
                    .map(|head| Vec::<f32>::try_from(head.forward(&states).log_softmax(-1, Kind::Float).flatten(0, -1)))
                    .collect::<std::result::Result<_, _>>()
            })?;
            for (r, actions) in out.iter_mut().enumerate() {
                let mut heads = Vec::with_capacity(log_probs.len());
                let mut logp = 0.0f32;
                for (h, lp) in log_probs.iter().enumerate() {
                    let n = self.nets[c].n_actions[h] as usize;
                    let row = &lp[r * n..(r + 1) * n];
                    let choice = if self.rng.random::<f32>() < epsilon[r] {
                        self.rng.random_range(0..n)
                    } else if self.ror.is_some() {
                        // RoR acts greedily on its action values (the log-softmax keeps their order).
                        argmax(row)
                    } else {
                        sample_categorical(row, self.rng.random::<f32>())
                    };
                    heads.push(choice as u32);
                    logp += row[choice];
                }
                actions.push(ControllerAction { heads, logp });
            }
        }
        Ok(out)
    }

    /// Log-prob of `actions` (rows of head indices) under controller `c`: [n].
    fn log_prob(&self, c: usize, states: &Tensor, actions: &Tensor) -> Tensor {
        let net = &self.nets[c];
        let mut total: Option<Tensor> = None;
        for (h, head) in net.heads.iter().enumerate() {
            let chosen = actions.select(1, h as i64).unsqueeze(1);
            let lp = head.forward(states).log_softmax(-1, Kind::Float).gather(1, &chosen, false).squeeze_dim(1);
            total = Some(match total {
                Some(t) => t + lp,
                None => lp,
            });
        }
        total.unwrap_or_else(|| Tensor::zeros([states.size()[0]], (Kind::Float, Device::Cpu)))
    }

    /// `steps` PPO minibatch steps of `minibatch` samples each; bumps the version.
    pub fn ppo_update(&mut self, samples: &[Sample], steps: usize, minibatch: usize) -> Result<PpoStats> {
        let mut stats = PpoStats { steps, ..PpoStats::default() };
        if samples.is_empty() || steps == 0 {
            self.version += 1;
            return Ok(stats);
        }
        for s in samples {
            let net =
                self.nets.get(s.controller).ok_or_else(|| Error::BadState("sample of unknown controller".into()))?;
            if s.state.len() != self.state_dim || s.heads.len() != net.heads.len() {
                return Err(Error::BadState("sample shape does not match its controller".into()));
            }
            if s.heads.iter().zip(&net.n_actions).any(|(a, n)| i64::from(*a) >= *n) {
                return Err(Error::BadState("sample action outside its head".into()));
            }
        }
        let minibatch = minibatch.min(samples.len()).max(1);
        for _ in 0..steps {
            let batch: Vec<&Sample> =
                (0..minibatch).map(|_| &samples[self.rng.random_range(0..samples.len())]).collect();
            let (loss, clip_fraction, value_loss) = self.minibatch_loss(&batch)?;
            self.opt.zero_grad();
            loss.backward();
            self.opt.step();
            stats.loss += loss.double_value(&[]) / steps as f64;
            stats.clip_fraction += clip_fraction / steps as f64;
            stats.value_loss += value_loss / steps as f64;
        }
        self.version += 1;
        Ok(stats)
    }

    fn minibatch_loss(&self, batch: &[&Sample]) -> Result<(Tensor, f64, f64)> {
        let n_total = batch.len() as f64;
        let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
        let mut clipped = 0.0;
        let mut value_loss = 0.0;
        for c in 0..self.nets.len() {
            let rows: Vec<&&Sample> = batch.iter().filter(|s| s.controller == c).collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len() as i64;
            let states = Tensor::from_slice(&rows.iter().flat_map(|s| s.state.iter().copied()).collect::<Vec<_>>())
                .reshape([n, self.state_dim as i64]);
            let actions =
                Tensor::from_slice(&rows.iter().flat_map(|s| s.heads.iter().map(|&a| a as i64)).collect::<Vec<_>>())
                    .reshape([n, self.nets[c].heads.len() as i64]);
            let old_logp = Tensor::from_slice(&rows.iter().map(|s| s.old_logp).collect::<Vec<_>>());
            let returns = Tensor::from_slice(&rows.iter().map(|s| s.return_to_go).collect::<Vec<_>>());
            let mut advantage = returns.shallow_clone();
            if let Some(value) = &self.nets[c].value {
                let predicted = value.forward(&states).squeeze_dim(1);
                let v_loss = (&predicted - &returns).square().mean(Kind::Float);
                value_loss += v_loss.double_value(&[]) * n as f64 / n_total;
                loss += v_loss * (n as f64 / n_total);
                advantage = &returns - predicted.detach();
            }
            if self.normalize_advantage && n > 1 {
                advantage = (&advantage - advantage.mean(Kind::Float)) / (advantage.std(true) + 1e-8);
            }
            let new_logp = self.log_prob(c, &states, &actions);
            let surrogate = clipped_surrogate(&new_logp, &old_logp, &advantage, self.clip);
            loss -= surrogate.sum(Kind::Float) / n_total;
            let ratio = (&new_logp - &old_logp).exp();
            clipped += (ratio - 1.0).abs().gt(self.clip).to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        }
        Ok((loss, clipped / n_total, value_loss))
    }

    /// Writes the parameters and version atomically (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp");
        self.vs.save(&tmp)?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
        crate::store::write_atomic(
            &path.with_extension("json"),
            format!("{{\"version\": {}}}\n", self.version).as_bytes(),
        )
    }

    /// Loads parameters (and version) written by [`save`](Self::save).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.vs.load(path)?;
        if let Some(ror) = self.ror.as_mut() {
            ror.sync_target(&self.vs)?;
        }
        let meta = std::fs::read_to_string(path.with_extension("json")).map_err(|e| Error::io(path, e))?;
        let meta: serde_json::Value =
            serde_json::from_str(&meta).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))?;
        self.version = meta["version"].as_u64().unwrap_or(0);
        Ok(())
    }

    /// Copies of every parameter, to restore with [`restore`](Self::restore).
    pub fn snapshot(&self) -> Vec<(String, Tensor)> {
        let mut params: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().map(|(name, t)| (name, t.detach().copy())).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        params
    }

    pub fn restore(&mut self, snapshot: &[(String, Tensor)]) {
        let mut vars = self.vs.variables();
        tch::no_grad(|| {
            for (name, value) in snapshot {
                if let Some(var) = vars.get_mut(name) {
                    var.copy_(value);
                }
            }
        });
    }
}

/// PPO's clipped surrogate per sample: min(r·A, clip(r, 1 ± ε)·A), r = exp(new − old).
pub fn clipped_surrogate(new_logp: &Tensor, old_logp: &Tensor, advantage: &Tensor, clip: f64) -> Tensor {
    let ratio = (new_logp - old_logp).exp();
    let unclipped = &ratio * advantage;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantage;
    unclipped.minimum(&clipped)
}

fn argmax(values: &[f32]) -> usize {
    values.iter().enumerate().fold(0, |best, (i, v)| if *v > values[best] { i } else { best })
}

/// Index drawn from log-probabilities `log_probs` with a uniform `u` in [0, 1).
fn sample_categorical(log_probs: &[f32], u: f32) -> usize {
    let mut acc = 0.0f32;
    for (i, lp) in log_probs.iter().enumerate() {
        acc += lp.exp();
        if u < acc {
            return i;
        }
    }
    log_probs.len() - 1
}

fn knob_name(knob: Knob) -> &'static str {
    match knob {
        Knob::Model => "model",
        Knob::Ratio => "ratio",
        Knob::Policy => "policy",
        Knob::Rollout => "rollout",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autombpo_proto::RunConfig;

    #[test]
    fn clipped_objective_and_gradient_match_hand_values() {
        // ratios e^0.1 ≈ 1.105 (inside the clip), e^0.5 ≈ 1.649 and e^-0.5 ≈ 0.607 (outside).
        let new = Tensor::from_slice(&[0.1f32, 0.5, -0.5, 0.5]).set_requires_grad(true);
        let old = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0]);
        let adv = Tensor::from_slice(&[2.0f32, 1.0, 1.0, -1.0]);
        let surrogate = clipped_surrogate(&new, &old, &adv, 0.2);
        let values: Vec<f32> = Vec::try_from(&surrogate).unwrap();
        let r0 = 0.1f32.exp();
        let expected = [2.0 * r0, 1.2, (-0.5f32).exp(), -(0.5f32).exp()];
        for (v, e) in values.iter().zip(expected) {
            assert!((v - e).abs() < 1e-5, "{values:?} vs {expected:?}");
        }
        surrogate.sum(Kind::Float).backward();
        let grad: Vec<f32> = Vec::try_from(new.grad()).unwrap();
        // d/dnew of r·A is r·A where the unclipped term is the min; zero where the clipped one is.
        let expected_grad = [2.0 * r0, 0.0, (-0.5f32).exp(), -(0.5f32).exp()];
        for (g, e) in grad.iter().zip(expected_grad) {
            assert!((g - e).abs() < 1e-5, "{grad:?} vs {expected_grad:?}");
        }
    }

    #[test]
    fn batched_actions_have_their_own_log_probs() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 1).unwrap();
        let state = vec![0.1f32; config.hyper.state_dim()];
        let request = vec![state.clone(), state.clone(), state];
        let replies = controller.act_batch(&[request.clone(), request], &[0.0, 1.0]).unwrap();
        assert_eq!(replies.len(), 2);
        for actions in &replies {
            assert_eq!(actions.len(), 3);
            assert_eq!(actions[0].heads.len(), 2);
            assert!(actions.iter().all(|a| a.logp < 0.0 && a.logp.is_finite()));
        }
        assert!(controller.act_batch(&[vec![vec![0.0; 3]]], &[0.0]).is_err());
    }

    /// Toy hyper-MDP: 6 steps, state = one-hot step; reward +1 when the 3-way
    /// head picks `step % 3`, −1 otherwise (signed, like eval − baseline). The
    /// best sequence earns 6; uniform play earns −2.
    /// PPO (paper settings: clip 0.2, no baseline) must reach ≥ 5.5 on average
    /// within 40 stages of 8 episodes × 30 minibatch steps.
    #[test]
    fn ppo_learns_the_best_action_sequence_of_a_toy_hyper_mdp() {
        let mut config = RunConfig::preset("paper-hopperbullet").unwrap();
        config.hyper.controllers = vec![vec![Knob::Policy]];
        config.hyper.feature_model_loss = false;
        config.hyper.feature_progress = false;
        let dim = config.hyper.state_dim();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 7).unwrap();
        let state_at = |t: usize| {
            let mut s = vec![0.0f32; dim];
            s[t % dim] = 1.0;
            s
        };
        let mut mean_return = 0.0;
        for _stage in 0..40 {
            let mut samples = Vec::new();
            let mut total = 0.0;
            for _episode in 0..8 {
                let mut steps = Vec::new();
                for t in 0..6 {
                    let action = controller.act_batch(&[vec![state_at(t)]], &[0.0]).unwrap().remove(0).remove(0);
                    let reward = if action.heads[0] as usize == t % 3 { 1.0 } else { -1.0 };
                    steps.push((state_at(t), action, reward));
                }
                let mut to_go = 0.0;
                for (state, action, reward) in steps.into_iter().rev() {
                    to_go += reward;
                    samples.push(Sample {
                        controller: 0,
                        state,
                        heads: action.heads,
                        old_logp: action.logp,
                        return_to_go: to_go,
                    });
                }
                total += to_go;
            }
            mean_return = total / 8.0;
            if mean_return >= 5.5 {
                break;
            }
            controller.ppo_update(&samples, 30 * 8, 64).unwrap();
        }
        assert!(mean_return >= 5.5, "PPO reached only {mean_return} of 6");
    }

    #[test]
    fn save_load_restores_parameters_and_version() {
        let config = RunConfig::preset("smoke").unwrap();
        let dir = std::env::temp_dir().join(format!("autombpo-ctl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut a = HyperController::new(&config.hyper, &config.learner, 3).unwrap();
        let samples = vec![Sample {
            controller: 1,
            state: vec![0.5; config.hyper.state_dim()],
            heads: vec![2],
            old_logp: -1.1,
            return_to_go: 1.0,
        }];
        a.ppo_update(&samples, 3, 1).unwrap();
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
