//! RoR, the paper's second learned-schedule baseline (Lai et al. 2021, §5.1), after Dong et
//! al.'s dynamical hyperparameter optimisation with deep reinforcement learning ("Dynamical
//! Hyperparameter Optimization via Deep Reinforcement Learning in Tracking", TPAMI 2019):
//! the hyperparameter schedule is learned with off-policy *value-based* RL — an action-value
//! network, ε-greedy exploration, a replay memory and a target network — instead of AutoMBPO's
//! on-policy PPO. The paper re-ran it on AutoMBPO's hyper-MDP with the same data budget; so does
//! this learner: same states, actions, rewards, stages and episodes as the PPO learner, and the
//! same number of minibatch steps per stage (`updates_per_episode` × episodes of the stage).
//!
//! Where Dong et al. and this hyper-MDP differ, the choices made here:
//! - Their actions are continuous (normalised advantage functions); AutoMBPO's are a few
//!   discrete moves per knob, so each head's network outputs one Q-value per move (the same
//!   one-hidden-layer tanh networks as the PPO heads) and the heads of a controller learn
//!   independently from the shared reward, each bootstrapping on its own greedy value
//!   (action branching); a head's action is `argmax Q`.
//! - TD target r + γ·max Q_target(s′, ·), γ = `learner.ror_gamma` (0.99), zero after the last
//!   hyper-step; Huber loss; Adam at `learner.lr`; the target network is copied every
//!   `learner.ror_target_every` steps.
//! - The replay memory holds the transitions of every stage so far, up to `learner.ror_replay`
//!   hyper-steps; hyper-steps the learner did not answer are merged into the preceding
//!   transition (their rewards added), as their actions were not the controller's.
//! - Exploration: the PPO schedule's ε, but never below `learner.ror_min_epsilon`, since a
//!   value learner that never explores learns nothing about the moves it does not take
//!   (the PyBullet presets run PPO with ε = 0).
//! - Their heuristic warm start from a hand-made policy is not used: the paper's comparison
//!   starts every learner from scratch.

use autombpo_proto::config::{HyperConfig, LearnerConfig};
use autombpo_proto::Trajectory;
use rand::Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::replay::{transitions_of, RorState, Transition};
use super::rule::{Networks, Rule, UpdateStats};
use crate::error::{Error, Result};

/// RoR's rule: the heads are action values, acted on greedily; beside them its replay memory
/// and target network.
pub(crate) struct Ror {
    memory: RorState,
}

impl Rule for Ror {
    fn learn(
        &mut self,
        networks: &mut Networks,
        trajectories: &[&Trajectory],
        steps: usize,
        minibatch: usize,
    ) -> Result<UpdateStats> {
        let mut transitions = transitions_of(trajectories, networks.controllers.len());
        transitions.retain(|t| {
            networks.fits(t.controller, &t.state, &t.heads)
                && t.next_state.as_ref().is_none_or(|s| networks.fits(t.controller, s, &t.heads))
                && t.reward.is_finite()
        });
        self.td_update(networks, transitions, steps, minibatch)
    }

    fn greedy(&self) -> bool {
        true
    }

    /// RoR replays every earlier stage: a resumed run refills its memory from them.
    fn resume(&mut self, networks: &Networks, earlier: &mut dyn FnMut() -> Result<Vec<Trajectory>>) -> Result<()> {
        let earlier = earlier()?;
        let refs: Vec<&Trajectory> = earlier.iter().collect();
        self.remember(networks, transitions_of(&refs, networks.controllers.len()))?;
        tracing::info!(episodes = earlier.len(), "RoR replay memory refilled");
        Ok(())
    }

    fn loaded(&mut self, networks: &Networks) -> Result<()> {
        self.memory.sync_target(&networks.vs)
    }
}

impl Ror {
    /// Its target network is built (and drawn) after the online one, from `online`'s values.
    pub(crate) fn new(online: &nn::VarStore, hyper: &HyperConfig, learner: &LearnerConfig) -> Result<Self> {
        Ok(Ror { memory: RorState::new(online, hyper, learner)? })
    }

    /// Adds transitions to the replay memory, refusing any that does not fit its controller.
    pub(crate) fn remember(&mut self, networks: &Networks, transitions: Vec<Transition>) -> Result<()> {
        check_transitions(networks, &transitions)?;
        let ror = &mut self.memory;
        ror.replay.extend(transitions);
        while ror.replay.len() > ror.capacity {
            ror.replay.pop_front();
        }
        Ok(())
    }

