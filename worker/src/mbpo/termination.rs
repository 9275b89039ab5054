//! MBPO's "static" termination functions (Janner et al. 2019, code `static/*.py`): whether a
//! model-predicted transition ends the episode, from (obs, act, next_obs) alone, mirroring each
//! served environment's own rule so model rollouts stop where real episodes would.
//!
//! Observation layouts: the MuJoCo v5 envs exclude the x (and y) position, so `obs[0]` is the
//! torso height and, for the planar walkers, `obs[1]` the torso angle; the PyBullet walkers'
//! `obs[0]` is the height relative to the start (≈ 1.25) and `obs[7]` the pitch.

use super::error::{Error, Result};

/// `fn(obs, act, next_obs) -> terminated`.
pub type TerminationFn = fn(&[f32], &[f32], &[f32]) -> bool;

/// The termination function of a served environment (paper name or gymnasium id).
pub fn for_env(name: &str) -> Result<TerminationFn> {
    Ok(match name {
        "Hopper" | "Hopper-v5" => hopper,
        "Walker2d-v5" => walker2d,
        "Ant" | "Ant-v5" => ant,
        "Humanoid" | "Humanoid-v5" => humanoid,
        "HopperBullet" | "HopperBulletEnv-v0" | "Walker2dBullet" | "Walker2DBulletEnv-v0" => bullet_walker,
        "HalfCheetahBullet" | "HalfCheetahBulletEnv-v0" => only_non_finite,
        "InvertedPendulum-v5" => inverted_pendulum,
        "HalfCheetah-v5" | "Pendulum-v1" => never,
        other => return Err(Error::UnknownEnv(other.to_string())),
    })
}

/// Applies `f` row by row to flat `[n × dim]` arrays.
pub fn apply(
    f: TerminationFn,
    obs: &[f32],
    act: &[f32],
    next_obs: &[f32],
    obs_dim: usize,
    act_dim: usize,
) -> Vec<bool> {
    obs.chunks(obs_dim).zip(act.chunks(act_dim)).zip(next_obs.chunks(obs_dim)).map(|((o, a), n)| f(o, a, n)).collect()
}

fn finite(x: &[f32]) -> bool {
    x.iter().all(|v| v.is_finite())
}

/// Hopper-v5 healthy rules: finite, |obs[1:]| < 100, z > 0.7, |angle| < 0.2.
fn hopper(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    let healthy = finite(next) && next[1..].iter().all(|v| v.abs() < 100.0) && next[0] > 0.7 && next[1].abs() < 0.2;
    !healthy
}

/// Walker2d-v5: z in (0.8, 2.0), angle in (-1, 1).
fn walker2d(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    let healthy = finite(next) && next[0] > 0.8 && next[0] < 2.0 && next[1].abs() < 1.0;
    !healthy
}

/// Ant-v5 with its default healthy range: finite and 0.2 ≤ z ≤ 1.0 (inclusive, as gymnasium).
fn ant(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    let healthy = finite(next) && (0.2..=1.0).contains(&next[0]);
    !healthy
}

/// Humanoid-v5: 1.0 < z < 2.0.
fn humanoid(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    let healthy = finite(next) && next[0] > 1.0 && next[0] < 2.0;
    !healthy
}

/// PyBullet Hopper and Walker2D: alive iff height = obs[0] + 1.25 > 0.8 and |pitch| < 1.
fn bullet_walker(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    let alive = finite(next) && next[0] + 1.25 > 0.8 && next[7].abs() < 1.0;
    !alive
}

/// InvertedPendulum-v5: |angle| > 0.2 or non-finite.
fn inverted_pendulum(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    !(finite(next) && next[1].abs() <= 0.2)
}

/// Envs without terminal states that still stop a rollout on a non-finite prediction.
fn only_non_finite(_: &[f32], _: &[f32], next: &[f32]) -> bool {
    !finite(next)
}

/// HalfCheetah-v5 and Pendulum-v1 never terminate (time limits only).
fn never(_: &[f32], _: &[f32], _: &[f32]) -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_checked_cases() {
        let hop = for_env("Hopper").unwrap();
        let mut s = vec![1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!(!hop(&[], &[], &s));
        s[1] = 0.25;
        assert!(hop(&[], &[], &s));
        s[1] = 0.0;
        s[0] = 0.6;
        assert!(hop(&[], &[], &s));
        s[0] = 1.25;
        s[5] = 150.0;
        assert!(hop(&[], &[], &s));
        s[5] = f32::NAN;
        assert!(hop(&[], &[], &s));
        let ant = for_env("Ant").unwrap();
        assert!(!ant(&[], &[], &[0.5, 0.0]) && ant(&[], &[], &[1.1, 0.0]) && ant(&[], &[], &[0.1, 0.0]));
        let hum = for_env("Humanoid").unwrap();
        assert!(!hum(&[], &[], &[1.4]) && hum(&[], &[], &[0.9]) && hum(&[], &[], &[2.1]));
        let bullet = for_env("Walker2dBullet").unwrap();
        let mut b = vec![0.0; 22];
        assert!(!bullet(&[], &[], &b));
        b[0] = -0.5;
        assert!(bullet(&[], &[], &b));
        b[0] = 0.0;
        b[7] = -1.2;
        assert!(bullet(&[], &[], &b));
        let cheetah = for_env("HalfCheetahBullet").unwrap();
        assert!(!cheetah(&[], &[], &[100.0, -5.0]) && cheetah(&[], &[], &[f32::INFINITY]));
        let ip = for_env("InvertedPendulum-v5").unwrap();
        assert!(!ip(&[], &[], &[0.0, 0.1, 0.0, 0.0]) && ip(&[], &[], &[0.0, -0.3, 0.0, 0.0]));
        assert!(!for_env("Pendulum-v1").unwrap()(&[], &[], &[f32::NAN]));
        assert!(matches!(for_env("CartPole-v1"), Err(Error::UnknownEnv(_))));
        let flags = apply(ip, &[0.0; 8], &[0.0; 2], &[0.0, 0.1, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0], 4, 1);
        assert_eq!(flags, vec![false, true]);
    }
}
