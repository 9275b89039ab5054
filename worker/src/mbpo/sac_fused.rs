//! The fused SAC update kernel ([`super::sac::SacKernel::Fused`]): the same update as the
//! autograd path, with the forward and backward passes written out by hand into buffers
//! allocated once (as the ensemble's training step). At the study's shapes (64×64) the
//! autograd path spends two thirds of an update in per-op fixed cost (BENCHMARKS.md, "Where a
//! SAC update's time goes"); here libtorch runs only the GEMMs, into preallocated outputs
//! through views made once, and every elementwise step is one Rust pass over its rows.
//!
//! The policy runs once over `2B` rows (`s′` for the Bellman target, then `s` for the actor
//! loss), and the twin critic once over `2B` rows (`(s, a)` for the Q losses, then `(s, ã)` for
//! the actor loss, whose gradient reaches only the actions): the critic's weight gradients read
//! the first half's rows, the actor's gradient the second half's.

use tch::{Device, Tensor};

use super::error::{Error, Result};
use super::gemm::{gemm, transpose_into, Strided};
use super::tensor::KIND;

const LOG_STD_MIN: f32 = -20.0;
const LOG_STD_MAX: f32 = 2.0;
const HALF_LOG_TAU: f32 = 0.918_938_5; // ½·ln(2π)

/// The network shapes and constants one fused step needs.
#[derive(Debug, Clone)]
pub(super) struct Shapes {
    pub obs: usize,
    pub act: usize,
    pub hidden: Vec<usize>,
    pub batch: usize,
    pub gamma: f32,
    pub q_loss_weight: f32,
}

/// Offsets of one MLP's layers in its flat parameters (per member): `W0 (in×out), b0, W1, ..`.
#[derive(Debug, Clone)]
struct Layout {
    widths: Vec<usize>,
    w_off: Vec<usize>,
    b_off: Vec<usize>,
    total: usize,
}

impl Layout {
    fn new(widths: Vec<usize>) -> Self {
        let (mut w_off, mut b_off, mut at) = (Vec::new(), Vec::new(), 0);
        for pair in widths.windows(2) {
            w_off.push(at);
            at += pair[0] * pair[1];
            b_off.push(at);
            at += pair[1];
        }
        Layout { widths, w_off, b_off, total: at }
    }

    fn layers(&self) -> usize {
        self.widths.len() - 1
    }

    /// Layer `l`'s `(in, out)`.
    fn dims(&self, l: usize) -> (usize, usize) {
        (self.widths[l], self.widths[l + 1])
    }

    /// Layer `l`'s weights `[in, out]` and bias in one member's parameters `flat`.
    fn layer<'a>(&self, flat: &'a [f32], l: usize) -> (&'a [f32], &'a [f32]) {
        let (i, o) = self.dims(l);
        (&flat[self.w_off[l]..self.w_off[l] + i * o], &flat[self.b_off[l]..self.b_off[l] + o])
    }

    /// Per layer a buffer of `rows` rows of its output.
    fn outputs(&self, rows: usize) -> Vec<Vec<f32>> {
        (0..self.layers()).map(|l| vec![0.0; rows * self.widths[l + 1]]).collect()
    }

    /// Per layer a buffer for the transposes of `members` members' weights.
    fn transposes(&self, members: usize) -> Vec<Vec<f32>> {
        (0..self.layers()).map(|l| vec![0.0; members * self.widths[l] * self.widths[l + 1]]).collect()
    }
}

/// The losses of one fused step (its gradients are in [`Fused::policy_grad`] and
/// [`Fused::critic_grad`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct FusedLosses {
    pub q_losses: [f64; 2],
    pub policy_loss: f64,
    /// Mean log π(ã|s) of the actor rows.
    pub logp_mean: f32,
}

