//! The hyper-controller and how it learns (Lai et al. 2021, §4 and Appendix C; PPO's clipped
//! objective from Schulman et al. 2017, §3; the RoR baseline of §5.1), as the authors'
//! `controller.py` computes it.
//!
//! Each controller schedules a few knobs; each knob has its own network (one hidden layer of
//! tanh units → one output per move). A controller's action is one index per head. How the
//! networks learn from a stage's hyper-episodes, and so what their outputs mean, is the run's
//! [`Rule`], two of them side by side: `ppo.rs`, AutoMBPO's PPO (the outputs are logits; per-head
//! clipped ratios, the undiscounted return-to-go as advantage, no value function and no entropy
//! bonus as in the paper, a learned baseline and advantage normalisation as options;
//! `objective.rs` its advantage and surrogate), and `ror.rs`, RoR's value learning (the outputs
//! are action values, acted on greedily; `replay.rs` its replay memory and target network).
//!
//! This module holds the controllers and their acting; `rule.rs` the networks every rule updates
//! and the `Rule` itself, `net.rs` the per-head networks,
//! `checkpoint.rs` saving, loading and parameter snapshots.

mod checkpoint;
mod net;
mod objective;
mod ppo;
mod replay;
mod ror;
mod rule;

pub use objective::{clipped_surrogate, returns_to_go};
pub use ppo::{samples_of, Sample};
pub use replay::{transitions_of, Transition};
pub use rule::UpdateStats;
pub(crate) use rule::{Networks, Rule};

use autombpo_proto::config::{Algorithm, HyperConfig, LearnerConfig};
use autombpo_proto::{ControllerAction, Trajectory};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};

use net::build_nets;

/// How a controller picks an action from its distribution outside training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Acting {
    /// Draw from each head's distribution, as in training (the authors' evaluation).
    #[default]
    Sample,
    /// Take each head's most probable action (an ablation of the evaluation).
    Argmax,
}

/// All controllers of a run, the rule they learn by and a policy version.
pub struct HyperController {
    pub(crate) networks: Networks,
    rule: Box<dyn Rule>,
    pub(crate) version: u64,
    /// The seed of every action's draws (with each request's [`DrawKey`]).
    draw_seed: u64,
    /// How the heads pick their actions where the rule leaves it open.
    acting: Acting,
}

