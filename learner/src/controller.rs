//! The hyper-controller and its PPO update (Lai et al. 2021, §4 and Appendix C; PPO's clipped
//! objective from Schulman et al. 2017, §3), as the authors' `controller.py` computes it.
//!
//! Each controller schedules a few knobs; each knob has its own network (one hidden layer of
//! tanh units → logits). A controller's action is one index per head, and PPO takes a
//! probability ratio per head, clips each one and sums the clipped terms over the heads. As in
//! the paper there is no value function and no entropy bonus: the advantage is the
//! undiscounted return-to-go of the hyper-episode. A learned value baseline and advantage
//! normalisation are options, off by default.

use std::path::Path;

use autombpo_proto::config::{Algorithm, ControllerInit, HyperConfig, LearnerConfig};
use autombpo_proto::{ControllerAction, Knob, RunConfig};
use rand::rngs::StdRng;
use rand::seq::index::sample as sample_indices;
use rand::{Rng, SeedableRng};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};

/// One training sample of one controller: a state, the action taken there, each head's
/// log-prob of it when taken, and the return-to-go that followed.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub controller: usize,
    pub state: Vec<f32>,
    pub heads: Vec<u32>,
    pub old_logps: Vec<f32>,
    pub return_to_go: f32,
}

/// What one PPO update did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    pub loss: f64,
    /// Share of the (sample, head) ratios outside the clip range.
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
    /// State length of each controller.
    pub(crate) state_dims: Vec<usize>,
    /// The leading controllers that act but are not trained (the staged scheme).
    frozen: usize,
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
    hyper
        .controllers
        .iter()
        .enumerate()
        .map(|(c, knobs)| {
            let root = vs.root() / format!("controller{c}");
            let state_dim = hyper.state_dim(c) as i64;
            ControllerNet {
                heads: knobs
                    .iter()
                    .map(|knob| mlp(&root / knob_name(*knob), state_dim, knob.n_actions() as i64, learner))
                    .collect(),
                n_actions: knobs.iter().map(|k| k.n_actions() as i64).collect(),
                value: (learner.value_baseline && learner.algorithm == Algorithm::Ppo)
                    .then(|| mlp(&root / "value", state_dim, 1, learner)),
            }
        })
        .collect()
}

fn mlp(path: nn::Path, input: i64, output: i64, learner: &LearnerConfig) -> nn::Sequential {
    let hidden = learner.hidden as i64;
    nn::seq().add(linear(&path / "hidden", input, hidden, learner)).add_fn(|x| x.tanh()).add(linear(
        &path / "out",
        hidden,
        output,
        learner,
    ))
}

/// A dense layer initialised as the authors' `controller.py` does on this env.
fn linear(path: nn::Path, input: i64, output: i64, learner: &LearnerConfig) -> nn::Linear {
    let ws_init = match learner.init {
        ControllerInit::Normal => nn::Init::Randn { mean: 0.0, stdev: learner.init_std as f64 },
        ControllerInit::GlorotUniform => {
            let bound = (6.0 / (input + output) as f64).sqrt();
            nn::Init::Uniform { lo: -bound, up: bound }
        }
    };
    nn::linear(path, input, output, nn::LinearConfig { ws_init, bs_init: Some(nn::Init::Const(0.0)), bias: true })
}