/// Buffers of the fused step for one batch size.
#[derive(Debug)]
pub(super) struct Fused {
    shapes: Shapes,
    policy: Layout,
    critic: Layout,
    /// Parameter tensors the step reads (updated in place only, so they stay these tensors).
    policy_flat: Tensor,
    critic_flat: Tensor,
    target_flat: Tensor,
    /// Gradients, in the layout of the flat parameters (fully written by every step).
    pub policy_grad: Tensor,
    pub critic_grad: Tensor,
    /// Policy: input `[2B, obs]`, per layer its output `[2B, out]` (hidden: after relu).
    xp: Vec<f32>,
    ph: Vec<Vec<f32>>,
    /// Online critics: input `[2B, obs+act]` (both members read it), per layer output `[2, 2B, out]`.
    xc: Vec<f32>,
    ch: Vec<Vec<f32>>,
    /// Target critics: input `[B, obs+act]`, per layer output `[2, B, out]`.
    xt: Vec<f32>,
    th: Vec<Vec<f32>>,
    /// Critic backward: per layer the gradient of its output `[2, 2B, out]`, and the actor
    /// rows' input gradient `[2, B, obs+act]`.
    cd: Vec<Vec<f32>>,
    cdx: Vec<f32>,
    /// Policy backward (actor rows): per layer the gradient of its output `[B, out]`.
    pd: Vec<Vec<f32>>,
    /// Per layer the transposed weights `[out, in]` the backward passes multiply by (per member
    /// for the critics), refreshed every step.
    c_wt: Vec<Vec<f32>>,
    p_wt: Vec<Vec<f32>>,
    /// Per actor row and action: tanh output, clamped log-std, noise and whether the clamp passed.
    act: Vec<f32>,
    log_std: Vec<f32>,
    noise: Vec<f32>,
    unclamped: Vec<bool>,
    /// Per policy row: log π.
    logp: Vec<f32>,
    /// Per batch row: the soft Bellman target.
    target: Vec<f32>,
}

/// `softplus(x) = ln(1 + eˣ)`, linear above 20 as torch's.
fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// `log(1 − tanh(x)²)` as the autograd path computes it: `2·(ln 2 − x − softplus(−2x))`.
fn log_tanh_jacobian(x: f32) -> f32 {
    (softplus(-2.0 * x) + x - std::f32::consts::LN_2) * -2.0
}

/// The values of a contiguous `f32` CPU tensor. Callers hold the slice only while no other
/// slice or libtorch call touches the same tensor.
#[allow(clippy::mut_from_ref)]
fn host(t: &Tensor) -> &mut [f32] {
    debug_assert!(t.device() == Device::Cpu && t.kind() == KIND && t.is_contiguous());
    // SAFETY: every tensor passed here is one of this module's own contiguous f32 CPU buffers,
    // a contiguous copy of the batch or a flat parameter tensor (checked at construction), and
    // each slice is dropped before the next libtorch call on that tensor.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) }
}

impl Fused {
    /// Buffers for `shapes` reading the given parameter tensors (policy `[P]`, critic and target `[2, Pc]`).
    pub(super) fn new(
        shapes: Shapes,
        policy_flat: &Tensor,
        critic_flat: &Tensor,
        target_flat: &Tensor,
    ) -> Result<Self> {
        let (o, a, b) = (shapes.obs, shapes.act, shapes.batch);
        let mut pw = vec![o];
        pw.extend(&shapes.hidden);
        pw.push(2 * a);
        let mut cw = vec![o + a];
        cw.extend(&shapes.hidden);
        cw.push(1);
        let (policy, critic) = (Layout::new(pw), Layout::new(cw));
        for t in [policy_flat, critic_flat, target_flat] {
            if t.device() != Device::Cpu || t.kind() != KIND || !t.is_contiguous() {
                return Err(Error::invalid("fused sac kernel", "needs contiguous f32 CPU parameters"));
            }
        }
        Error::check_dim("fused sac policy", policy.total, policy_flat.numel())?;
        Error::check_dim("fused sac critic", 2 * critic.total, critic_flat.numel())?;
        Error::check_dim("fused sac target", 2 * critic.total, target_flat.numel())?;
        let zeros = |shape: &[i64]| Tensor::zeros(shape, (KIND, Device::Cpu));
        let n = b * a;
        Ok(Fused {
            policy_grad: zeros(&[policy.total as i64]),
            critic_grad: zeros(&[2, critic.total as i64]),
            xp: vec![0.0; 2 * b * o],
            ph: policy.outputs(2 * b),
            xc: vec![0.0; 2 * b * (o + a)],
            ch: critic.outputs(4 * b),
            xt: vec![0.0; b * (o + a)],
            th: critic.outputs(2 * b),
            cd: critic.outputs(4 * b),
            cdx: vec![0.0; 2 * b * (o + a)],
            pd: policy.outputs(b),
            c_wt: critic.transposes(2),
            p_wt: policy.transposes(1),
            act: vec![0.0; n],
            log_std: vec![0.0; n],
            noise: vec![0.0; n],
            unclamped: vec![false; n],
            logp: vec![0.0; 2 * b],
            target: vec![0.0; b],
            policy_flat: policy_flat.shallow_clone(),
            critic_flat: critic_flat.shallow_clone(),
            target_flat: target_flat.shallow_clone(),
            policy,
            critic,
            shapes,
        })
    }

