//! The PPO rule (Lai et al. 2021, §4.1; Schulman et al. 2017): per-head clipped surrogate
//! with each action's undiscounted return-to-go as its advantage, optional value baseline,
//! minibatch steps.

use autombpo_proto::config::LearnerConfig;
use autombpo_proto::Trajectory;
use rand::seq::index::sample as sample_indices;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

use super::net::ControllerNet;
use super::objective::{clipped_surrogate, returns_to_go};
use super::rule::{Networks, Rule, UpdateStats};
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

/// PPO samples of trajectories: every answered controller action, with the
/// undiscounted return-to-go of the hyper-episode as its advantage.
pub fn samples_of(trajectories: &[&Trajectory], n_controllers: usize) -> Vec<Sample> {
    let mut samples = Vec::new();
    for t in trajectories {
        let rewards: Vec<f32> = t.steps.iter().map(|s| s.reward).collect();
        for (step, return_to_go) in t.steps.iter().zip(returns_to_go(&rewards)) {
            if !step.answered || step.actions.len() != n_controllers || step.states.len() != n_controllers {
                continue;
            }
            for (c, action) in step.actions.iter().enumerate() {
                if action.heads.is_empty() {
                    continue;
                }
                samples.push(Sample {
                    controller: c,
                    state: step.states[c].0.clone(),
                    heads: action.heads.clone(),
                    old_logps: action.logps.clone(),
                    return_to_go,
                });
            }
        }
    }
    samples
}

/// PPO's settings: the heads are policies, their outputs logits.
pub(crate) struct Ppo {
    clip: f64,
    normalize_advantage: bool,
}

impl Rule for Ppo {
    fn learn(
        &mut self,
        networks: &mut Networks,
        trajectories: &[&Trajectory],
        steps: usize,
        minibatch: usize,
    ) -> Result<UpdateStats> {
        let mut samples = samples_of(trajectories, networks.controllers.len());
        samples.retain(|s| {
            networks.fits(s.controller, &s.state, &s.heads)
                && s.old_logps.len() == s.heads.len()
                && s.old_logps.iter().all(|l| l.is_finite() && *l <= 0.0)
                && s.return_to_go.is_finite()
        });
        self.update(networks, &samples, steps, minibatch)
    }
}

impl Ppo {
    pub(crate) fn new(learner: &LearnerConfig) -> Self {
        Ppo { clip: learner.clip as f64, normalize_advantage: learner.normalize_advantage }
    }

    /// `steps` PPO minibatch steps, each on `minibatch` distinct samples drawn afresh (the
    /// authors' buffer draws without replacement within a minibatch). Samples of frozen
    /// controllers are left out.
    pub(crate) fn update(
        &self,
        networks: &mut Networks,
        samples: &[Sample],
        steps: usize,
        minibatch: usize,
    ) -> Result<UpdateStats> {
        let mut stats = UpdateStats { steps, ..UpdateStats::default() };
        for s in samples {
            let net = networks
                .controllers
                .get(s.controller)
                .ok_or_else(|| Error::BadState("sample of unknown controller".into()))?;
            if s.state.len() != networks.state_dims[s.controller]
                || s.heads.len() != net.heads.len()
                || s.old_logps.len() != net.heads.len()
            {
                return Err(Error::BadState("sample shape does not match its controller".into()));
            }
            if s.heads.iter().zip(&net.n_actions).any(|(a, n)| i64::from(*a) >= *n) {
                return Err(Error::BadState("sample action outside its head".into()));
            }
        }
        let trainable: Vec<&Sample> = samples.iter().filter(|s| s.controller >= networks.frozen).collect();
        if trainable.is_empty() || steps == 0 {
            return Ok(stats);
        }
        let minibatch = minibatch.clamp(1, trainable.len());
        for _ in 0..steps {
            let batch: Vec<&Sample> = sample_indices(&mut networks.rng, trainable.len(), minibatch)
                .into_iter()
                .map(|i| trainable[i])
                .collect();
            let (loss, clip_fraction, value_loss) = self.minibatch_loss(networks, &batch)?;
            networks.opt.zero_grad();
            loss.backward();
            networks.opt.step();
            stats.loss += loss.double_value(&[]) / steps as f64;
            stats.clip_fraction += clip_fraction / steps as f64;
            stats.value_loss += value_loss / steps as f64;
        }
        Ok(stats)
    }

    fn minibatch_loss(&self, networks: &Networks, batch: &[&Sample]) -> Result<(Tensor, f64, f64)> {
        let n_total = batch.len() as f64;
        let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
        let mut clipped = 0.0;
        let mut ratios = 0.0;
        let mut value_loss = 0.0;
        for (c, net) in networks.controllers.iter().enumerate() {
            let rows: Vec<&&Sample> = batch.iter().filter(|s| s.controller == c).collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len() as i64;
            let n_heads = net.heads.len() as i64;
            let states = Tensor::from_slice(&rows.iter().flat_map(|s| s.state.iter().copied()).collect::<Vec<_>>())
                .reshape([n, networks.state_dims[c] as i64]);
            let actions =
                Tensor::from_slice(&rows.iter().flat_map(|s| s.heads.iter().map(|&a| a as i64)).collect::<Vec<_>>())
                    .reshape([n, n_heads]);
            let old_logps =
                Tensor::from_slice(&rows.iter().flat_map(|s| s.old_logps.iter().copied()).collect::<Vec<_>>())
                    .reshape([n, n_heads]);
            let returns = Tensor::from_slice(&rows.iter().map(|s| s.return_to_go).collect::<Vec<_>>());
            let mut advantage = returns.shallow_clone();
            if let Some(value) = &net.value {
                let predicted = value.forward(&states).squeeze_dim(1);
                let v_loss = (&predicted - &returns).square().mean(Kind::Float);
                value_loss += v_loss.double_value(&[]) * n as f64 / n_total;
                loss += v_loss * (n as f64 / n_total);
                advantage = &returns - predicted.detach();
            }
            if self.normalize_advantage && n > 1 {
                advantage = (&advantage - advantage.mean(Kind::Float)) / (advantage.std(true) + 1e-8);
            }
            let new_logps = head_log_probs(net, &states, &actions);
            let surrogate = clipped_surrogate(&new_logps, &old_logps, &advantage.unsqueeze(1), self.clip);
            loss -= surrogate.sum(Kind::Float) / n_total;
            let ratio = (&new_logps - &old_logps).exp();
            clipped += (ratio - 1.0).abs().gt(self.clip).to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
            ratios += (n * n_heads) as f64;
        }
        Ok((loss, clipped / ratios.max(1.0), value_loss))
    }
}

