//! The real environment as the MBPO core sees it: a synchronous step/reset interface for the
//! training env, and a set of evaluation envs stepped together (one step-many query per step
//! for a remote set).
//!
//! Actions cross this interface in the env's own bounds; the agent works in [-1, 1]^act_dim and
//! maps through [`EnvSpec::scale_action`]. Implementations report a lost env (dead server,
//! dropped connection) as [`Error::EnvLost`]: the caller resets, which re-makes the env.

use super::error::{Error, Result};

/// Shapes and action bounds of an environment.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Lower action bound per dimension.
    pub action_low: Vec<f32>,
    /// Upper action bound per dimension.
    pub action_high: Vec<f32>,
}

impl EnvSpec {
    /// A spec with finite bounds `low < high` of length `act_dim`.
    pub fn new(obs_dim: usize, action_low: Vec<f32>, action_high: Vec<f32>) -> Result<Self> {
        Error::check_dim("action_high", action_low.len(), action_high.len())?;
        if obs_dim == 0 || action_low.is_empty() {
            return Err(Error::invalid("env spec", "obs_dim and act_dim must be at least 1"));
        }
        Error::check_finite("action bounds", &action_low)?;
        Error::check_finite("action bounds", &action_high)?;
        if action_low.iter().zip(&action_high).any(|(l, h)| l >= h) {
            return Err(Error::invalid("env spec", "every action_low must be below action_high"));
        }
        Ok(EnvSpec { obs_dim, act_dim: action_low.len(), action_low, action_high })
    }

    /// A spec with symmetric bounds `[-bound, bound]` in every action dimension.
    pub fn symmetric(obs_dim: usize, act_dim: usize, bound: f32) -> Result<Self> {
        EnvSpec::new(obs_dim, vec![-bound; act_dim], vec![bound; act_dim])
    }

    /// Maps an action in [-1, 1]^act_dim to the env's bounds.
    pub fn scale_action(&self, unit: &[f32]) -> Result<Vec<f32>> {
        Error::check_dim("action", self.act_dim, unit.len())?;
        Error::check_finite("action", unit)?;
        Ok(unit
            .iter()
            .zip(self.action_low.iter().zip(&self.action_high))
            .map(|(&u, (&lo, &hi))| lo + (u.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo))
            .collect())
    }

    /// Checks an observation coming out of the env: right length, all finite.
    pub fn check_obs(&self, obs: &[f32]) -> Result<()> {
        Error::check_dim("observation", self.obs_dim, obs.len())?;
        Error::check_finite("observation", obs)
    }
}

/// What one env step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// The observation after the step.
    pub obs: Vec<f32>,
    pub reward: f32,
    /// The MDP ended (a terminal state: no bootstrapping).
    pub terminated: bool,
    /// The episode was cut (time limit, lost env: bootstrapping continues).
    pub truncated: bool,
}

impl Transition {
    /// Checks obs length and finiteness of obs and reward.
    pub fn check(&self, spec: &EnvSpec) -> Result<()> {
        spec.check_obs(&self.obs)?;
        Error::check_finite("reward", &[self.reward])
    }

    /// The episode is over (terminated or truncated).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One real environment, stepped synchronously.
pub trait Env {
    /// Shapes and action bounds.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode (re-making the env if it was lost); `seed` seeds the env's RNG.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>>;

    /// Steps with an action within the env's bounds.
    fn step(&mut self, action: &[f32]) -> Result<Transition>;
}

/// Several copies of one environment, stepped together (evaluation).
pub trait EnvSet {
    /// Shapes and action bounds (the same for every member).
    fn spec(&self) -> &EnvSpec;

    /// Number of envs in the set.
    fn len(&self) -> usize;

    /// Whether the set has no envs.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Starts an episode in every env; member `i` is seeded with `seed + i` when a seed is given.
    fn reset_all(&mut self, seed: Option<u64>) -> Result<Vec<Vec<f32>>> {
        let ids: Vec<usize> = (0..self.len()).collect();
        self.reset_some(&ids, seed)
    }

    /// Starts an episode in the envs `ids` only (the others keep theirs), seeded as by
    /// [`EnvSet::reset_all`]; returns one observation per id, in order.
    fn reset_some(&mut self, ids: &[usize], seed: Option<u64>) -> Result<Vec<Vec<f32>>>;

