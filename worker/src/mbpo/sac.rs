//! Soft Actor-Critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications",
//! §5 and algorithm 1), with the networks of pranz24's PyTorch SAC that MBPO implementations
//! use: a tanh-squashed Gaussian policy (log-std clamped to [-20, 2]), twin Q networks with
//! target copies updated by Polyak averaging, automatic entropy tuning towards a target
//! entropy, one Adam per network. One step is the authors' (MBPO's TensorFlow SAC, whose
//! critic, actor and temperature train ops run in one session call): all three gradients come
//! from the parameters before the step, so the actor's loss reads the critic before its update
//! (pranz24 and mbrl-lib update the critic first and score the actor against the new one);
//! then the three Adam steps, then the targets. The critic bootstraps through truncation, not
//! through termination: a stored transition's `done` is its `terminated` flag only.
//!
//! The twin critics are one stacked network (`[2, in, out]` weights, batched matmuls); the
//! actor's loss reads the critic through detached weights, so its backward pass computes no
//! critic weight gradients.
//!
//! [`SacKernel`] chooses how an update computes: through libtorch's autograd (the default, whose
//! bits the committed study results hold) or by the fused kernel of [`super::sac_fused`] (the
//! same update by hand-written passes into buffers kept between updates; equal to 1e-5, not bit
//! for bit).

use autombpo_proto::config::SacConfig;
use tch::{Device, Tensor};

use super::buffer::Batch;
use super::error::{Error, Result};
use super::params::{mlp_forward, Adam, FlatParams, Init};
use super::rng::Rng;
use super::sac_fused::{Fused, Shapes};
use super::snapshot::AgentState;
use super::tensor::KIND;

const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;
/// Actions are clamped this far inside (-1, 1) before `atanh` when scoring stored actions.
const ACTION_EDGE: f64 = 1e-6;
/// A Q loss is this times the mean squared error to the soft Bellman target, as the authors'
/// `tf.losses.mean_squared_error(..., weights=0.5)`: the scale the value-loss feature of the
/// hyper-state and its per-env range assume. (Adam makes the training step nearly blind to it.)
const Q_LOSS_WEIGHT: f64 = 0.5;
const HALF_LOG_TAU: f64 = 0.918_938_533_204_672_7; // ½·ln(2π)

/// Losses and temperature of one SAC update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SacStats {
    /// Mean of the two Q losses (each half the MSE to the soft Bellman target, [`Q_LOSS_WEIGHT`]).
    pub q_loss: f64,
    pub policy_loss: f64,
    pub alpha_loss: f64,
    /// Temperature after the update.
    pub alpha: f64,
    /// −mean log π(a|s) of the batch's fresh actions.
    pub entropy: f64,
}

/// How [`Sac::update`] computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SacKernel {
    /// libtorch ops and autograd: the faithful path, whose bits the committed results hold.
    #[default]
    Autograd,
    /// Hand-written forward and backward passes into buffers kept between updates (CPU only):
    /// the same update to 1e-5, without the per-op cost that dominates at small shapes.
    Fused,
}

/// SAC agent state: networks, targets, temperature, optimisers.
#[derive(Debug)]
pub struct Sac {
    policy: FlatParams,
    critic: FlatParams,
    target: Tensor,
    log_alpha: Tensor,
    policy_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    gamma: f64,
    tau: f64,
    target_entropy: f64,
    obs_dim: usize,
    act_dim: usize,
    hidden: Vec<usize>,
    kernel: SacKernel,
    /// The fused kernel's buffers (made at its first update). They hold views of the
    /// parameter tensors, which are therefore only ever updated in place.
    fused: Option<Box<Fused>>,
}

fn relu(x: &Tensor) -> Tensor {
    x.relu()
}

/// `log(1 − tanh(x)²)`, computed stably as `2·(ln 2 − x − softplus(−2x))`.
fn log_tanh_jacobian(x: &Tensor) -> Tensor {
    ((-x * 2.0).softplus() + x - std::f64::consts::LN_2) * -2.0
}

