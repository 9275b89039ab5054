//! What the controllers' rules share (`controller/mod.rs`): the networks they update, the
//! interface each rule offers, what an update reports.

use autombpo_proto::Trajectory;
use rand::rngs::StdRng;
use tch::nn;

use super::net::ControllerNet;
use crate::error::Result;

/// What one stage's update did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    /// PPO's clipped loss, or RoR's Huber TD loss, averaged over the steps.
    pub loss: f64,
    /// Share of the (sample, head) ratios outside the clip range (PPO; 0 for RoR).
    pub clip_fraction: f64,
    pub value_loss: f64,
    pub steps: usize,
}

/// The controllers' networks, their optimiser and what every rule's update shares.
pub(crate) struct Networks {
    pub(crate) vs: nn::VarStore,
    pub(crate) controllers: Vec<ControllerNet>,
    pub(crate) opt: nn::Optimizer,
    /// State length of each controller.
    pub(crate) state_dims: Vec<usize>,
    /// The leading controllers that act but are not trained (the staged scheme).
    pub(crate) frozen: usize,
    /// The updates' minibatch draws.
    pub(crate) rng: StdRng,
}

impl Networks {
    /// Whether a recorded decision fits controller `c` (a malformed trajectory must not stop
    /// the run's training; its bad steps are left out).
    pub(crate) fn fits(&self, c: usize, state: &[f32], heads: &[u32]) -> bool {
        let Some(net) = self.controllers.get(c) else { return false };
        state.len() == self.state_dims[c]
            && state.iter().all(|x| x.is_finite())
            && heads.len() == net.heads.len()
            && heads.iter().zip(&net.n_actions).all(|(&h, &n)| i64::from(h) < n)
    }
}

/// How the controllers learn from a stage's hyper-episodes, and how they act outside ε.
pub(crate) trait Rule: Send {
    /// `steps` minibatch steps of `minibatch` on what `trajectories` hold for this rule.
    fn learn(
        &mut self,
        networks: &mut Networks,
        trajectories: &[&Trajectory],
        steps: usize,
        minibatch: usize,
    ) -> Result<UpdateStats>;

    /// Whether every head takes its highest-scored move (RoR's action values) whatever the
    /// acting asked for.
    fn greedy(&self) -> bool {
        false
    }

    /// A resumed run: what the rule keeps beside the networks, rebuilt from the hyper-episodes
    /// of the stages before (`earlier` reads them from the run dir, only if asked).
    fn resume(&mut self, _networks: &Networks, _earlier: &mut dyn FnMut() -> Result<Vec<Trajectory>>) -> Result<()> {
        Ok(())
    }

    /// The networks were just loaded from a checkpoint.
    fn loaded(&mut self, _networks: &Networks) -> Result<()> {
        Ok(())
    }
}