impl HyperController {
    pub fn new(hyper: &HyperConfig, learner: &LearnerConfig, seed: u64) -> Result<Self> {
        // libtorch's default generator is one per process: seeding it and drawing the weights
        // happen under one lock, so controllers built at once on other threads (tests run in
        // parallel) cannot take each other's draws, and a seed gives the same weights.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let (vs, controllers, opt, rule) = {
            let _init = INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            tch::manual_seed(seed as i64);
            let vs = nn::VarStore::new(Device::Cpu);
            let controllers = build_nets(&vs, hyper, learner);
            let opt = nn::Adam::default().build(&vs, learner.lr)?;
            let rule: Box<dyn Rule> = match learner.algorithm {
                Algorithm::Ppo => Box::new(ppo::Ppo::new(learner)),
                Algorithm::Ror => Box::new(ror::Ror::new(&vs, hyper, learner)?),
            };
            (vs, controllers, opt, rule)
        };
        Ok(Self {
            networks: Networks {
                vs,
                controllers,
                opt,
                state_dims: (0..hyper.controllers.len()).map(|c| hyper.state_dim(c)).collect(),
                frozen: learner.frozen_controllers as usize,
                rng: StdRng::seed_from_u64(seed ^ 0x5eed),
            },
            rule,
            version: 0,
            draw_seed: seed,
            acting: Acting::Sample,
        })
    }

    /// Sets how the heads pick their actions from now on.
    pub fn set_acting(&mut self, acting: Acting) {
        self.acting = acting;
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    /// Actions of each head, per controller.
    pub fn heads(&self) -> Vec<Vec<i64>> {
        self.networks.controllers.iter().map(|n| n.n_actions.clone()).collect()
    }

    pub fn n_controllers(&self) -> usize {
        self.networks.controllers.len()
    }

    /// State length of each controller.
    pub fn state_dims(&self) -> &[usize] {
        &self.networks.state_dims
    }

    /// One stage's update by the run's rule from its hyper-episodes; bumps the version.
    pub fn learn(&mut self, trajectories: &[&Trajectory], steps: usize, minibatch: usize) -> Result<UpdateStats> {
        let stats = self.rule.learn(&mut self.networks, trajectories, steps, minibatch)?;
        self.version += 1;
        Ok(stats)
    }

    /// A resumed run's rule rebuilds what it keeps beside the networks (RoR's replay memory)
    /// from the earlier stages' hyper-episodes, read by `earlier` if it needs them.
    pub fn resume(&mut self, earlier: &mut dyn FnMut() -> Result<Vec<Trajectory>>) -> Result<()> {
        self.rule.resume(&self.networks, earlier)
    }

    /// Samples actions for a batch of hyper-states in one forward pass per head.
    ///
    /// `requests[r][c]` is request r's state for controller c; `epsilon[r]` its ε-greedy rate;
    /// `draws[r]` what its random draws derive from. ε is drawn once per controller: when it
    /// fires, all the controller's heads act at random together, and their log-probs are the
    /// controller's own (the authors' `mbpo.py`).
    pub fn act_batch(
        &mut self,
        requests: &[Vec<Vec<f32>>],
        epsilon: &[f32],
        draws: &[DrawKey],
    ) -> Result<Vec<Vec<ControllerAction>>> {
        if epsilon.len() != requests.len() || draws.len() != requests.len() {
            return Err(Error::BadState(format!(
                "{} requests with {} ε and {} draw keys",
                requests.len(),
                epsilon.len(),
                draws.len()
            )));
        }
        let nets = &self.networks.controllers;
        let dims = &self.networks.state_dims;
        for (r, states) in requests.iter().enumerate() {
            if states.len() != nets.len() {
                return Err(Error::BadState(format!(
                    "request {r} has {} states, the run has {} controllers",
                    states.len(),
                    nets.len()
                )));
            }
            for (state, &dim) in states.iter().zip(dims) {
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
        let mut out: Vec<Vec<ControllerAction>> = requests.iter().map(|_| Vec::with_capacity(nets.len())).collect();
        if requests.is_empty() {
            return Ok(out);
        }
        let greedy = self.rule.greedy() || self.acting == Acting::Argmax;
        for (c, net) in nets.iter().enumerate() {
            let flat: Vec<f32> = requests.iter().flat_map(|states| states[c].iter().copied()).collect();
            let states = Tensor::from_slice(&flat).reshape([requests.len() as i64, dims[c] as i64]);
            let log_probs: Vec<Vec<f32>> = tch::no_grad(|| {
                net.heads
                    .iter()
                    .map(|head| Vec::<f32>::try_from(head.forward(&states).log_softmax(-1, Kind::Float).flatten(0, -1)))
                    .collect::<std::result::Result<_, _>>()
            })?;
            for (r, actions) in out.iter_mut().enumerate() {
                let mut rng = draws[r].rng(self.draw_seed, c);
                let random = rng.random::<f32>() < epsilon[r];
                let mut heads = Vec::with_capacity(log_probs.len());
                let mut logps = Vec::with_capacity(log_probs.len());
                for (h, lp) in log_probs.iter().enumerate() {
                    let n = net.n_actions[h] as usize;
                    let row = &lp[r * n..(r + 1) * n];
                    let choice = if random {
                        rng.random_range(0..n)
                    } else if greedy {
                        // Greedy on RoR's action values or the policy's logits (the log-softmax keeps their order).
                        argmax(row)
                    } else {
                        sample_categorical(row, rng.random::<f32>())
                    };
                    heads.push(choice as u32);
                    logps.push(row[choice]);
                }
                actions.push(ControllerAction { heads, logps });
            }
        }
        Ok(out)
    }
}

/// What one request's random draws derive from: the MBPO run's seed and the hyper-step. An
/// episode's actions are then the same whichever requests share its batch or come before it,
/// so a run with a given controller and seeds is reproducible bit for bit with any number of
/// worker slots (and a re-asked hyper-step gets the same action).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DrawKey {
    pub run_seed: u64,
    pub hyper_step: u32,
}

impl DrawKey {
    /// The generator of controller `controller`'s draws for this request.
    fn rng(&self, draw_seed: u64, controller: usize) -> StdRng {
        let mut h = splitmix(draw_seed ^ 0xa076_1d64_78bd_642f);
        for part in [self.run_seed, u64::from(self.hyper_step), controller as u64] {
            h = splitmix(h ^ part);
        }
        StdRng::seed_from_u64(h)
    }
}

/// SplitMix64's finaliser: a well-mixed 64-bit hash of `x`.
fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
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

#[cfg(test)]
mod tests {
    use super::*;
    use autombpo_proto::RunConfig;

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
        let draws: Vec<DrawKey> = (0..4000).map(|i| DrawKey { run_seed: i, hyper_step: 0 }).collect();
        let actions = controller.act_batch(&requests, &vec![0.5; requests.len()], &draws).unwrap();
        let moved: Vec<&ControllerAction> = actions.iter().map(|a| &a[0]).filter(|a| a.heads[1] != 0).collect();
        let sibling_moved = moved.iter().filter(|a| a.heads[0] != 0).count() as f64 / moved.len() as f64;
        assert!(moved.len() > 1000, "{}", moved.len());
        assert!((sibling_moved - 0.5).abs() < 0.08, "P(model head random | ratio head random) = {sibling_moved}");
        // A random action's log-probs are the controller's own: far below log(1/n) here.
        assert!(moved.iter().all(|a| a.logps[1] < -40.0));
    }

    /// Argmax takes each head's most probable action whatever the draw key: the same action
    /// for one state under 64 keys, and never less probable than any action sampling draws.
    #[test]
    fn argmax_acting_takes_the_most_probable_action_of_each_head() {
        let config = RunConfig::preset("study-pendulum").unwrap();
        let state = vec![0.3f32; config.hyper.state_dim(0)];
        let requests = vec![vec![state]; 64];
        let draws: Vec<DrawKey> = (0..64).map(|i| DrawKey { run_seed: 3000 + i, hyper_step: 2 }).collect();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 7).unwrap();
        let sampled = controller.act_batch(&requests, &[0.0; 64], &draws).unwrap();
        controller.set_acting(Acting::Argmax);
        let greedy = controller.act_batch(&requests, &[0.0; 64], &draws).unwrap();
        assert!(greedy.iter().all(|a| a == &greedy[0]), "one action for one state");
        let distinct: std::collections::BTreeSet<Vec<u32>> = sampled.iter().map(|a| a[0].heads.clone()).collect();
        assert!(distinct.len() > 1, "sampling draws several actions, so the check below can fail");
        for a in &sampled {
            for (h, logp) in a[0].logps.iter().enumerate() {
                assert!(greedy[0][0].logps[h] >= *logp, "head {h}: argmax {} < sampled {logp}", greedy[0][0].logps[h]);
            }
        }
    }

    #[test]
    fn batched_actions_have_their_own_log_probs() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let mut controller = HyperController::new(&config.hyper, &config.learner, 1).unwrap();
        let state = vec![0.1f32; config.hyper.state_dim(0)];
        let draws = [DrawKey { run_seed: 0, hyper_step: 0 }, DrawKey { run_seed: 1, hyper_step: 0 }];
        let replies = controller.act_batch(&[vec![state.clone()], vec![state]], &[0.0, 1.0], &draws).unwrap();
        assert_eq!(replies.len(), 2);
        for actions in &replies {
            assert_eq!(actions.len(), 1);
            assert_eq!((actions[0].heads.len(), actions[0].logps.len()), (2, 2));
            assert!(actions[0].logps.iter().all(|l| *l < 0.0 && l.is_finite()));
        }
        assert!(controller.act_batch(&[vec![vec![0.0; 3]]], &[0.0], &draws[..1]).is_err());
        assert!(controller.act_batch(&[vec![vec![0.0; 3]]], &[0.0], &[]).is_err(), "a draw key per request");
    }

    /// A request's action depends on its own draw key only: alone, in another batch, in
    /// another order or on another controller instance with the same seed, the same.
    #[test]
    fn an_action_depends_on_its_draw_key_not_on_its_batch() {
        let config = RunConfig::preset("study-pendulum").unwrap();
        let dim = config.hyper.state_dim(0);
        let state = |i: usize| vec![(i as f32 * 0.37).sin() * 0.5; dim];
        let key = |i: usize| DrawKey { run_seed: 3000 + (i as u64 % 7), hyper_step: i as u32 };
        let mut one = HyperController::new(&config.hyper, &config.learner, 3).unwrap();
        let alone: Vec<ControllerAction> =
            (0..40).map(|i| one.act_batch(&[vec![state(i)]], &[0.0], &[key(i)]).unwrap().remove(0).remove(0)).collect();
        let mut other = HyperController::new(&config.hyper, &config.learner, 3).unwrap();
        let order: Vec<usize> = (0..40).rev().collect();
        let requests: Vec<Vec<Vec<f32>>> = order.iter().map(|&i| vec![state(i)]).collect();
        let draws: Vec<DrawKey> = order.iter().map(|&i| key(i)).collect();
        let batched = other.act_batch(&requests, &[0.0; 40], &draws).unwrap();
        for (&i, actions) in order.iter().zip(&batched) {
            assert_eq!(actions[0].heads, alone[i].heads, "request {i}");
        }
        let distinct: std::collections::BTreeSet<Vec<u32>> = alone.iter().map(|a| a.heads.clone()).collect();
        assert!(distinct.len() > 1, "the draws differ between keys");
    }
}