    /// Whether these buffers serve batches of `batch` rows.
    pub(super) fn batch(&self) -> usize {
        self.shapes.batch
    }

    /// Losses and gradients of one update on the contiguous batch rows `rows [B, 2·obs+act+2]`
    /// with the sampling noises `[B, act]` (contiguous) and temperature `alpha`.
    pub(super) fn step(
        &mut self,
        rows: &Tensor,
        noise_next: &Tensor,
        noise: &Tensor,
        alpha: f32,
    ) -> Result<FusedLosses> {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let width = 2 * o + a + 2;
        Error::check_dim("fused sac batch", b * width, rows.numel())?;
        Error::check_dim("fused sac noise", b * a, noise_next.numel())?;
        Error::check_dim("fused sac noise", b * a, noise.numel())?;
        let rows = host(rows);
        self.load_inputs(rows, host(noise_next), host(noise));
        mlp_forward(&self.policy, host(&self.policy_flat), 1, &self.xp, &mut self.ph)?;
        self.sample();
        mlp_forward(&self.critic, host(&self.target_flat), 2, &self.xt, &mut self.th)?;
        self.bellman_targets(rows, alpha);
        mlp_forward(&self.critic, host(&self.critic_flat), 2, &self.xc, &mut self.ch)?;
        let losses = self.critic_head(alpha);
        self.critic_backward()?;
        self.policy_head(alpha);
        self.policy_backward()?;
        Ok(losses)
    }