impl Sac {
    /// Fresh networks (Xavier-uniform weights, zero biases), targets equal to the critics.
    pub fn new(config: &SacConfig, obs_dim: usize, act_dim: usize, rng: &mut Rng, device: Device) -> Result<Self> {
        if obs_dim == 0 || act_dim == 0 || config.hidden.is_empty() || config.hidden.contains(&0) {
            return Err(Error::invalid("sac", "needs obs_dim, act_dim >= 1 and non-empty hidden sizes >= 1"));
        }
        let hidden: Vec<i64> = config.hidden.iter().map(|&h| h as i64).collect();
        let widths = |input: usize, output: usize| {
            let mut w = vec![input as i64];
            w.extend(&hidden);
            w.push(output as i64);
            w
        };
        let policy = FlatParams::mlp(&[], &widths(obs_dim, 2 * act_dim), Init::XavierUniform, rng, device);
        let critic = FlatParams::mlp(&[2], &widths(obs_dim + act_dim, 1), Init::XavierUniform, rng, device);
        let target = critic.flat().detach().copy();
        let log_alpha = Tensor::from_slice(&[(config.init_alpha as f64).ln() as f32]).to_device(device);
        Ok(Sac {
            policy_opt: Adam::new(&[policy.flat()], config.lr, &[]),
            critic_opt: Adam::new(&[critic.flat()], config.lr, &[]),
            alpha_opt: Adam::new(&[&log_alpha], config.lr, &[]),
            policy,
            critic,
            target,
            log_alpha,
            gamma: config.gamma as f64,
            tau: config.tau as f64,
            target_entropy: config.target_entropy as f64,
            obs_dim,
            act_dim,
            hidden: config.hidden.iter().map(|&h| h as usize).collect(),
            kernel: SacKernel::Autograd,
            fused: None,
        })
    }

    /// Chooses how updates compute; the fused kernel runs on the CPU only.
    pub fn set_kernel(&mut self, kernel: SacKernel) -> Result<()> {
        if kernel == SacKernel::Fused && self.device() != Device::Cpu {
            return Err(Error::invalid("sac kernel", "the fused kernel runs on the CPU only"));
        }
        self.kernel = kernel;
        Ok(())
    }

    pub fn kernel(&self) -> SacKernel {
        self.kernel
    }

    /// Whether the optimisers' CPU pass treats subnormal numbers as zero (see `params::Adam`).
    pub fn set_flush_subnormals(&mut self, on: bool) {
        for opt in [&mut self.policy_opt, &mut self.critic_opt, &mut self.alpha_opt] {
            opt.set_flush_subnormals(on);
        }
    }

    /// Networks, target, temperature and optimiser moments into `state` (prefix `sac.`).
    pub fn save_state(&self, state: &mut AgentState) -> Result<()> {
        self.policy.save_state("sac.policy", state)?;
        self.critic.save_state("sac.critic", state)?;
        state.put_tensor("sac.target".into(), &self.target)?;
        state.put_tensor("sac.log_alpha".into(), &self.log_alpha)?;
        self.policy_opt.save_state("sac.policy_opt", state)?;
        self.critic_opt.save_state("sac.critic_opt", state)?;
        self.alpha_opt.save_state("sac.alpha_opt", state)
    }

    /// The inverse of [`Sac::save_state`]; shapes must match this agent's.
    pub fn load_state(&mut self, state: &AgentState) -> Result<()> {
        self.policy.load_state("sac.policy", state)?;
        self.critic.load_state("sac.critic", state)?;
        state.copy_into("sac.target", &self.target)?;
        state.copy_into("sac.log_alpha", &self.log_alpha)?;
        self.policy_opt.load_state("sac.policy_opt", state)?;
        self.critic_opt.load_state("sac.critic_opt", state)?;
        self.alpha_opt.load_state("sac.alpha_opt", state)
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn device(&self) -> Device {
        self.log_alpha.device()
    }

    /// Current temperature α.
    pub fn alpha(&self) -> f64 {
        f64::try_from(self.log_alpha.exp()).unwrap_or(f64::NAN)
    }

    /// Policy mean and clamped log-std `[N, act]` for `obs [N, obs]`.
    fn distribution(&self, views: &[Tensor], obs: &Tensor) -> (Tensor, Tensor) {
        let out = mlp_forward(views, obs, relu);
        let a = self.act_dim as i64;
        (out.narrow(1, 0, a), out.narrow(1, a, a).clamp(LOG_STD_MIN, LOG_STD_MAX))
    }

    /// Reparameterised squashed sample `tanh(μ + σ·noise)` and its log-probability `[N, 1]`.
    fn squashed_sample(mean: &Tensor, log_std: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let x = mean + log_std.exp() * noise;
        let gauss = (noise.square() * -0.5 - log_std - HALF_LOG_TAU).sum_dim_intlist(1, true, KIND);
        let logp = gauss - log_tanh_jacobian(&x).sum_dim_intlist(1, true, KIND);
        (x.tanh(), logp)
    }

    /// Both critics' values `[2, B, 1]` at `obs_act [B, obs+act]` with critic weights `views`.
    fn q_values(views: &[Tensor], obs_act: &Tensor) -> Tensor {
        let size = obs_act.size();
        mlp_forward(views, &obs_act.unsqueeze(0).expand([2, size[0], size[1]], false), relu)
    }

    /// Stochastic actions in [-1, 1] and their log-probabilities for `obs [N, obs]`.
    pub fn sample_actions(&self, obs: &Tensor, rng: &mut Rng) -> (Tensor, Tensor) {
        let noise = rng.normal_tensor(&[obs.size()[0], self.act_dim as i64], obs.device());
        tch::no_grad(|| {
            let (mean, log_std) = self.distribution(&self.policy.views(), obs);
            Self::squashed_sample(&mean, &log_std, &noise)
        })
    }

    /// Deterministic (evaluation) actions `tanh(μ)` for `obs [N, obs]`.
    pub fn mean_actions(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.distribution(&self.policy.views(), obs).0.tanh())
    }