impl HyperController {
    pub fn new(hyper: &HyperConfig, learner: &LearnerConfig, seed: u64) -> Result<Self> {
        tch::manual_seed(seed as i64);
        let vs = nn::VarStore::new(Device::Cpu);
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
            state_dims: (0..hyper.controllers.len()).map(|c| hyper.state_dim(c)).collect(),
            frozen: learner.frozen_controllers as usize,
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

    /// State length of each controller.
    pub fn state_dims(&self) -> &[usize] {
        &self.state_dims
    }

    /// Samples actions for a batch of hyper-states in one forward pass per head.
    ///
    /// `requests[r][c]` is request r's state for controller c; `epsilon[r]` its ε-greedy rate.
    /// ε is drawn once per controller: when it fires, all the controller's heads act at random
    /// together, and their log-probs are the controller's own (the authors' `mbpo.py`).
    pub fn act_batch(&mut self, requests: &[Vec<Vec<f32>>], epsilon: &[f32]) -> Result<Vec<Vec<ControllerAction>>> {
        for (r, states) in requests.iter().enumerate() {
            if states.len() != self.nets.len() {
                return Err(Error::BadState(format!(
                    "request {r} has {} states, the run has {} controllers",
                    states.len(),
                    self.nets.len()
                )));
            }
            for (state, &dim) in states.iter().zip(&self.state_dims) {
                if state.len() != dim {
                    return Err(Error::BadState(format!(
                        "state has {} features, the controller takes {dim}",
                        state.len()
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
            let states = Tensor::from_slice(&flat).reshape([requests.len() as i64, self.state_dims[c] as i64]);
            let log_probs: Vec<Vec<f32>> = tch::no_grad(|| {
                self.nets[c]
                    .heads
                    .iter()
                    .map(|head| Vec::<f32>::try_from(head.forward(&states).log_softmax(-1, Kind::Float).flatten(0, -1)))
                    .collect::<std::result::Result<_, _>>()
            })?;
            for (r, actions) in out.iter_mut().enumerate() {
                let random = self.rng.random::<f32>() < epsilon[r];
                let mut heads = Vec::with_capacity(log_probs.len());
                let mut logps = Vec::with_capacity(log_probs.len());
                for (h, lp) in log_probs.iter().enumerate() {
                    let n = self.nets[c].n_actions[h] as usize;
                    let row = &lp[r * n..(r + 1) * n];
                    let choice = if random {
                        self.rng.random_range(0..n)
                    } else if self.ror.is_some() {
                        // RoR acts greedily on its action values (the log-softmax keeps their order).
                        argmax(row)
                    } else {
                        sample_categorical(row, self.rng.random::<f32>())
                    };
                    heads.push(choice as u32);
                    logps.push(row[choice]);
                }
                actions.push(ControllerAction { heads, logps });
            }
        }
        Ok(out)
    }

    /// Each head's log-prob of `actions` (rows of head indices) under controller `c`: [n, heads].
    fn head_log_probs(&self, c: usize, states: &Tensor, actions: &Tensor) -> Tensor {
        let per_head: Vec<Tensor> = self.nets[c]
            .heads
            .iter()
            .enumerate()
            .map(|(h, head)| {
                let chosen = actions.select(1, h as i64).unsqueeze(1);
                head.forward(states).log_softmax(-1, Kind::Float).gather(1, &chosen, false)
            })
            .collect();
        Tensor::cat(&per_head, 1)
    }

    /// `steps` PPO minibatch steps, each on `minibatch` distinct samples drawn afresh (the
    /// authors' buffer draws without replacement within a minibatch); bumps the version.
    /// Samples of frozen controllers are left out.
    pub fn ppo_update(&mut self, samples: &[Sample], steps: usize, minibatch: usize) -> Result<PpoStats> {
        let mut stats = PpoStats { steps, ..PpoStats::default() };
        for s in samples {
            let net =
                self.nets.get(s.controller).ok_or_else(|| Error::BadState("sample of unknown controller".into()))?;
            if s.state.len() != self.state_dims[s.controller]
                || s.heads.len() != net.heads.len()
                || s.old_logps.len() != net.heads.len()
            {
                return Err(Error::BadState("sample shape does not match its controller".into()));
            }
            if s.heads.iter().zip(&net.n_actions).any(|(a, n)| i64::from(*a) >= *n) {
                return Err(Error::BadState("sample action outside its head".into()));
            }
        }
        let trainable: Vec<&Sample> = samples.iter().filter(|s| s.controller >= self.frozen).collect();
        if trainable.is_empty() || steps == 0 {
            self.version += 1;
            return Ok(stats);
        }
        let minibatch = minibatch.clamp(1, trainable.len());
        for _ in 0..steps {
            let batch: Vec<&Sample> =
                sample_indices(&mut self.rng, trainable.len(), minibatch).into_iter().map(|i| trainable[i]).collect();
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
        let mut ratios = 0.0;
        let mut value_loss = 0.0;
        for c in 0..self.nets.len() {
            let rows: Vec<&&Sample> = batch.iter().filter(|s| s.controller == c).collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len() as i64;
            let n_heads = self.nets[c].heads.len() as i64;
            let states = Tensor::from_slice(&rows.iter().flat_map(|s| s.state.iter().copied()).collect::<Vec<_>>())
                .reshape([n, self.state_dims[c] as i64]);
            let actions =
                Tensor::from_slice(&rows.iter().flat_map(|s| s.heads.iter().map(|&a| a as i64)).collect::<Vec<_>>())
                    .reshape([n, n_heads]);
            let old_logps =
                Tensor::from_slice(&rows.iter().flat_map(|s| s.old_logps.iter().copied()).collect::<Vec<_>>())
                    .reshape([n, n_heads]);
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
            let new_logps = self.head_log_probs(c, &states, &actions);
            let surrogate = clipped_surrogate(&new_logps, &old_logps, &advantage.unsqueeze(1), self.clip);
            loss -= surrogate.sum(Kind::Float) / n_total;
            let ratio = (&new_logps - &old_logps).exp();
            clipped += (ratio - 1.0).abs().gt(self.clip).to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
            ratios += (n * n_heads) as f64;
        }
        Ok((loss, clipped / ratios.max(1.0), value_loss))
    }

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
        donor.vs.load(checkpoint)?;
        let ours = self.vs.variables();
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

/// PPO's clipped surrogate per element: min(r·A, clip(r, 1 ± ε)·A), r = exp(new − old); with
/// `[n, heads]` log-probs and an `[n, 1]` advantage, one term per head (`controller.py`).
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

    fn floats(v: &serde_json::Value) -> Vec<f32> {
        v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    }

    /// The fixture's controller (heads [model, ratio], 8 hidden units) and minibatch.
    fn fixture_controller() -> (serde_json::Value, HyperController, Vec<Sample>) {
        let f: serde_json::Value = serde_json::from_str(include_str!("../tests/fixtures/ppo_per_head.json")).unwrap();
        let mut config = RunConfig::preset("paper-hopper").unwrap();
        config.learner.hidden = f["hidden"].as_u64().unwrap() as u32;
        let mut controller = HyperController::new(&config.hyper, &config.learner, 0).unwrap();
        let params: Vec<(String, Tensor)> = f["params"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(name, v)| {
                let shape: Vec<i64> =
                    f["shapes"][name].as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect();
                (name.clone(), Tensor::from_slice(&floats(v)).reshape(shape.as_slice()))
            })
            .collect();
        assert_eq!(params.len(), controller.snapshot().len(), "the fixture sets every parameter");
        controller.restore(&params);
        let samples = (0..f["states"].as_array().unwrap().len())
            .map(|i| Sample {
                controller: 0,
                state: floats(&f["states"][i]),
                heads: f["actions"][i].as_array().unwrap().iter().map(|a| a.as_u64().unwrap() as u32).collect(),
                old_logps: floats(&f["old_logps"][i]),
                return_to_go: f["advantages"][i].as_f64().unwrap() as f32,
            })
            .collect();
        (f, controller, samples)
    }

    /// The per-head clipped objective against the authors' formula computed in PyTorch
    /// (`tests/fixtures/make_ppo_fixture.py`): one joint ratio of the summed log-probs gives
    /// −0.418 instead of −0.750 on this batch.
    #[test]
    fn per_head_clipped_objective_matches_the_authors_fixture() {
        let (f, controller, samples) = fixture_controller();
        let batch: Vec<&Sample> = samples.iter().collect();
        let (loss, clip_fraction, _) = controller.minibatch_loss(&batch).unwrap();
        let expected = f["loss"].as_f64().unwrap();
        assert!((loss.double_value(&[]) - expected).abs() < 1e-5, "loss {} vs {expected}", loss.double_value(&[]));
        assert!(clip_fraction > 0.0 && clip_fraction < 1.0, "{clip_fraction}");
        loss.backward();
        let vars = controller.vs.variables();
        for (name, grad) in f["grads"].as_object().unwrap() {
            let got: Vec<f32> = Vec::try_from(vars[name].grad().flatten(0, -1)).unwrap();
            for (g, e) in got.iter().zip(floats(grad)) {
                assert!((g - e).abs() < 1e-5 + 1e-4 * e.abs(), "{name}: {got:?} vs {grad}");
            }
        }
    }

    /// A minibatch as large as the data is the whole data set once, so the first step's loss is
    /// the full-batch loss (a draw with replacement repeats some samples and misses others).
    #[test]
    fn minibatches_are_drawn_without_replacement() {
        let (f, mut controller, samples) = fixture_controller();
        let stats = controller.ppo_update(&samples, 1, samples.len()).unwrap();
        let expected = f["loss"].as_f64().unwrap();
        assert!((stats.loss - expected).abs() < 1e-5, "first step's loss {} vs {expected}", stats.loss);
    }

    /// One ε draw per controller: with a policy that always picks action 0, a head that
    /// moved off 0 means the draw fired, so its sibling head is random too (off 0 half the
    /// time). Independent draws per head would leave the sibling at 0 three times in four.
    #[test]
    fn epsilon_makes_all_heads_of_a_controller_random_together() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 5).unwrap();
        let greedy: Vec<(String, Tensor)> = controller
            .snapshot()
            .into_iter()
            .map(|(name, t)| {
                let value = if name.ends_with("out.bias") {
                    let mut bias = vec![0.0f32; t.size()[0] as usize];
                    bias[0] = 50.0;
                    Tensor::from_slice(&bias)
                } else if name.ends_with("out.weight") {
                    t.zeros_like()
                } else {
                    t
                };
                (name, value)
            })
            .collect();
        controller.restore(&greedy);
        let state = vec![0.1f32; config.hyper.state_dim(0)];
        let requests = vec![vec![state]; 4000];
        let actions = controller.act_batch(&requests, &vec![0.5; requests.len()]).unwrap();
        let moved: Vec<&ControllerAction> = actions.iter().map(|a| &a[0]).filter(|a| a.heads[1] != 0).collect();
        let sibling_moved = moved.iter().filter(|a| a.heads[0] != 0).count() as f64 / moved.len() as f64;
        assert!(moved.len() > 1000, "{}", moved.len());
        assert!((sibling_moved - 0.5).abs() < 0.08, "P(model head random | ratio head random) = {sibling_moved}");
        // A random action's log-probs are the controller's own: far below log(1/n) here.
        assert!(moved.iter().all(|a| a.logps[1] < -40.0));
    }

    #[test]
    fn layers_are_initialised_as_the_authors_per_env() {
        let std_of = |preset: &str, name: &str| {
            let config = RunConfig::preset(preset).unwrap();
            let controller = HyperController::new(&config.hyper, &config.learner, 2).unwrap();
            let vars = controller.vs.variables();
            let w = &vars[name];
            (
                w.std(true).double_value(&[]),
                w.abs().max().double_value(&[]),
                vars[&name.replace("weight", "bias")].abs().max().double_value(&[]),
            )
        };
        // Hopper: N(0, 0.04) on both layers.
        for name in ["controller0.ratio.hidden.weight", "controller0.ratio.out.weight"] {
            let (std, _, bias) = std_of("paper-hopper", name);
            assert!((std - 0.04).abs() < 0.006, "{name}: std {std}");
            assert_eq!(bias, 0.0);
        }
        // Ant: Glorot-uniform, bound sqrt(6 / (6 + 256)) on the hidden layer.
        let (std, max, bias) = std_of("paper-ant", "controller0.ratio.hidden.weight");
        let bound = (6.0f64 / 262.0).sqrt();
        assert!(max <= bound && max > 0.9 * bound, "max {max} vs bound {bound}");
        assert!((std - bound / 3f64.sqrt()).abs() < 0.01, "std {std}");
        assert_eq!(bias, 0.0);
    }

    #[test]
    fn batched_actions_have_their_own_log_probs() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 1).unwrap();
        let state = vec![0.1f32; config.hyper.state_dim(0)];
        let replies = controller.act_batch(&[vec![state.clone()], vec![state]], &[0.0, 1.0]).unwrap();
        assert_eq!(replies.len(), 2);
        for actions in &replies {
            assert_eq!(actions.len(), 1);
            assert_eq!((actions[0].heads.len(), actions[0].logps.len()), (2, 2));
            assert!(actions[0].logps.iter().all(|l| *l < 0.0 && l.is_finite()));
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
        let dim = config.hyper.state_dim(0);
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
                        old_logps: action.logps,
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
        staged.ppo_update(&samples, 5, 2).unwrap();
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