    /// Remembers `transitions`, then `steps` TD minibatch steps of `minibatch` transitions drawn
    /// from the whole replay memory. `loss` is the mean Huber TD loss.
    pub(crate) fn td_update(
        &mut self,
        networks: &mut Networks,
        transitions: Vec<Transition>,
        steps: usize,
        minibatch: usize,
    ) -> Result<UpdateStats> {
        self.remember(networks, transitions)?;
        let mut stats = UpdateStats { steps, ..UpdateStats::default() };
        let n = self.memory.replay_len();
        if n > 0 {
            let minibatch = minibatch.clamp(1, n);
            for _ in 0..steps {
                let picks: Vec<usize> = (0..minibatch).map(|_| networks.rng.random_range(0..n)).collect();
                let loss = self.td_loss(networks, &picks);
                networks.opt.zero_grad();
                loss.backward();
                networks.opt.step();
                stats.loss += loss.double_value(&[]) / steps as f64;
                let ror = &mut self.memory;
                ror.steps += 1;
                if ror.steps.is_multiple_of(ror.target_every) {
                    ror.target_vs.copy(&networks.vs)?;
                }
            }
        }
        Ok(stats)
    }

    fn td_loss(&self, networks: &Networks, picks: &[usize]) -> Tensor {
        let ror = &self.memory;
        let batch: Vec<&Transition> = picks.iter().map(|&i| &ror.replay[i]).collect();
        let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
        for (c, net) in networks.controllers.iter().enumerate() {
            let rows: Vec<&&Transition> = batch.iter().filter(|t| t.controller == c).collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len() as i64;
            let dim = networks.state_dims[c] as i64;
            let zeros = vec![0.0f32; networks.state_dims[c]];
            let states = Tensor::from_slice(&rows.iter().flat_map(|t| t.state.iter().copied()).collect::<Vec<_>>())
                .reshape([n, dim]);
            let next = Tensor::from_slice(
                &rows.iter().flat_map(|t| t.next_state.as_ref().unwrap_or(&zeros).iter().copied()).collect::<Vec<_>>(),
            )
            .reshape([n, dim]);
            let live = Tensor::from_slice(&rows.iter().map(|t| f32::from(t.next_state.is_some())).collect::<Vec<_>>());
            let reward = Tensor::from_slice(&rows.iter().map(|t| t.reward).collect::<Vec<_>>());
            for (h, head) in net.heads.iter().enumerate() {
                let actions = Tensor::from_slice(&rows.iter().map(|t| t.heads[h] as i64).collect::<Vec<_>>());
                let q = head.forward(&states).gather(1, &actions.unsqueeze(1), false).squeeze_dim(1);
                let target = tch::no_grad(|| {
                    let best_next = ror.target[c].heads[h].forward(&next).max_dim(1, false).0;
                    &reward + best_next * &live * ror.gamma
                });
                let weight = n as f64 / batch.len() as f64;
                loss += q.smooth_l1_loss(&target, tch::Reduction::Mean, 1.0) * weight;
            }
        }
        loss
    }
}

