//! Test environments written out in Rust.

use std::f32::consts::PI;

use autombpo_proto::config::RunConfig;
use autombpo_worker::mbpo::{Env, EnvSpec, Error, Result, Transition};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Gymnasium's Pendulum-v1 (classic swing-up): obs (cos θ, sin θ, θ̇), torque in [-2, 2],
/// reward −(θ² + 0.1·θ̇² + 0.001·u²) with θ normalised to [-π, π), 200-step episodes that end by
/// truncation (never termination).
#[derive(Debug)]
pub struct Pendulum {
    spec: EnvSpec,
    rng: StdRng,
    theta: f32,
    theta_dot: f32,
    t: u32,
}

impl Pendulum {
    pub const MAX_STEPS: u32 = 200;

    pub fn new() -> Self {
        Pendulum {
            spec: EnvSpec::symmetric(3, 1, 2.0).unwrap(),
            rng: StdRng::seed_from_u64(0),
            theta: 0.0,
            theta_dot: 0.0,
            t: 0,
        }
    }

    fn obs(&self) -> Vec<f32> {
        vec![self.theta.cos(), self.theta.sin(), self.theta_dot]
    }
}

impl Default for Pendulum {
    fn default() -> Self {
        Pendulum::new()
    }
}

fn angle_normalize(x: f32) -> f32 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        if let Some(seed) = seed {
            self.rng = StdRng::seed_from_u64(seed);
        }
        self.theta = self.rng.random_range(-PI..PI);
        self.theta_dot = self.rng.random_range(-1.0..1.0);
        self.t = 0;
        Ok(self.obs())
    }

    fn step(&mut self, action: &[f32]) -> Result<Transition> {
        if action.len() != 1 {
            return Err(Error::Dim { what: "action", expected: 1, got: action.len() });
        }
        let (g, m, l, dt) = (10.0f32, 1.0f32, 1.0f32, 0.05f32);
        let u = action[0].clamp(-2.0, 2.0);
        let th = self.theta;
        let cost = angle_normalize(th).powi(2) + 0.1 * self.theta_dot.powi(2) + 0.001 * u * u;
        let new_dot = (self.theta_dot + (3.0 * g / (2.0 * l) * th.sin() + 3.0 / (m * l * l) * u) * dt).clamp(-8.0, 8.0);
        self.theta = th + new_dot * dt;
        self.theta_dot = new_dot;
        self.t += 1;
        Ok(Transition { obs: self.obs(), reward: -cost, terminated: false, truncated: self.t >= Self::MAX_STEPS })
    }
}

/// A CI-sized MBPO configuration for Pendulum.
pub fn pendulum_config() -> RunConfig {
    let mut c = RunConfig::preset("smoke").unwrap();
    c.env.name = "Pendulum-v1".into();
    c.env.eval_episodes = 4;
    c.sac.hidden = vec![64, 64];
    c.sac.batch_size = 128;
    c.sac.target_entropy = -1.0;
    c.model.ensemble_size = 5;
    c.model.elites = 3;
    c.model.hidden = 64;
    c.model.hidden_layers = 2;
    c.model.weight_decay = vec![2.5e-5, 5e-5, 1e-4];
    c.model.batch_size = 128;
    // Pendulum's reward is slow to fit under the NLL: give each training room to improve.
    c.model.patience = 20;
    c.model.max_train_epochs = 200;
    c.mbpo.epoch_length = 200;
    c.mbpo.init_exploration_steps = 400;
    c.mbpo.real_buffer_capacity = 10_000;
    c.mbpo.rollout_every = 50;
    c.mbpo.rollout_batch_size = 1000;
    c.mbpo.fixed_model_train_every = 200;
    c.mbpo.fixed.real_ratio = 0.5;
    c.mbpo.fixed.policy_updates = 10;
    c.mbpo.fixed.rollout_epoch_start = 0;
    c.mbpo.fixed.rollout_epoch_end = 1;
    c.mbpo.fixed.rollout_min = 1;
    c.mbpo.fixed.rollout_max = 1;
    c
}

/// A small, fast Pendulum configuration for the step-level tests.
#[allow(dead_code)] // each test binary uses a different part of this module
pub fn tiny_config() -> RunConfig {
    let mut c = pendulum_config();
    c.env.eval_episodes = 2;
    c.sac.hidden = vec![16, 16];
    c.sac.batch_size = 32;
    c.model.hidden = 16;
    c.model.max_train_epochs = 3;
    c.mbpo.epoch_length = 40;
    c.mbpo.init_exploration_steps = 60;
    c.mbpo.rollout_every = 20;
    c.mbpo.rollout_batch_size = 50;
    c.mbpo.fixed_model_train_every = 40;
    c.mbpo.fixed.real_ratio = 0.5;
    c.mbpo.fixed.policy_updates = 1;
    c.mbpo.fixed.rollout_epoch_start = 1;
    c.mbpo.fixed.rollout_epoch_end = 4;
    c.mbpo.fixed.rollout_min = 1;
    c.mbpo.fixed.rollout_max = 4;
    c.hyper.value_loss_batch = 1000;
    c.hyper.policy_shift_window = 100;
    c
}
