//! The step-level MBPO API (Janner et al. 2019, algorithm 2) with the measurements AutoMBPO's
//! hyper-state reads (Lai et al. 2021, §4.2 and appendix: model loss, value loss, policy shift).
//!
//! An [`Agent`] owns everything of one MBPO instance — SAC, dynamics model, trainer, the real
//! buffer and the model pool, and its seeded RNG — and exposes each MBPO operation (act, store,
//! train the model, roll out, update the policy) so that a driver, or a hyper-controller
//! between steps, decides when each runs. Actions are in [-1, 1]^act_dim; the driver maps them
//! to the env's bounds.

use autombpo_proto::config::RunConfig;
use tch::{Device, Tensor};

use super::buffer::{sample_mixed, Layout, ReplayBuffer};
use super::compute::{Compute, Kernels};
use super::error::{Error, Result};
use super::model::TransitionModel;
use super::model_env::{self, RolloutStats};
use super::rng::Rng;
use super::sac::{Sac, SacStats};
use super::snapshot::{to_usize, AgentState};
use super::tensor::to_host;
use super::termination::Termination;
use super::trainer::{TrainStats, Trainer, TrainingData};

/// Rows per chunk of the value-loss and policy-shift evaluations (small enough for the
/// activations to stay in cache between layers: 20% faster than 8192 rows).
const EVAL_CHUNK: usize = 2048;

/// One MBPO instance.
#[derive(Debug)]
pub struct Agent {
    config: RunConfig,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    /// Adam's CPU pass mode and the SAC kernel, kept for the networks a restore makes.
    compute: Compute,
    seed: u64,
    rng: Rng,
    sac: Sac,
    model: TransitionModel,
    trainer: Trainer,
    termination: Termination,
    real: ReplayBuffer,
    pool: ReplayBuffer,
    last_training: Option<TrainStats>,
    model_trainings: u64,
    sac_updates: u64,
}

impl Agent {
    /// An agent for `env_name` with the settings of `config`: model rollouts end by
    /// `config.env.termination`, or `env_name`'s built-in rule, checked against `obs_dim`; applies `compute`'s thread count to the process. Seeds everything from `seed`.
    pub fn new(
        config: &RunConfig,
        obs_dim: usize,
        act_dim: usize,
        env_name: &str,
        compute: Compute,
        seed: u64,
    ) -> Result<Self> {
        if obs_dim == 0 || act_dim == 0 {
            return Err(Error::invalid("agent", "obs_dim and act_dim must be at least 1"));
        }
        let termination = Termination::new(&config.env.termination, env_name, obs_dim)?;
        compute.apply();
        let device = compute.device;
        let mut rng = Rng::new(seed);
        let (sac, model) = networks(config, obs_dim, act_dim, &mut rng, compute)?;
        let layout = Layout { obs_dim, act_dim };
        let real = ReplayBuffer::new(config.mbpo.real_buffer_capacity as usize, layout, true, device)?;
        // Sized for k = 1 until a rollout asks for another k.
        let pool = ReplayBuffer::new(pool_capacity(config, 1), layout, false, device)?;
        tracing::info!(env = env_name, obs_dim, act_dim, %compute, seed, "mbpo agent created");
        Ok(Agent {
            config: config.clone(),
            obs_dim,
            act_dim,
            device,
            compute,
            seed,
            rng,
            sac,
            model,
            trainer: Trainer::from_config(&config.model),
            termination,
            real,
            pool,
            last_training: None,
            model_trainings: 0,
            sac_updates: 0,
        })
    }

    pub fn config(&self) -> &RunConfig {
        &self.config
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }
    pub fn device(&self) -> Device {
        self.device
    }
    pub fn sac(&self) -> &Sac {
        &self.sac
    }
    pub fn model(&self) -> &TransitionModel {
        &self.model
    }
    pub fn real_buffer(&self) -> &ReplayBuffer {
        &self.real
    }
    pub fn model_pool(&self) -> &ReplayBuffer {
        &self.pool
    }
    /// Model trainings so far.
    pub fn model_trainings(&self) -> u64 {
        self.model_trainings
    }
    /// SAC updates so far.
    pub fn sac_updates(&self) -> u64 {
        self.sac_updates
    }
    /// Whether the model has been trained at least once (rollouts need it).
    pub fn model_trained(&self) -> bool {
        self.model_trainings > 0
    }
    /// The last model training's outcome.
    pub fn last_training(&self) -> Option<&TrainStats> {
        self.last_training.as_ref()
    }