fn check_transitions(networks: &Networks, transitions: &[Transition]) -> Result<()> {
    for t in transitions {
        let net = networks
            .controllers
            .get(t.controller)
            .ok_or_else(|| Error::BadState("transition of unknown controller".into()))?;
        let dim = networks.state_dims[t.controller];
        let state_ok = t.state.len() == dim && t.next_state.as_ref().is_none_or(|s| s.len() == dim);
        if !state_ok || t.heads.len() != net.heads.len() {
            return Err(Error::BadState("transition shape does not match its controller".into()));
        }
        if t.heads.iter().zip(&net.n_actions).any(|(a, n)| i64::from(*a) >= *n) {
            return Err(Error::BadState("transition action outside its head".into()));
        }
        if !t.reward.is_finite() || t.state.iter().chain(t.next_state.iter().flatten()).any(|x| !x.is_finite()) {
            return Err(Error::BadState("transition is not finite".into()));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::{DrawKey, HyperController};
    use autombpo_proto::config::{Algorithm, Knob};
    use autombpo_proto::{ControllerAction, F32s, HyperStep, Knobs, RunConfig, RunMode, Trajectory};

    fn ror_config() -> RunConfig {
        let mut config = RunConfig::preset("paper-hopperbullet").unwrap();
        // One knob and every measured feature: a 6-long state, one one-hot slot per toy step.
        config.hyper.controllers = vec![vec![Knob::Policy]];
        config.learner.algorithm = Algorithm::Ror;
        config.learner.ror_gamma = 0.9;
        config
    }

    /// The toy hyper-MDP of the PPO test (6 steps, +1 for the head picking `step % 3`, −1
    /// otherwise): RoR, exploring with ε = 0.1, must act optimally once trained.
    #[test]
    fn ror_learns_the_best_action_sequence_of_a_toy_hyper_mdp() {
        let config = ror_config();
        let dim = config.hyper.state_dim(0);
        let mut controller = HyperController::new(&config.hyper, &config.learner, 7).unwrap();
        let state_at = |t: usize| {
            let mut s = vec![0.0f32; dim];
            s[t % dim] = 1.0;
            s
        };
        let play = |controller: &mut HyperController, epsilon: f32, run_seed: u64| {
            let mut steps = Vec::new();
            for t in 0..6 {
                let draw = DrawKey { run_seed, hyper_step: t as u32 };
                let action =
                    controller.act_batch(&[vec![state_at(t)]], &[epsilon], &[draw]).unwrap().remove(0).remove(0);
                let reward = if action.heads[0] as usize == t % 3 { 1.0 } else { -1.0 };
                steps.push(HyperStep {
                    epoch: 0,
                    env_steps: t as u64,
                    states: vec![F32s(state_at(t))],
                    actions: vec![action],
                    answered: true,
                    policy_version: 0,
                    reward,
                    knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 20.0), (Knob::Rollout, 1.0)]),
                    model_trained: false,
                });
            }
            steps
        };
        let mut greedy_return = 0.0;
        for stage in 0..40u64 {
            let episodes: Vec<Trajectory> =
                (0..8).map(|e| trajectory(play(&mut controller, 0.3, stage * 9 + e))).collect();
            let refs: Vec<&Trajectory> = episodes.iter().collect();
            controller.learn(&refs, 30 * 8, 64).unwrap();
            greedy_return = play(&mut controller, 0.0, stage * 9 + 8).iter().map(|s| s.reward).sum::<f32>();
            if greedy_return >= 6.0 {
                break;
            }
        }
        assert_eq!(greedy_return, 6.0, "RoR's greedy schedule earns only {greedy_return} of 6");
    }

    fn trajectory(steps: Vec<HyperStep>) -> Trajectory {
        Trajectory {
            run: "t".into(),
            episode: 0,
            attempt: 0,
            worker: "w".into(),
            mode: RunMode::Train,
            env: "HopperBullet".into(),
            seed: 0,
            complete: true,
            steps,
            epoch_returns: F32s::default(),
            env_failovers: 0,
            model_errors: F32s::default(),
        }
    }

    #[test]
    fn unanswered_steps_merge_into_the_previous_transition() {
        let step = |answered: bool, reward: f32, x: f32| HyperStep {
            epoch: 0,
            env_steps: 0,
            states: vec![F32s(vec![x])],
            actions: vec![ControllerAction { heads: vec![1], logps: vec![-1.0] }],
            answered,
            policy_version: 0,
            reward,
            knobs: Knobs::with(&[(Knob::Ratio, 0.1), (Knob::Policy, 1.0), (Knob::Rollout, 1.0)]),
            model_trained: false,
        };
        let t = trajectory(vec![step(true, 1.0, 0.0), step(false, 2.0, 1.0), step(true, 4.0, 2.0)]);
        let out = transitions_of(&[&t], 1);
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].reward, out[0].next_state.clone()), (3.0, Some(vec![2.0])));
        assert_eq!((out[1].reward, out[1].next_state.clone()), (4.0, None));
        // Two controllers, the second acting only at the first and last steps (inert between).
        let two = |heads: Vec<u32>, reward: f32, x: f32| HyperStep {
            states: vec![F32s(vec![x]), F32s(vec![x])],
            actions: vec![
                ControllerAction { heads: vec![0], logps: vec![-1.0] },
                ControllerAction { heads, logps: vec![-1.0] },
            ],
            ..step(true, reward, x)
        };
        let t = trajectory(vec![two(vec![1], 1.0, 0.0), two(vec![], 2.0, 1.0), two(vec![2], 4.0, 2.0)]);
        let out = transitions_of(&[&t], 2);
        let second: Vec<&Transition> = out.iter().filter(|t| t.controller == 1).collect();
        assert_eq!(out.iter().filter(|t| t.controller == 0).count(), 3);
        assert_eq!(second.len(), 2);
        assert_eq!(
            (second[0].reward, second[0].next_state.clone(), second[0].heads.clone()),
            (3.0, Some(vec![2.0]), vec![1])
        );
    }

    #[test]
    fn malformed_transitions_are_refused() {
        let config = ror_config();
        let controller = HyperController::new(&config.hyper, &config.learner, 1).unwrap();
        let mut ror = Ror::new(&controller.networks.vs, &config.hyper, &config.learner).unwrap();
        let dim = config.hyper.state_dim(0);
        let good = Transition { controller: 0, state: vec![0.0; dim], heads: vec![1], reward: 1.0, next_state: None };
        let bad = [
            Transition { controller: 1, ..good.clone() },
            Transition { heads: vec![3], ..good.clone() },
            Transition { state: vec![0.0; dim + 1], ..good.clone() },
            Transition { reward: f32::NAN, ..good.clone() },
        ];
        for t in bad {
            assert!(ror.remember(&controller.networks, vec![t]).is_err());
        }
        assert!(ror.remember(&controller.networks, vec![good]).is_ok());
    }
}