    /// Steps the envs `ids` (still running ones, increasing) with `actions`, `ids.len() × act_dim`
    /// floats row by row, in env bounds; returns one transition per id, in order.
    fn step_many(&mut self, ids: &[usize], actions: &[f32]) -> Result<Vec<Transition>>;
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        (**self).reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<Transition> {
        (**self).step(action)
    }
}

/// An [`EnvSet`] of in-process [`Env`]s, stepped one after the other.
#[derive(Debug)]
pub struct LocalEnvSet<E> {
    envs: Vec<E>,
    spec: EnvSpec,
}

impl<E: Env> LocalEnvSet<E> {
    /// A set of at least one env, all with the same spec.
    pub fn new(envs: Vec<E>) -> Result<Self> {
        let spec = envs.first().ok_or_else(|| Error::invalid("env set", "needs at least one env"))?.spec().clone();
        if envs.iter().any(|e| e.spec() != &spec) {
            return Err(Error::invalid("env set", "all envs must have the same spec"));
        }
        Ok(LocalEnvSet { envs, spec })
    }
}

impl<E: Env> EnvSet for LocalEnvSet<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn len(&self) -> usize {
        self.envs.len()
    }

    fn reset_some(&mut self, ids: &[usize], seed: Option<u64>) -> Result<Vec<Vec<f32>>> {
        let n = self.envs.len();
        ids.iter()
            .map(|&i| {
                let env = self.envs.get_mut(i).ok_or(Error::Dim { what: "env id", expected: n, got: i })?;
                env.reset(seed.map(|s| s.wrapping_add(i as u64)))
            })
            .collect()
    }

    fn step_many(&mut self, ids: &[usize], actions: &[f32]) -> Result<Vec<Transition>> {
        let act_dim = self.spec.act_dim;
        Error::check_dim("step_many actions", ids.len() * act_dim, actions.len())?;
        ids.iter()
            .zip(actions.chunks(act_dim))
            .map(|(&i, a)| {
                let n = self.envs.len();
                self.envs.get_mut(i).ok_or(Error::Dim { what: "env id", expected: n, got: i })?.step(a)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Counter {
        spec: EnvSpec,
        t: u32,
    }

    impl Env for Counter {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }

        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
            self.t = 0;
            Ok(vec![seed.unwrap_or(0) as f32])
        }

        fn step(&mut self, action: &[f32]) -> Result<Transition> {
            Error::check_dim("action", 1, action.len())?;
            self.t += 1;
            Ok(Transition { obs: vec![self.t as f32], reward: action[0], terminated: false, truncated: self.t >= 3 })
        }
    }

    #[test]
    fn scales_actions_to_bounds() {
        let spec = EnvSpec::new(2, vec![-2.0, 0.0], vec![2.0, 1.0]).unwrap();
        assert_eq!(spec.scale_action(&[0.5, -1.0]).unwrap(), vec![1.0, 0.0]);
        assert_eq!(spec.scale_action(&[3.0, 1.0]).unwrap(), vec![2.0, 1.0]);
        assert!(matches!(spec.scale_action(&[0.0]), Err(Error::Dim { .. })));
        assert!(matches!(spec.scale_action(&[f32::NAN, 0.0]), Err(Error::NonFinite { .. })));
        assert!(EnvSpec::new(2, vec![1.0], vec![1.0]).is_err());
        assert!(matches!(spec.check_obs(&[0.0, f32::INFINITY]), Err(Error::NonFinite { .. })));
    }

    #[test]
    fn local_set_steps_the_named_envs() {
        let spec = EnvSpec::symmetric(1, 1, 1.0).unwrap();
        let envs = (0..3).map(|_| Counter { spec: spec.clone(), t: 0 }).collect();
        let mut set = LocalEnvSet::new(envs).unwrap();
        assert_eq!(set.reset_all(Some(10)).unwrap(), vec![vec![10.0], vec![11.0], vec![12.0]]);
        let out = set.step_many(&[0, 2], &[0.5, -0.5]).unwrap();
        assert_eq!(out.iter().map(|t| t.reward).collect::<Vec<_>>(), vec![0.5, -0.5]);
        assert!(matches!(set.step_many(&[0], &[0.5, 0.5]), Err(Error::Dim { .. })));
        assert!(matches!(set.step_many(&[7], &[0.5]), Err(Error::Dim { .. })));
        assert_eq!(set.reset_some(&[2], Some(10)).unwrap(), vec![vec![12.0]]);
        let stepped = set.step_many(&[0, 2], &[1.0, 1.0]).unwrap();
        assert_eq!(stepped.iter().map(|t| t.obs[0]).collect::<Vec<_>>(), [2.0, 1.0]);
        assert!(matches!(set.reset_some(&[3], None), Err(Error::Dim { .. })));
    }
}