    /// Policy rows (`s′` then `s`), critic rows (`(s, a)`, then `s` beside the actions to
    /// come), target critic rows (`s′` beside the actions to come), and the noises.
    fn load_inputs(&mut self, src: &[f32], noise_next: &[f32], noise: &[f32]) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let width = 2 * o + a + 2;
        let (xp, xc, xt) = (&mut self.xp, &mut self.xc, &mut self.xt);
        let next = o + a + 1;
        for r in 0..b {
            let row = &src[r * width..(r + 1) * width];
            xp[r * o..(r + 1) * o].copy_from_slice(&row[next..next + o]);
            xp[(b + r) * o..(b + r + 1) * o].copy_from_slice(&row[..o]);
            xc[r * (o + a)..(r + 1) * (o + a)].copy_from_slice(&row[..o + a]);
            xc[(b + r) * (o + a)..(b + r) * (o + a) + o].copy_from_slice(&row[..o]);
            xt[r * (o + a)..r * (o + a) + o].copy_from_slice(&row[next..next + o]);
        }
        self.noise.copy_from_slice(noise);
        // The target rows' noise goes into `act` until `sample` turns it into actions.
        self.act.copy_from_slice(noise_next);
    }

    /// Squashed samples and log-probabilities of both halves of the policy rows; writes the
    /// actions into the target and critic inputs and keeps the actor rows' for the backward pass.
    fn sample(&mut self) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let out = &self.ph[self.policy.layers() - 1];
        for r in 0..2 * b {
            let actor = r >= b;
            let k = if actor { r - b } else { r };
            let (mut gauss, mut jac) = (0.0f32, 0.0f32);
            for j in 0..a {
                let raw = out[r * 2 * a + a + j];
                let log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX);
                let n = if actor { self.noise[k * a + j] } else { self.act[k * a + j] };
                let x = out[r * 2 * a + j] + log_std.exp() * n;
                let act = x.tanh();
                gauss += n * n * -0.5 - log_std - HALF_LOG_TAU;
                jac += log_tanh_jacobian(x);
                if actor {
                    self.xc[r * (o + a) + o + j] = act;
                    self.log_std[k * a + j] = log_std;
                    self.unclamped[k * a + j] = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                } else {
                    self.xt[r * (o + a) + o + j] = act;
                }
                self.act[k * a + j] = act;
            }
            self.logp[r] = gauss - jac;
        }
    }

    /// `y = r + (1 − done)·γ·(min Q̄(s′, a′) − α·log π(a′|s′))`.
    fn bellman_targets(&mut self, src: &[f32], alpha: f32) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let width = 2 * o + a + 2;
        let q = &self.th[self.critic.layers() - 1];
        for r in 0..b {
            let soft = q[r].min(q[b + r]) - self.logp[r] * alpha;
            let (reward, done) = (src[r * width + o + a], src[r * width + width - 1]);
            self.target[r] = reward + (1.0 - done) * soft * self.shapes.gamma;
        }
    }

    /// The Q losses and the actor loss from the critics' outputs, and the gradients of their
    /// sum (Q rows) and of the actor loss (actor rows, through the smaller Q: shared on a tie,
    /// as `amin`'s gradient) with respect to those outputs.
    fn critic_head(&mut self, alpha: f32) -> FusedLosses {
        let b = self.shapes.batch;
        let top = self.critic.layers() - 1;
        let (q, d) = (&self.ch[top], &mut self.cd[top]);
        let (r2, inv_b, w) = (2 * b, 1.0 / b as f32, self.shapes.q_loss_weight);
        let mut sums = [0.0f64; 2];
        for r in 0..b {
            for (i, sum) in sums.iter_mut().enumerate() {
                let e = q[i * r2 + r] - self.target[r];
                *sum += f64::from(e * e * w);
                d[i * r2 + r] = 2.0 * w * e * inv_b;
            }
        }
        let (mut policy_loss, mut logp_sum) = (0.0f64, 0.0f64);
        for r in b..r2 {
            let (q1, q2) = (q[r], q[r2 + r]);
            let (g1, g2) = match q1.partial_cmp(&q2) {
                Some(std::cmp::Ordering::Less) => (1.0, 0.0),
                Some(std::cmp::Ordering::Greater) => (0.0, 1.0),
                _ => (0.5, 0.5),
            };
            d[r] = -g1 * inv_b;
            d[r2 + r] = -g2 * inv_b;
            policy_loss += f64::from(self.logp[r] * alpha - q1.min(q2));
            logp_sum += f64::from(self.logp[r]);
        }
        FusedLosses {
            q_losses: sums.map(|s| s / b as f64),
            policy_loss: policy_loss / b as f64,
            logp_mean: (logp_sum / b as f64) as f32,
        }
    }

    /// The critics' weight gradients from the Q rows, and the actor rows' gradient down to the
    /// critics' inputs.
    fn critic_backward(&mut self) -> Result<()> {
        let (b, layers, total) = (self.shapes.batch, self.critic.layers(), self.critic.total);
        let (params, grad) = (host(&self.critic_flat), host(&self.critic_grad));
        for m in 0..2 {
            let member = &params[m * total..(m + 1) * total];
            for l in 0..layers {
                let (i, o) = self.critic.dims(l);
                transpose_into(self.critic.layer(member, l).0, i, o, &mut self.c_wt[l][m * i * o..(m + 1) * i * o]);
            }
        }
        for l in (0..layers).rev() {
            let (i, o) = self.critic.dims(l);
            let (lower, upper) = self.cd.split_at_mut(l);
            for m in 0..2 {
                let d = &upper[0][m * 2 * b * o..(m + 1) * 2 * b * o];
                // The Q rows (the first half of each member's rows) give the weight gradients.
                let input = if l == 0 { &self.xc[..] } else { &self.ch[l - 1][m * 2 * b * i..(m + 1) * 2 * b * i] };
                let at = m * total + self.critic.w_off[l];
                gemm(Strided::transposed(&input[..b * i], i, b), &d[..b * o], o, &mut grad[at..at + i * o])?;
                let bias = m * total + self.critic.b_off[l];
                column_sums(&d[..b * o], o, &mut grad[bias..bias + o]);
                let wt = &self.c_wt[l][m * i * o..(m + 1) * i * o];
                if l > 0 {
                    let below = &mut lower[l - 1][m * 2 * b * i..(m + 1) * 2 * b * i];
                    gemm(Strided::rows(d, 2 * b, o), wt, i, below)?;
                    relu_mask(below, &self.ch[l - 1][m * 2 * b * i..(m + 1) * 2 * b * i]);
                } else {
                    let dx = &mut self.cdx[m * b * i..(m + 1) * b * i];
                    gemm(Strided::rows(&d[b * o..], b, o), wt, i, dx)?;
                }
            }
        }
        Ok(())
    }

    /// The gradient of the actor loss with respect to the policy's outputs of the actor rows:
    /// through `ã = tanh(x)`, `x = μ + e^{log σ}·noise` and `log π = Σ(−½noise² − log σ − ½ln 2π)
    /// − Σ log(1 − tanh²x)` (whose `x` derivative is `2·tanh x`), and the log-std clamp.
    fn policy_head(&mut self, alpha: f32) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let (dx_in, d) = (&self.cdx, &mut self.pd[self.policy.layers() - 1]);
        let g_logp = alpha / b as f32;
        for r in 0..b {
            for j in 0..a {
                let k = r * a + j;
                let d_act = dx_in[r * (o + a) + o + j] + dx_in[(b + r) * (o + a) + o + j];
                let act = self.act[k];
                let dx = d_act * (1.0 - act * act) + g_logp * 2.0 * act;
                d[r * 2 * a + j] = dx;
                d[r * 2 * a + a + j] =
                    if self.unclamped[k] { dx * self.log_std[k].exp() * self.noise[k] - g_logp } else { 0.0 };
            }
        }
    }

    /// The policy's weight gradients from the actor rows.
    fn policy_backward(&mut self) -> Result<()> {
        let (b, layers) = (self.shapes.batch, self.policy.layers());
        let (params, grad) = (host(&self.policy_flat), host(&self.policy_grad));
        for l in (0..layers).rev() {
            let (i, o) = self.policy.dims(l);
            // The actor rows are the second half of the policy's rows.
            let input = if l == 0 { &self.xp[b * i..] } else { &self.ph[l - 1][b * i..] };
            let d = &self.pd[l];
            let at = self.policy.w_off[l];
            gemm(Strided::transposed(input, i, b), d, o, &mut grad[at..at + i * o])?;
            let bias = self.policy.b_off[l];
            column_sums(d, o, &mut grad[bias..bias + o]);
            if l > 0 {
                transpose_into(self.policy.layer(params, l).0, i, o, &mut self.p_wt[l]);
                let (below, above) = self.pd.split_at_mut(l);
                gemm(Strided::rows(&above[0], b, o), &self.p_wt[l], i, &mut below[l - 1])?;
                relu_mask(&mut below[l - 1], &self.ph[l - 1][b * i..]);
            }
        }
        Ok(())
    }
}

