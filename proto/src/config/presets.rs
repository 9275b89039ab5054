//! The named presets, one per published setting plus `smoke` and `study-pendulum`.

use super::{ControllerInit, Knob, RunConfig};
use crate::error::{ConfigError, Result};

/// Names accepted by [`RunConfig::preset`].
pub const PRESETS: &[&str] = &[
    "paper-hopper",
    "paper-ant",
    "paper-humanoid",
    "paper-hopperbullet",
    "paper-walker2dbullet",
    "paper-halfcheetahbullet",
    "smoke",
    "study-pendulum",
];

impl RunConfig {
    /// The named preset (docs/ARCHITECTURE.md §4–7), or [`ConfigError::UnknownPreset`].
    pub fn preset(name: &str) -> Result<Self> {
        let mut c = RunConfig { preset: name.to_string(), ..RunConfig::default() };
        match name {
            "paper-hopper" => {}
            "paper-ant" => {
                c.env.name = "Ant".into();
                c.sac.target_entropy = -4.0;
                c.mbpo.fixed.rollout_epoch_end = 100;
                c.mbpo.fixed.rollout_max = 25;
                c.hyper.rollout_max = 25;
                c.hyper.model_loss_range = [0.0, 1.0];
                c.hyper.value_loss_range = [0.0, 20.0];
                c.hyper.policy_shift_range = [0.0, 80.0];
                c.mbpo.eval_epochs = 145;
                c.learner.init = ControllerInit::GlorotUniform;
            }
            "paper-humanoid" => {
                c.env.name = "Humanoid".into();
                c.sac.target_entropy = -2.0;
                c.model.hidden = 400;
                c.mbpo.rollout_every = 250;
                c.mbpo.rollout_batch_size = 25_000;
                c.mbpo.model_pool_epochs = 5;
                c.mbpo.n_epochs = 100;
                c.mbpo.eval_epochs = 295;
                // MBPO's Humanoid config trains the model every 1000 steps.
                c.mbpo.fixed_model_train_every = 1000;
                c.mbpo.fixed.rollout_epoch_end = 300;
                c.mbpo.fixed.rollout_max = 25;
                c.hyper.hyper_step = 500;
                c.hyper.rollout_max = 25;
                c.hyper.model_loss_range = [0.0, 1.0];
                c.hyper.value_loss_range = [0.0, 100.0];
                c.hyper.policy_shift_range = [0.0, 10.0];
                c.learner.total_episodes = 200;
            }
            "paper-hopperbullet" => {
                pybullet(&mut c, "HopperBullet", -1.0, [0.0, 0.03], [0.0, 50.0], [0.0, 10.0]);
                c.mbpo.n_epochs = 30;
                c.learner.total_episodes = 200;
            }
            "paper-walker2dbullet" => {
                pybullet(&mut c, "Walker2dBullet", -3.0, [0.0, 0.03], [0.0, 100.0], [0.0, 50.0]);
                c.mbpo.n_epochs = 50;
                c.learner.total_episodes = 200;
            }
            "paper-halfcheetahbullet" => {
                pybullet(&mut c, "HalfCheetahBullet", -3.0, [0.0, 0.06], [0.0, 100.0], [0.0, 50.0]);
                c.mbpo.n_epochs = 20;
                c.mbpo.eval_epochs = 45;
                c.learner.total_episodes = 100;
            }
            "smoke" => smoke(&mut c),
            "study-pendulum" => study_pendulum(&mut c),
            other => return Err(ConfigError::UnknownPreset { name: other.to_string(), known: PRESETS.join(", ") }),
        }
        // Every preset: PBT searches exactly the ranges the hyper-controller can reach.
        c.pbt.rollout_range = [1, c.hyper.rollout_max];
        c.pbt.policy_updates_range = [c.hyper.policy_updates_min, c.hyper.policy_updates_max];
        Ok(c)
    }
}