    fn obs_tensor(&self, obs: &[f32], rows: usize) -> Result<Tensor> {
        Error::check_dim("observations", rows * self.obs_dim, obs.len())?;
        Error::check_finite("observation", obs)?;
        Ok(Tensor::from_slice(obs).view([rows as i64, self.obs_dim as i64]).to_device(self.device))
    }

    /// A uniform random action in [-1, 1]^act_dim (exploration) and the log-prob the authors'
    /// `UniformPolicy` records for it: log(1/2) whatever the action's dimension (the density
    /// would be −act_dim·log 2), so the policy-shift feature sees π_old = 0.5 on exploration data.
    pub fn random_action(&mut self) -> (Vec<f32>, f32) {
        let action = self.rng.uniform(self.act_dim, -1.0, 1.0);
        (action, -std::f32::consts::LN_2)
    }

    /// A stochastic policy action for `obs` and its log-density under the current policy.
    pub fn act(&mut self, obs: &[f32]) -> Result<(Vec<f32>, f32)> {
        let obs = self.obs_tensor(obs, 1)?;
        let (action, _) = self.sac.sample_actions(&obs, &mut self.rng);
        let logp = self.sac.log_prob(&obs, &action);
        Ok((to_host(&action)?, f32::try_from(logp.reshape([-1]).get(0))?))
    }

    /// Deterministic policy actions for `rows` observations (`rows × obs_dim` floats), flat.
    pub fn act_deterministic(&self, obs: &[f32], rows: usize) -> Result<Vec<f32>> {
        let obs = self.obs_tensor(obs, rows)?;
        Ok(to_host(&self.sac.mean_actions(&obs))?)
    }

    /// Stores a real transition with the collection-time log-density of its action.
    pub fn store(
        &mut self,
        obs: &[f32],
        act: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
        logp: f32,
    ) -> Result<()> {
        self.real.push(obs, act, reward, next_obs, terminated, Some(logp))
    }

    /// Everything of this instance a later step reads (see [`super::snapshot`]).
    pub fn snapshot(&self) -> Result<AgentState> {
        let mut s = AgentState::new();
        s.put_int("agent.obs_dim".into(), self.obs_dim as i64);
        s.put_int("agent.act_dim".into(), self.act_dim as i64);
        s.put_int("agent.seed".into(), self.seed as i64);
        s.put_int("agent.model_trainings".into(), self.model_trainings as i64);
        s.put_int("agent.sac_updates".into(), self.sac_updates as i64);
        s.put_words("agent.rng".into(), self.rng.state());
        if let Some(t) = &self.last_training {
            s.put_int("training.epochs".into(), t.epochs as i64);
            s.put_int("training.train_samples".into(), t.train_samples as i64);
            s.put_int("training.holdout_samples".into(), t.holdout_samples as i64);
            s.put_words("training.holdout_mse".into(), t.holdout_mse.iter().map(|x| x.to_bits()).collect());
            s.put_words("training.elites".into(), t.elites.iter().map(|&e| e as u64).collect());
            s.put_float("training.model_loss".into(), t.model_loss);
            s.put_float("training.train_loss".into(), t.train_loss);
            s.put_float("training.seconds".into(), t.seconds);
        }
        self.sac.save_state(&mut s)?;
        self.model.save_state(&mut s)?;
        self.real.save_state("real", &mut s)?;
        self.pool.save_state("pool", &mut s)?;
        Ok(s)
    }