    /// Log-density `[N, 1]` of actions `act` (in (-1, 1)) under the current policy at `obs`.
    pub fn log_prob(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let (mean, log_std) = self.distribution(&self.policy.views(), obs);
            let x = act.clamp(-1.0 + ACTION_EDGE, 1.0 - ACTION_EDGE).atanh();
            let z = (&x - mean) * (-&log_std).exp();
            let gauss = (z.square() * -0.5 - log_std - HALF_LOG_TAU).sum_dim_intlist(1, true, KIND);
            gauss - log_tanh_jacobian(&x).sum_dim_intlist(1, true, KIND)
        })
    }

    /// Soft Bellman targets `[B, 1]`: `r + (1 − terminated)·γ·(min Q̄(s', a') − α·log π(a'|s'))`.
    fn bellman_target(&self, batch: &Batch, noise_next: &Tensor, alpha: f64) -> Tensor {
        tch::no_grad(|| {
            let next_obs = batch.next_obs();
            let (mean, log_std) = self.distribution(&self.policy.views(), &next_obs);
            let (next_act, next_logp) = Self::squashed_sample(&mean, &log_std, noise_next);
            let q = Self::q_values(&self.critic.views_of(&self.target), &Tensor::cat(&[&next_obs, &next_act], 1));
            let soft = q.amin(0, false) - next_logp * alpha;
            batch.reward() + (1.0 - batch.done()) * soft * self.gamma
        })
    }

    /// Per-row Q losses `[2, B, 1]` of both critics: [`Q_LOSS_WEIGHT`] times the squared error
    /// against the soft Bellman target.
    fn q_loss_terms(&self, batch: &Batch, noise_next: &Tensor, alpha: f64) -> Tensor {
        let target = self.bellman_target(batch, noise_next, alpha);
        (Self::q_values(&self.critic.views(), &batch.obs_act()) - target).square() * Q_LOSS_WEIGHT
    }

    /// The two Q losses `[2]` and the critic gradient of their sum.
    fn critic_grad(&self, batch: &Batch, noise_next: &Tensor, alpha: f64) -> Result<(Tensor, Tensor)> {
        let losses = self.q_loss_terms(batch, noise_next, alpha).mean_dim([1i64, 2].as_slice(), false, KIND);
        let grad = Tensor::f_run_backward(&[losses.sum(KIND)], &[self.critic.flat()], false, false)?;
        Ok((losses.detach(), grad.into_iter().next().unwrap_or_default()))
    }

    fn apply_critic(&mut self, grad: Tensor) {
        let mut flat = self.critic.flat().shallow_clone();
        self.critic_opt.step(&mut [&mut flat], &mut [grad]);
    }

    /// The policy loss against the current critic, the batch's fresh log-probabilities `[B, 1]`
    /// and the policy gradient.
    fn actor_grad(&self, obs: &Tensor, noise: &Tensor, alpha: f64) -> Result<(Tensor, Tensor, Tensor)> {
        let (mean, log_std) = self.distribution(&self.policy.views(), obs);
        let (act, logp) = Self::squashed_sample(&mean, &log_std, noise);
        let critic = self.critic.views_of(&self.critic.flat().detach());
        let q = Self::q_values(&critic, &Tensor::cat(&[obs, &act], 1)).amin(0, false);
        let loss = (&logp * alpha - q).mean(KIND);
        let grad = Tensor::f_run_backward(&[&loss], &[self.policy.flat()], false, false)?;
        Ok((loss.detach(), logp.detach(), grad.into_iter().next().unwrap_or_default()))
    }

    fn apply_actor(&mut self, grad: Tensor) {
        let mut flat = self.policy.flat().shallow_clone();
        self.policy_opt.step(&mut [&mut flat], &mut [grad]);
    }

    /// Temperature step on `−log α·(log π + target entropy)`: returns the loss and its gradient.
    fn alpha_step(&mut self, logp: &Tensor) -> (Tensor, Tensor) {
        let shifted = logp.mean(KIND) + self.target_entropy;
        let loss = -(&self.log_alpha * &shifted);
        let grad = -shifted.view([1]);
        let mut log_alpha = self.log_alpha.shallow_clone();
        // Adam uses its gradient as scratch space; the caller gets an untouched copy.
        self.alpha_opt.step(&mut [&mut log_alpha], &mut [grad.copy()]);
        (loss, grad)
    }

    fn soft_update(&mut self) {
        let _ = tch::no_grad(|| self.target.lerp_(self.critic.flat(), self.tau));
    }

    /// One SAC update on `batch`.
    pub fn update(&mut self, batch: &Batch, rng: &mut Rng) -> Result<SacStats> {
        let shape = [batch.len() as i64, self.act_dim as i64];
        let noise_next = rng.normal_tensor(&shape, self.device());
        let noise = rng.normal_tensor(&shape, self.device());
        match self.kernel {
            SacKernel::Autograd => self.update_with_noise(batch, &noise_next, &noise),
            SacKernel::Fused => self.update_fused(batch, &noise_next, &noise),
        }
    }

    /// [`Sac::update_with_noise`] by the fused kernel: the same gradients from the parameters
    /// before the step, then the same three Adam steps and the soft update.
    fn update_fused(&mut self, batch: &Batch, noise_next: &Tensor, noise: &Tensor) -> Result<SacStats> {
        Error::check_dim("batch obs", self.obs_dim, batch.obs().size()[1] as usize)?;
        let alpha = self.alpha();
        if self.fused.as_ref().is_none_or(|f| f.batch() != batch.len()) {
            let shapes = Shapes {
                obs: self.obs_dim,
                act: self.act_dim,
                hidden: self.hidden.clone(),
                batch: batch.len(),
                gamma: self.gamma as f32,
                q_loss_weight: Q_LOSS_WEIGHT as f32,
            };
            self.fused = Some(Box::new(Fused::new(shapes, self.policy.flat(), self.critic.flat(), &self.target)?));
        }
        let fused = self.fused.as_mut().expect("made above");
        let losses =
            fused.step(&batch.rows().contiguous(), &noise_next.contiguous(), &noise.contiguous(), alpha as f32)?;
        let mut critic = self.critic.flat().shallow_clone();
        self.critic_opt.step(&mut [&mut critic], &mut [fused.critic_grad.shallow_clone()]);
        let mut policy = self.policy.flat().shallow_clone();
        self.policy_opt.step(&mut [&mut policy], &mut [fused.policy_grad.shallow_clone()]);
        let (alpha_loss, _) = self.alpha_step(&Tensor::from_slice(&[losses.logp_mean]));
        self.soft_update();
        Ok(SacStats {
            q_loss: (losses.q_losses[0] + losses.q_losses[1]) / 2.0,
            policy_loss: losses.policy_loss,
            alpha_loss: f64::try_from(&alpha_loss)?,
            alpha: self.alpha(),
            entropy: -f64::from(losses.logp_mean),
        })
    }

    fn update_with_noise(&mut self, batch: &Batch, noise_next: &Tensor, noise: &Tensor) -> Result<SacStats> {
        Error::check_dim("batch obs", self.obs_dim, batch.obs().size()[1] as usize)?;
        let alpha = self.alpha();
        let (q_losses, critic_grad) = self.critic_grad(batch, noise_next, alpha)?;
        let (policy_loss, logp, policy_grad) = self.actor_grad(&batch.obs(), noise, alpha)?;
        self.apply_critic(critic_grad);
        self.apply_actor(policy_grad);
        let (alpha_loss, _) = self.alpha_step(&logp);
        self.soft_update();
        Ok(SacStats {
            q_loss: f64::try_from(q_losses.mean(KIND))?,
            policy_loss: f64::try_from(&policy_loss)?,
            alpha_loss: f64::try_from(&alpha_loss)?,
            alpha: self.alpha(),
            entropy: -f64::try_from(logp.mean(KIND))?,
        })
    }

    /// Sum over the batch of the two critics' mean Q loss (no update), for the value-loss
    /// feature; divide by the batch size for the mean of the two Q losses.
    pub fn q_loss_sum(&self, batch: &Batch, rng: &mut Rng) -> Result<f64> {
        let noise_next = rng.normal_tensor(&[batch.len() as i64, self.act_dim as i64], self.device());
        self.q_loss_sum_with_noise(batch, &noise_next)
    }

    fn q_loss_sum_with_noise(&self, batch: &Batch, noise_next: &Tensor) -> Result<f64> {
        let alpha = self.alpha();
        let sum = tch::no_grad(|| self.q_loss_terms(batch, noise_next, alpha).sum(tch::Kind::Double) / 2.0);
        Ok(f64::try_from(sum)?)
    }
}

#[cfg(test)]
mod tests;
