//! RoR's replay memory and target network (Lai et al. 2021, §5.1; `ror.rs` is its rule, which
//! keeps them).

use std::collections::VecDeque;

use autombpo_proto::config::{HyperConfig, LearnerConfig};
use autombpo_proto::Trajectory;
use tch::nn;
use tch::Device;

use super::net::{build_nets, ControllerNet};
use crate::error::Result;

/// One hyper-step of one controller, as replayed by RoR.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub controller: usize,
    pub state: Vec<f32>,
    pub heads: Vec<u32>,
    pub reward: f32,
    /// The next answered hyper-step's state; `None` after the last one.
    pub next_state: Option<Vec<f32>>,
}

/// The transitions of finished hyper-episodes, per controller: from one decision of the
/// controller to its next, with the rewards in between summed. Hyper-steps the learner did not
/// answer, and those where the controller's action had no effect (a rollout-only controller
/// between epoch starts: recorded with no heads), are not decisions of that controller.
pub fn transitions_of(trajectories: &[&Trajectory], n_controllers: usize) -> Vec<Transition> {
    let mut out = Vec::new();
    for t in trajectories {
        let well_formed = |s: &autombpo_proto::HyperStep| {
            s.answered && s.states.len() == n_controllers && s.actions.len() == n_controllers
        };
        for c in 0..n_controllers {
            let decisions: Vec<usize> = (0..t.steps.len())
                .filter(|&i| well_formed(&t.steps[i]) && !t.steps[i].actions[c].heads.is_empty())
                .collect();
            for (k, &i) in decisions.iter().enumerate() {
                let next = decisions.get(k + 1).copied();
                let end = next.unwrap_or(t.steps.len());
                out.push(Transition {
                    controller: c,
                    state: t.steps[i].states[c].0.clone(),
                    heads: t.steps[i].actions[c].heads.clone(),
                    reward: t.steps[i..end].iter().map(|s| s.reward).sum(),
                    next_state: next.map(|n| t.steps[n].states[c].0.clone()),
                });
            }
        }
    }
    out
}

/// RoR's replay memory and target network.
pub(crate) struct RorState {
    pub(crate) target_vs: nn::VarStore,
    pub(crate) target: Vec<ControllerNet>,
    pub(crate) replay: VecDeque<Transition>,
    pub(crate) capacity: usize,
    pub(crate) gamma: f64,
    pub(crate) target_every: u64,
    pub(crate) steps: u64,
}

impl RorState {
    pub(crate) fn new(online: &nn::VarStore, hyper: &HyperConfig, learner: &LearnerConfig) -> Result<Self> {
        let mut target_vs = nn::VarStore::new(Device::Cpu);
        let target = build_nets(&target_vs, hyper, learner);
        target_vs.copy(online)?;
        target_vs.freeze();
        Ok(RorState {
            target_vs,
            target,
            replay: VecDeque::new(),
            capacity: learner.ror_replay as usize,
            gamma: learner.ror_gamma as f64,
            target_every: learner.ror_target_every.max(1) as u64,
            steps: 0,
        })
    }

    pub(crate) fn sync_target(&mut self, online: &nn::VarStore) -> Result<()> {
        self.target_vs.copy(online)?;
        Ok(())
    }

    pub(crate) fn replay_len(&self) -> usize {
        self.replay.len()
    }
}