    /// Continues from `state` (taken from an agent of the same env and config): networks,
    /// optimisers, buffers, counters and the random generator all become the snapshot's.
    /// On an error this agent is left as it was.
    pub fn restore(&mut self, state: &AgentState) -> Result<()> {
        Error::check_dim("snapshot obs_dim", self.obs_dim, to_usize("obs_dim", state.int("agent.obs_dim")?)?)?;
        Error::check_dim("snapshot act_dim", self.act_dim, to_usize("act_dim", state.int("agent.act_dim")?)?)?;
        let rng =
            Rng::from_state(state.words("agent.rng")?).ok_or_else(|| Error::invalid("snapshot", "bad rng state"))?;
        let last_training = if state.integers.contains_key("training.epochs") {
            Some(TrainStats {
                epochs: state.int("training.epochs")? as u32,
                train_samples: to_usize("train_samples", state.int("training.train_samples")?)?,
                holdout_samples: to_usize("holdout_samples", state.int("training.holdout_samples")?)?,
                holdout_mse: state.words("training.holdout_mse")?.iter().map(|&w| f64::from_bits(w)).collect(),
                elites: state.words("training.elites")?.iter().map(|&e| e as usize).collect(),
                model_loss: state.float("training.model_loss")?,
                train_loss: state.float("training.train_loss")?,
                seconds: state.float("training.seconds")?,
            })
        } else {
            None
        };
        let model_trainings = state.int("agent.model_trainings")?.max(0) as u64;
        let sac_updates = state.int("agent.sac_updates")?.max(0) as u64;
        let real = self.real.from_state("real", state)?;
        let pool = self.pool.from_state("pool", state)?;
        // Load into scratch copies first, so that a failing load leaves this agent untouched.
        let mut rng_for_copy = Rng::new(0);
        let (mut sac, mut model) = networks(&self.config, self.obs_dim, self.act_dim, &mut rng_for_copy, self.compute)?;
        sac.load_state(state)?;
        model.load_state(state)?;
        self.sac = sac;
        self.model = model;
        self.real = real;
        self.pool = pool;
        self.rng = rng;
        self.last_training = last_training;
        self.model_trainings = model_trainings;
        self.sac_updates = sac_updates;
        Ok(())
    }

    /// Trains the dynamics model on the whole real buffer (MBPO's trainer).
    pub fn train_model(&mut self) -> Result<&TrainStats> {
        let data = self.real.stored();
        let (obs, act, reward, next_obs) = (data.obs(), data.act(), data.reward(), data.next_obs());
        let input = TrainingData { obs: &obs, act: &act, reward: &reward, next_obs: &next_obs };
        let stats = self.trainer.train(&mut self.model, &input, &mut self.rng)?;
        self.model_trainings += 1;
        Ok(self.last_training.insert(stats))
    }

    /// One model rollout of `rollout_batch_size` start states, `k` steps each. The model pool
    /// first takes the size for `model_pool_epochs` epochs of rollouts at this k, keeping its
    /// newest samples (as MBPO); k is the driver's, held for an epoch.
    pub fn rollout(&mut self, k: u32) -> Result<RolloutStats> {
        if k == 0 {
            return Err(Error::invalid("rollout_length", "must be at least 1"));
        }
        if !self.model_trained() {
            return Err(Error::invalid("rollout", "the model has not been trained yet"));
        }
        let capacity = pool_capacity(&self.config, k);
        if capacity != self.pool.capacity() {
            self.pool = self.pool.resized(capacity)?;
            tracing::debug!(k, capacity, kept = self.pool.len(), "model pool resized");
        }
        let starts = self.real.sample(self.config.mbpo.rollout_batch_size as usize, &mut self.rng)?;
        model_env::rollout(&self.model, &self.sac, &self.termination, &starts.obs(), k, &mut self.rng, &mut self.pool)
    }

    /// One SAC update on a batch with a fraction `real_ratio` of real transitions.
    pub fn update_policy(&mut self, real_ratio: f32) -> Result<SacStats> {
        let batch =
            sample_mixed(&self.real, &self.pool, self.config.sac.batch_size as usize, real_ratio, &mut self.rng)?;
        let stats = self.sac.update(&batch, &mut self.rng)?;
        self.sac_updates += 1;
        Ok(stats)
    }

    /// Hyper-state model loss: the elites' mean holdout MSE at the last training.
    pub fn model_loss(&self) -> Option<f64> {
        self.last_training.as_ref().map(|t| t.model_loss)
    }

    /// Hyper-state value loss: the mean of the two SAC Q losses ([`Sac::q_loss_sum`], half the
    /// squared error as in the authors' code) on a `hyper.value_loss_batch` batch drawn at
    /// `real_ratio`, without updating (evaluated in chunks). Before the first rollout, as the
    /// authors' code, on one SAC batch of real transitions.
    pub fn value_loss(&mut self, real_ratio: f32) -> Result<f64> {
        let mut rng = std::mem::replace(&mut self.rng, Rng::new(0));
        let loss = self.value_loss_drawn(real_ratio, &mut rng);
        self.rng = rng;
        loss
    }

    /// [`Agent::value_loss`] drawn from its own random stream `stream`, leaving the run's
    /// untouched: plain MBPO measures it for `calibrate` without changing its course.
    pub fn value_loss_aside(&self, real_ratio: f32, stream: u64) -> Result<f64> {
        self.value_loss_drawn(real_ratio, &mut Rng::new(self.seed ^ stream.rotate_left(32)))
    }