fn pybullet(c: &mut RunConfig, env: &str, entropy: f32, model: [f32; 2], value: [f32; 2], shift: [f32; 2]) {
    c.env.name = env.into();
    c.sac.target_entropy = entropy;
    c.hyper.controllers = vec![vec![Knob::Model, Knob::Policy, Knob::Ratio]];
    c.hyper.model_loss_range = model;
    c.hyper.value_loss_range = value;
    c.hyper.policy_shift_range = shift;
    // The PyBullet runs keep k = 1 and use no ε-greedy exploration.
    c.hyper.rollout_max = 1;
    c.mbpo.fixed.rollout_max = 1;
    c.learner.epsilon_stages = 0;
    c.learner.init = ControllerInit::GlorotUniform;
}

/// The compute-scaled study problem: AutoMBPO's algorithm, hyper-MDP and PPO as the PyBullet
/// presets run them (one `[model, policy, ratio]` controller, no ε-greedy, Glorot
/// initialisation, k = 1), on gymnasium's Pendulum-v1 (200-step episodes). What sizes the
/// problem is scaled to a 200-step epoch, a fifth of the paper's: exploration (5 epochs), τ and
/// the rollout cadence (8 a epoch), plain MBPO's model-training interval (4 a epoch), the
/// rollout batch, the policy-shift window (5 epochs); the networks are narrower, the runs
/// shorter, the hyper-episodes fewer. Six epochs: plain MBPO reaches Pendulum's ceiling
/// (about −150) near 2400 real steps, so a run of 2200 ends while the schedule still decides
/// its return. Feature ranges are Pendulum's (the model loss as measured in such a run).
///
/// G starts at its maximum, 20 (MBPO's value), not the authors' 10: their walk of ±1 a
/// hyper-step from 10 takes 1 % of a paper run's ~800 hyper-steps but a fifth of a study run's
/// 48, and the first study run (docs/study/README.md) lost its return there. The paper's own
/// ablation varies these starting values. Stages of 20 hyper-episodes, as a run's final return
/// is bimodal and a stage mean of 10 could not tell stages apart.
fn study_pendulum(c: &mut RunConfig) {
    pybullet(c, "Pendulum-v1", -1.0, [0.0, 0.2], [0.0, 100.0], [0.0, 10.0]);
    c.hyper.return_range = [-1600.0, 0.0];
    c.sac.hidden = vec![64, 64];
    c.model.hidden = 64;
    c.mbpo.epoch_length = 200;
    c.mbpo.n_epochs = 6;
    c.mbpo.eval_epochs = 6;
    c.mbpo.init_exploration_steps = 1000;
    c.mbpo.real_buffer_capacity = 20_000;
    c.mbpo.rollout_every = 25;
    c.mbpo.rollout_batch_size = 10_000;
    c.mbpo.fixed_model_train_every = 50;
    c.hyper.hyper_step = 25;
    c.hyper.policy_shift_window = 1000;
    c.hyper.initial_policy_updates = 20;
    c.learner.total_episodes = 100;
    c.learner.episodes_per_stage = 20;
    c.learner.baseline_runs = 5;
    c.pbt.model_train_every = vec![25, 50, 100, 200];
}

