//! The real-env side of a run: the running path, stepping and resets that survive a lost env.

use super::stats::Tally;
use crate::mbpo::agent::Agent;
use crate::mbpo::env::{Env, EnvSpec};
use crate::mbpo::error::{Error, Result};

/// Longest training path: it ends (stored, truncated) and the env is reset, as the sampler's
/// `max_path_length` in the MBPO and AutoMBPO code (every served env also truncates there).
pub const MAX_PATH_LENGTH: usize = 1000;

/// Resets tried in a row while the env keeps getting lost.
const RESET_TRIES: u32 = 3;

/// The running training episode: its current observation, return so far, and the
/// transitions not yet stored (the path).
pub(super) struct Episode {
    pub(super) obs: Vec<f32>,
    ret: f64,
    path: Vec<Step>,
}

/// One real transition of the running path.
struct Step {
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: f32,
    next_obs: Vec<f32>,
    terminated: bool,
    logp: f32,
}

impl Episode {
    pub(super) fn new(obs: Vec<f32>) -> Self {
        Episode { obs, ret: 0.0, path: Vec::new() }
    }
}

/// The real-env side of a run: the env, its episode, counters.
pub(super) struct Real<'a> {
    pub(super) env: &'a mut dyn Env,
    pub(super) spec: EnvSpec,
    pub(super) episode: Episode,
    pub(super) steps: u64,
    pub(super) failovers: u32,
}

impl Real<'_> {
    /// Stores the running path's transitions (the path has ended).
    pub(super) fn end_path(&mut self, agent: &mut Agent) -> Result<()> {
        for s in self.episode.path.drain(..) {
            agent.store(&s.obs, &s.act, s.reward, &s.next_obs, s.terminated, s.logp)?;
        }
        Ok(())
    }

    /// Resets, retrying while the env is lost.
    pub(super) fn reset(&mut self, seed: Option<u64>, tally: &mut Tally) -> Result<()> {
        let mut tries = 0;
        loop {
            match self.env.reset(seed) {
                Ok(obs) => {
                    self.spec.check_obs(&obs)?;
                    self.episode = Episode::new(obs);
                    return Ok(());
                }
                Err(Error::EnvLost(reason)) if tries + 1 < RESET_TRIES => {
                    tries += 1;
                    self.failovers += 1;
                    tally.failovers += 1;
                    tracing::warn!(%reason, tries, "env lost on reset; retrying");
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// One real step with `action` (in [-1, 1]) of log-density `logp`; adds the transition to
    /// the path, and at the path's end stores the path and resets.
    pub(super) fn step(&mut self, agent: &mut Agent, action: &[f32], logp: f32, tally: &mut Tally) -> Result<()> {
        let env_action = self.spec.scale_action(action)?;
        match self.env.step(&env_action) {
            Ok(t) => {
                t.check(&self.spec)?;
                self.steps += 1;
                self.episode.ret += t.reward as f64;
                let done = t.done();
                let obs = std::mem::replace(&mut self.episode.obs, t.obs.clone());
                let step = Step {
                    obs,
                    act: action.to_vec(),
                    reward: t.reward,
                    next_obs: t.obs,
                    terminated: t.terminated,
                    logp,
                };
                self.episode.path.push(step);
                if done || self.episode.path.len() >= MAX_PATH_LENGTH {
                    tally.episodes += 1;
                    tally.episode_returns += self.episode.ret;
                    self.end_path(agent)?;
                    self.reset(None, tally)
                } else {
                    Ok(())
                }
            }
            Err(Error::EnvLost(reason)) => {
                self.failovers += 1;
                tally.failovers += 1;
                tracing::warn!(%reason, steps = self.steps, "env lost; the path ends as truncated");
                self.end_path(agent)?;
                self.reset(None, tally)
            }
            Err(e) => Err(e),
        }
    }
}