    fn value_loss_drawn(&self, real_ratio: f32, rng: &mut Rng) -> Result<f64> {
        let n = if self.pool.is_empty() {
            self.config.sac.batch_size as usize
        } else {
            self.config.hyper.value_loss_batch as usize
        };
        let batch = sample_mixed(&self.real, &self.pool, n, real_ratio, rng)?;
        let mut sum = 0.0;
        let mut start = 0;
        while start < n {
            let len = EVAL_CHUNK.min(n - start);
            sum += self.sac.q_loss_sum(&batch.slice(start, len), rng)?;
            start += len;
        }
        Ok(sum / n as f64)
    }

    /// Hyper-state policy shift: `mean(min(|π_old(a|s) − π_new(a|s)|, clip))` over the newest
    /// `hyper.policy_shift_window` real transitions, π the probability density (exp of the
    /// log-density, as the authors' code), π_old the density stored when the action was taken.
    pub fn policy_shift(&mut self) -> Result<f64> {
        if self.real.is_empty() {
            return Err(Error::NotEnoughData { what: "policy shift", needed: 1, have: 0 });
        }
        let idx = self.real.recent_indices(self.config.hyper.policy_shift_window as usize);
        let rows = self.real.gather(&idx);
        let old = self.real.logp(&idx).ok_or_else(|| Error::invalid("real buffer", "has no logp column"))?;
        let clip = self.config.hyper.policy_shift_clip as f64;
        let n = rows.len();
        let mut sum = 0.0;
        let mut start = 0;
        while start < n {
            let len = EVAL_CHUNK.min(n - start);
            let part = rows.slice(start, len);
            let new = self.sac.log_prob(&part.obs(), &part.act());
            let old = old.narrow(0, start as i64, len as i64);
            let gap = (old.exp() - new.exp()).abs().clamp_max(clip);
            sum += f64::try_from(gap.sum(tch::Kind::Double))?;
            start += len;
        }
        Ok(sum / n as f64)
    }
}

impl Agent {
    /// ‖ŝ′ − s′‖ of the elites' mean prediction on the `n` most recent real
    /// transitions (Lai et al. 2021, Appendix B); empty before the first training.
    pub fn model_errors(&self, n: usize) -> Result<Vec<f32>> {
        let elites = self.model.elites();
        if !self.model_trained() || self.real.is_empty() || elites.is_empty() || n == 0 {
            return Ok(Vec::new());
        }
        let rows = self.real.gather(&self.real.recent_indices(n));
        let (obs, act, next_obs) = (rows.obs(), rows.act(), rows.next_obs());
        let zeros = tch::Tensor::zeros([rows.len() as i64, self.obs_dim as i64 + 1], (tch::Kind::Float, self.device));
        let mut sum = obs.zeros_like();
        for &member in elites {
            let (predicted, _) = self.model.sample_member(member, &obs, &act, &zeros)?;
            sum += predicted;
        }
        let mean = sum / elites.len() as f64;
        let errors = (mean - next_obs).square().sum_dim_intlist(1, false, tch::Kind::Float).sqrt();
        Ok(Vec::<f32>::try_from(errors.to_device(Device::Cpu))?)
    }
}

/// Model pool capacity at rollout length `k`: start states × k × rollouts per epoch × epochs kept.
pub fn pool_capacity(config: &RunConfig, k: u32) -> usize {
    let m = &config.mbpo;
    let per_epoch = m.epoch_length.div_ceil(m.rollout_every.max(1)) as usize;
    m.rollout_batch_size as usize * k as usize * per_epoch * m.model_pool_epochs as usize
}

/// Fresh SAC networks and dynamics model for `config` on `compute`'s device, their optimisers in
/// its subnormal mode (see `params::Adam`), SAC with its kernel.
fn networks(
    config: &RunConfig,
    obs_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
    compute: Compute,
) -> Result<(Sac, TransitionModel)> {
    let mut sac = Sac::new(&config.sac, obs_dim, act_dim, rng, compute.device)?;
    let mut model = TransitionModel::new(obs_dim, act_dim, &config.model, rng, compute.device)?;
    sac.set_flush_subnormals(compute.flush_subnormals);
    sac.set_kernel(compute.kernels.sac())?;
    model.ensemble_mut().set_flush_subnormals(compute.flush_subnormals);
    model.ensemble_mut().set_own_products(compute.kernels == Kernels::Own);
    Ok((sac, model))
}
