//! Model rollouts (MBPO, Janner et al. 2019, algorithm 2 lines 7–9; the `ModelEnv` of mbrl-lib):
//! k-step branched rollouts from start states drawn from the real buffer, actions from the
//! current (stochastic) policy, each sample stepped by one elite member chosen uniformly at
//! random for that sample and step, terminations from the env's static function; terminated
//! samples stop, every transition goes to the model pool.
//!
//! Only the chosen member is evaluated for a sample: each step groups the samples by member
//! and runs every member on its own group (never all E members on everything).

use std::time::Instant;

use tch::{Device, Tensor};

use super::buffer::ReplayBuffer;
use super::error::{Error, Result};
use super::model::TransitionModel;
use super::rng::Rng;
use super::sac::Sac;
use super::tensor::to_host;
use super::termination::Termination;

/// Rows per policy/model forward pass: a chunk's hidden activations (2048 × 200 floats,
/// 1.6 MB) stay in a core's cache between layers; 100 000 Hopper states took 627 ms at 16 384
/// rows and 470 ms at 2048 (`autombpo-bench mbpo --figures rollout`).
const CHUNK: i64 = 2048;

/// What one rollout produced.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RolloutStats {
    pub start_states: usize,
    /// Transitions written to the model pool.
    pub transitions: usize,
    /// Predictions dropped for being non-finite (a diverged model).
    pub non_finite: usize,
    /// Steps taken before every sample had terminated (at most k).
    pub steps: u32,
    pub seconds: f64,
}

impl RolloutStats {
    /// Mean rollout length (transitions per start state).
    pub fn mean_length(&self) -> f64 {
        self.transitions as f64 / self.start_states.max(1) as f64
    }
}

/// Rolls `start_obs [N, obs]` forward `length` steps through `model` under `policy`, pushing
/// every transition into `pool`.
pub fn rollout(
    model: &TransitionModel,
    policy: &Sac,
    terminal: &Termination,
    start_obs: &Tensor,
    length: u32,
    rng: &mut Rng,
    pool: &mut ReplayBuffer,
) -> Result<RolloutStats> {
    let start = Instant::now();
    let obs_dim = model.obs_dim();
    Error::check_dim("rollout start states", obs_dim, *start_obs.size().get(1).unwrap_or(&0) as usize)?;
    let elites = model.elites().to_vec();
    if elites.is_empty() {
        return Err(Error::invalid("model elites", "the model has no elites"));
    }
    let device = model.device();
    let mut stats = RolloutStats { start_states: start_obs.size()[0] as usize, ..RolloutStats::default() };
    let mut obs = start_obs.to_device(device);
    for _ in 0..length {
        let n = obs.size()[0] as usize;
        if n == 0 {
            break;
        }
        stats.steps += 1;
        let (order, counts) = group_by_member(n, elites.len(), rng, device);
        obs = obs.index_select(0, &order);
        let act = chunked(&obs, |o| Ok(policy.sample_actions(o, rng).0))?;
        let noise = rng.normal_tensor(&[n as i64, obs_dim as i64 + 1], device);
        let (mut next, mut reward) = (Vec::new(), Vec::new());
        let mut offset = 0i64;
        for (slot, &count) in counts.iter().enumerate() {
            let mut done = 0i64;
            while done < count {
                let len = CHUNK.min(count - done);
                let at = offset + done;
                let (o, r) = model.sample_member(
                    elites[slot],
                    &obs.narrow(0, at, len),
                    &act.narrow(0, at, len),
                    &noise.narrow(0, at, len),
                )?;
                next.push(o);
                reward.push(r);
                done += len;
            }
            offset += count;
        }
        let next = Tensor::cat(&next, 0);
        let reward = Tensor::cat(&reward, 0);
        let (next_h, reward_h) = (to_host(&next)?, to_host(&reward)?);
        let terminated = terminal.apply(&next_h);
        let finite: Vec<bool> = next_h
            .chunks(obs_dim)
            .zip(&reward_h)
            .map(|(row, r)| r.is_finite() && row.iter().all(|v| v.is_finite()))
            .collect();
        let keep_rows: Vec<i64> = (0..n).filter(|&i| finite[i]).map(|i| i as i64).collect();
        let go_on: Vec<i64> = (0..n).filter(|&i| finite[i] && !terminated[i]).map(|i| i as i64).collect();
        let done: Vec<f32> = terminated.iter().map(|&t| if t { 1.0 } else { 0.0 }).collect();
        let done = Tensor::from_slice(&done).view([n as i64, 1]).to_device(device);
        let rows = Tensor::cat(&[&obs, &act, &reward, &next, &done], 1);
        let rows = if keep_rows.len() == n { rows } else { rows.index_select(0, &index(&keep_rows, device)) };
        pool.push_rows(&rows)?;
        stats.transitions += keep_rows.len();
        stats.non_finite += n - keep_rows.len();
        obs = next.index_select(0, &index(&go_on, device));
    }
    stats.seconds = start.elapsed().as_secs_f64();
    tracing::debug!(
        start_states = stats.start_states,
        transitions = stats.transitions,
        steps = stats.steps,
        non_finite = stats.non_finite,
        seconds = stats.seconds,
        "model rollout"
    );
    Ok(stats)
}

fn index(rows: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(rows).to_device(device)
}

/// Draws a member slot for each of `n` samples and returns the sample order grouped by slot
/// (a counting sort) with the group sizes.
fn group_by_member(n: usize, slots: usize, rng: &mut Rng, device: Device) -> (Tensor, Vec<i64>) {
    let assigned: Vec<usize> = (0..n).map(|_| rng.below(slots)).collect();
    let mut counts = vec![0i64; slots];
    for &s in &assigned {
        counts[s] += 1;
    }
    let mut next: Vec<i64> = counts
        .iter()
        .scan(0, |acc, &c| {
            let start = *acc;
            *acc += c;
            Some(start)
        })
        .collect();
    let mut order = vec![0i64; n];
    for (i, &s) in assigned.iter().enumerate() {
        order[next[s] as usize] = i as i64;
        next[s] += 1;
    }
    (index(&order, device), counts)
}

/// Applies `f` to `x` in row chunks of [`CHUNK`] and concatenates the results.
fn chunked(x: &Tensor, mut f: impl FnMut(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let n = x.size()[0];
    if n <= CHUNK {
        return f(x);
    }
    let mut parts = Vec::new();
    let mut start = 0;
    while start < n {
        let len = CHUNK.min(n - start);
        parts.push(f(&x.narrow(0, start, len))?);
        start += len;
    }
    Ok(Tensor::cat(&parts, 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_cover_every_sample_once() {
        let (order, counts) = group_by_member(1000, 5, &mut Rng::new(1), Device::Cpu);
        let mut seen: Vec<i64> = Vec::try_from(&order).unwrap();
        assert_eq!(counts.iter().sum::<i64>(), 1000);
        assert!(counts.iter().all(|&c| c > 150 && c < 250), "{counts:?}");
        seen.sort();
        assert_eq!(seen, (0..1000).collect::<Vec<i64>>());
    }
}