/// A run of the whole pipeline in minutes on 2 cores.
fn smoke(c: &mut RunConfig) {
    c.env.name = "InvertedPendulum-v5".into();
    c.env.eval_episodes = 2;
    c.sac.hidden = vec![64, 64];
    c.sac.batch_size = 64;
    c.sac.target_entropy = -1.0;
    c.model.ensemble_size = 3;
    c.model.elites = 2;
    c.model.hidden = 32;
    c.model.hidden_layers = 2;
    c.model.weight_decay = vec![2.5e-5, 5e-5, 1e-4];
    c.model.batch_size = 64;
    c.model.max_train_epochs = 5;
    c.mbpo.epoch_length = 200;
    c.mbpo.n_epochs = 2;
    c.mbpo.eval_epochs = 3;
    c.mbpo.init_exploration_steps = 200;
    c.mbpo.real_buffer_capacity = 10_000;
    c.mbpo.rollout_every = 50;
    c.mbpo.rollout_batch_size = 256;
    c.mbpo.fixed_model_train_every = 100;
    c.mbpo.fixed.real_ratio = 0.5;
    c.mbpo.fixed.policy_updates = 2;
    c.mbpo.fixed.rollout_epoch_start = 0;
    c.mbpo.fixed.rollout_epoch_end = 2;
    c.mbpo.fixed.rollout_min = 1;
    c.mbpo.fixed.rollout_max = 3;
    c.hyper.hyper_step = 50;
    c.hyper.rollout_max = 3;
    c.hyper.initial_real_ratio = 0.5;
    c.hyper.initial_policy_updates = 2;
    c.hyper.policy_updates_max = 4;
    c.hyper.value_loss_batch = 1000;
    c.hyper.policy_shift_window = 200;
    c.hyper.return_range = [0.0, 1000.0];
    c.hyper.model_loss_range = [0.0, 0.1];
    c.learner.hidden = 32;
    c.learner.episodes_per_stage = 2;
    c.learner.total_episodes = 4;
    c.learner.minibatch_size = 8;
    c.learner.updates_per_episode = 5;
    c.learner.epsilon_stages = 2;
    c.learner.baseline_runs = 1;
    c.pbt.population = 3;
    c.pbt.truncation = 0.34;
    c.pbt.resample_probability = 0.0;
    c.pbt.model_train_every = vec![50, 100];
    c.pbt.checkpoint_every = 0;
    c.pbt.chunk_bytes = 64 << 10;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_valid() {
        for name in PRESETS {
            RunConfig::preset(name).unwrap().validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn paper_numbers_are_exact() {
        let hopper = RunConfig::preset("paper-hopper").unwrap();
        assert_eq!(hopper.model.ensemble_size, 7);
        assert_eq!(hopper.model.elites, 5);
        assert_eq!(hopper.model.hidden, 200);
        assert_eq!(hopper.model.weight_decay, vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]);
        assert_eq!(hopper.hyper.hyper_step, 125);
        assert_eq!(hopper.hyper.controllers, vec![vec![Knob::Model, Knob::Ratio]]);
        assert_eq!((hopper.learner.init, hopper.learner.init_std), (ControllerInit::Normal, 0.04));
        assert_eq!((hopper.mbpo.fixed.policy_updates, hopper.mbpo.eval_epochs), (20, 95));
        assert_eq!(RunConfig::preset("paper-ant").unwrap().learner.init, ControllerInit::GlorotUniform);
        assert_eq!(hopper.mbpo.fixed.rollout_length(20), 1);
        assert_eq!(hopper.mbpo.fixed.rollout_length(150), 15);
        assert_eq!(hopper.mbpo.fixed.rollout_length(85), 8);
        let humanoid = RunConfig::preset("paper-humanoid").unwrap();
        assert_eq!((humanoid.hyper.hyper_step, humanoid.model.hidden, humanoid.mbpo.model_pool_epochs), (500, 400, 5));
        assert_eq!((humanoid.mbpo.rollout_every, humanoid.mbpo.rollout_batch_size), (250, 25_000));
        assert_eq!(humanoid.mbpo.fixed_model_train_every, 1000);
        let cheetah = RunConfig::preset("paper-halfcheetahbullet").unwrap();
        assert_eq!(cheetah.hyper.controllers, vec![vec![Knob::Model, Knob::Policy, Knob::Ratio]]);
        assert_eq!((cheetah.mbpo.fixed.policy_updates, cheetah.learner.epsilon_stages), (20, 0));
        assert_eq!(cheetah.learner.init, ControllerInit::GlorotUniform);
        assert_eq!(cheetah.hyper.model_loss_range, [0.0, 0.06]);
    }
}
