//! Deterministic evaluation on the evaluation env set, in parallel rounds retried after a lost env.

use crate::mbpo::agent::Agent;
use crate::mbpo::env::EnvSet;
use crate::mbpo::error::{Error, Result};

/// Evaluation rounds retried after a lost env.
const EVAL_TRIES: u32 = 3;
/// Steps after which an evaluation episode counts as truncated (envs have their own limit).
const EVAL_STEP_CAP: u32 = 100_000;

/// Mean return of `episodes` deterministic episodes on `envs`, run in rounds of at most
/// `envs.len()` parallel episodes; a round that loses an env is run again.
pub(super) fn evaluate(
    agent: &Agent,
    envs: &mut dyn EnvSet,
    episodes: u32,
    seed: u64,
    failovers: &mut u32,
) -> Result<f64> {
    let mut returns = Vec::with_capacity(episodes as usize);
    let mut round = 0u64;
    let mut tries = 0;
    while returns.len() < episodes as usize {
        let want = (episodes as usize - returns.len()).min(envs.len());
        let round_seed = seed.wrapping_add(round * envs.len() as u64);
        match eval_round(agent, envs, want, round_seed) {
            Ok(r) => {
                returns.extend(r);
                round += 1;
                tries = 0;
            }
            Err(Error::EnvLost(reason)) if tries + 1 < EVAL_TRIES => {
                tries += 1;
                *failovers += 1;
                tracing::warn!(%reason, tries, "eval env lost; rerunning the round");
            }
            Err(e) => return Err(e),
        }
    }
    Ok(returns.iter().sum::<f64>() / returns.len() as f64)
}

/// One round: `want` episodes in envs `0..want`, stepped together until all are done.
fn eval_round(agent: &Agent, envs: &mut dyn EnvSet, want: usize, seed: u64) -> Result<Vec<f64>> {
    let spec = envs.spec().clone();
    let mut obs = envs.reset_all(Some(seed))?;
    Error::check_dim("reset_all observations", envs.len(), obs.len())?;
    for o in &obs {
        spec.check_obs(o)?;
    }
    let mut returns = vec![0.0; want];
    let mut running: Vec<usize> = (0..want).collect();
    let mut steps = 0;
    while !running.is_empty() {
        let flat: Vec<f32> = running.iter().flat_map(|&i| obs[i].iter().copied()).collect();
        let unit = agent.act_deterministic(&flat, running.len())?;
        let mut actions = Vec::with_capacity(unit.len());
        for a in unit.chunks(spec.act_dim) {
            actions.extend(spec.scale_action(a)?);
        }
        let out = envs.step_many(&running, &actions)?;
        Error::check_dim("step_many transitions", running.len(), out.len())?;
        steps += 1;
        let mut still = Vec::with_capacity(running.len());
        for (&i, t) in running.iter().zip(out) {
            t.check(&spec)?;
            returns[i] += t.reward as f64;
            if !t.done() && steps < EVAL_STEP_CAP {
                obs[i] = t.obs;
                still.push(i);
            }
        }
        running = still;
    }
    Ok(returns)
}