/// Each head's log-prob of `actions` (rows of head indices) under one controller: [n, heads].
fn head_log_probs(net: &ControllerNet, states: &Tensor, actions: &Tensor) -> Tensor {
    let per_head: Vec<Tensor> = net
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::{DrawKey, HyperController};
    use autombpo_proto::{ControllerAction, F32s, HyperStep, Knob, Knobs, RunConfig, RunMode};

    fn floats(v: &serde_json::Value) -> Vec<f32> {
        v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    }

    /// The fixture's controller (heads [model, ratio], 8 hidden units) and minibatch.
    fn fixture_controller() -> (serde_json::Value, HyperController, Ppo, Vec<Sample>) {
        let f: serde_json::Value =
            serde_json::from_str(include_str!("../../tests/fixtures/ppo_per_head.json")).unwrap();
        let mut config = RunConfig::preset("paper-hopper").unwrap();
        config.learner.hidden = f["hidden"].as_u64().unwrap() as u32;
        let mut controller = HyperController::new(&config.hyper, &config.learner, 0).unwrap();
        let ppo = Ppo::new(&config.learner);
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
        (f, controller, ppo, samples)
    }

    /// The per-head clipped objective against the authors' formula computed in PyTorch
    /// (`tests/fixtures/make_ppo_fixture.py`): one joint ratio of the summed log-probs gives
    /// −0.418 instead of −0.750 on this batch.
    #[test]
    fn per_head_clipped_objective_matches_the_authors_fixture() {
        let (f, controller, ppo, samples) = fixture_controller();
        let batch: Vec<&Sample> = samples.iter().collect();
        let (loss, clip_fraction, _) = ppo.minibatch_loss(&controller.networks, &batch).unwrap();
        let expected = f["loss"].as_f64().unwrap();
        assert!((loss.double_value(&[]) - expected).abs() < 1e-5, "loss {} vs {expected}", loss.double_value(&[]));
        assert!(clip_fraction > 0.0 && clip_fraction < 1.0, "{clip_fraction}");
        loss.backward();
        let vars = controller.networks.vs.variables();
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
        let (f, mut controller, ppo, samples) = fixture_controller();
        let stats = ppo.update(&mut controller.networks, &samples, 1, samples.len()).unwrap();
        let expected = f["loss"].as_f64().unwrap();
        assert!((stats.loss - expected).abs() < 1e-5, "first step's loss {} vs {expected}", stats.loss);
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
        let ppo = Ppo::new(&config.learner);
        let state_at = |t: usize| {
            let mut s = vec![0.0f32; dim];
            s[t % dim] = 1.0;
            s
        };
        let mut mean_return = 0.0;
        for stage in 0..40u64 {
            let mut samples = Vec::new();
            let mut total = 0.0;
            for episode in 0..8 {
                let mut steps = Vec::new();
                for t in 0..6 {
                    let draw = DrawKey { run_seed: stage * 8 + episode, hyper_step: t as u32 };
                    let action =
                        controller.act_batch(&[vec![state_at(t)]], &[0.0], &[draw]).unwrap().remove(0).remove(0);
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
            ppo.update(&mut controller.networks, &samples, 30 * 8, 64).unwrap();
        }
        assert!(mean_return >= 5.5, "PPO reached only {mean_return} of 6");
    }

    fn step(reward: f32, answered: bool, heads: Vec<Vec<u32>>) -> HyperStep {
        HyperStep {
            epoch: 0,
            env_steps: 0,
            states: heads.iter().map(|_| F32s(vec![0.0; 8])).collect(),
            actions: heads.into_iter().map(|h| ControllerAction { logps: vec![-1.0; h.len()], heads: h }).collect(),
            answered,
            policy_version: 0,
            reward,
            knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 10.0), (Knob::Rollout, 1.0)]),
            model_trained: false,
        }
    }

    #[test]
    fn samples_carry_undiscounted_returns_to_go_and_skip_unanswered_steps() {
        let t = Trajectory {
            run: "r".into(),
            episode: 0,
            attempt: 1,
            worker: "w".into(),
            mode: RunMode::Train,
            env: "Hopper".into(),
            seed: 0,
            complete: true,
            steps: vec![
                step(1.0, true, vec![vec![1, 0], vec![2]]),
                step(-0.5, false, vec![vec![], vec![]]),
                step(2.0, true, vec![vec![0, 1], vec![]]),
            ],
            epoch_returns: F32s(vec![100.0]),
            env_failovers: 0,
            model_errors: F32s::default(),
        };
        let samples = samples_of(&[&t], 2);
        let got: Vec<(usize, f32)> = samples.iter().map(|s| (s.controller, s.return_to_go)).collect();
        assert_eq!(got, vec![(0, 2.5), (1, 2.5), (0, 2.0)]);
    }
}