/// Forward pass of `members` stacked MLPs (parameters `[members, total]`) on `input`, which
/// every member reads, into per-layer outputs `[members, R, out]`.
fn mlp_forward(layout: &Layout, params: &[f32], members: usize, input: &[f32], out: &mut [Vec<f32>]) -> Result<()> {
    let layers = layout.layers();
    let rows = input.len() / layout.widths[0];
    for m in 0..members {
        let member = &params[m * layout.total..(m + 1) * layout.total];
        for l in 0..layers {
            let (i, o) = layout.dims(l);
            let (w, bias) = layout.layer(member, l);
            let (below, above) = out.split_at_mut(l);
            let x = if l == 0 { input } else { &below[l - 1][m * rows * i..(m + 1) * rows * i] };
            let h = &mut above[0][m * rows * o..(m + 1) * rows * o];
            gemm(Strided::rows(x, rows, i), w, o, h)?;
            bias_act(h, bias, l + 1 < layers);
        }
    }
    Ok(())
}

/// Adds `bias` to every row of `h` (`[rows, bias.len()]`), then relu when `relu`.
fn bias_act(h: &mut [f32], bias: &[f32], relu: bool) {
    for row in h.chunks_exact_mut(bias.len()) {
        for (x, &b) in row.iter_mut().zip(bias) {
            let y = *x + b;
            *x = if relu { y.max(0.0) } else { y };
        }
    }
}

/// Zeroes the gradient `d` where the relu output `h` (same shape) is not positive; a select,
/// not a branch (a branch on half-random signs mispredicted: a fifth of the update's time).
fn relu_mask(d: &mut [f32], h: &[f32]) {
    for (g, &x) in d.iter_mut().zip(h) {
        *g = if x > 0.0 { *g } else { 0.0 };
    }
}

/// `out[j] = Σ_rows d[row, j]` for `d [rows, width]`.
fn column_sums(d: &[f32], width: usize, out: &mut [f32]) {
    out.fill(0.0);
    for row in d.chunks_exact(width) {
        for (s, &x) in out.iter_mut().zip(row) {
            *s += x;
        }
    }
}
