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

    /// Weight views `[lead.., in, out]` of `flat` (`lead` = [] or [2]).
    fn weight_views(&self, flat: &Tensor, lead: &[i64]) -> Result<Vec<Tensor>> {
        let mut views = Vec::new();
        for l in 0..self.layers() {
            let (i, o) = (self.widths[l] as i64, self.widths[l + 1] as i64);
            let mut shape = lead.to_vec();
            shape.extend([i, o]);
            let piece = flat.f_narrow(-1, self.w_off[l] as i64, i * o)?;
            views.push(piece.f_view(shape.as_slice())?);
        }
        Ok(views)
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

/// Buffers and views of the fused step for one batch size.
#[derive(Debug)]
pub(super) struct Fused {
    shapes: Shapes,
    policy: Layout,
    critic: Layout,
    /// Parameter tensors the views below read (updated in place only, so the views stay valid).
    policy_flat: Tensor,
    critic_flat: Tensor,
    target_flat: Tensor,
    p_w: Vec<Tensor>,
    p_wt: Vec<Tensor>,
    c_w: Vec<Tensor>,
    c_wt: Vec<Tensor>,
    t_w: Vec<Tensor>,
    /// Gradients, in the layout of the flat parameters (fully written by every step).
    pub policy_grad: Tensor,
    pub critic_grad: Tensor,
    /// Policy: input `[2B, obs]`, per layer its output `[2B, out]` (hidden: after relu).
    xp: Tensor,
    ph: Vec<Tensor>,
    /// Online critics: input `[2B, obs+act]` (and its expansion to `[2, 2B, ..]`), per layer output `[2, 2B, out]`.
    xc: Tensor,
    xc2: Tensor,
    ch: Vec<Tensor>,
    /// Target critics: input `[B, obs+act]`, expanded, per layer output `[2, B, out]`.
    xt: Tensor,
    xt2: Tensor,
    th: Vec<Tensor>,
    /// Critic backward: per layer the gradient of its output `[2, 2B, out]`, the weight gradient
    /// scratch `[2, in, out]`, and the actor rows' input gradient `[2, B, obs+act]`.
    cd: Vec<Tensor>,
    cd_top: Vec<Tensor>,
    c_in_top_t: Vec<Tensor>,
    cgw: Vec<Tensor>,
    cd0_bottom: Tensor,
    cdx: Tensor,
    /// Policy backward (actor rows): per layer the gradient of its output `[B, out]`, its input
    /// rows transposed `[in, B]` and its weight gradient view of `policy_grad`.
    pd: Vec<Tensor>,
    p_in_bottom_t: Vec<Tensor>,
    p_gw: Vec<Tensor>,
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
        let (o, a, b) = (shapes.obs, shapes.act, shapes.batch as i64);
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
        let layers = policy.layers();
        let r = 2 * b;
        let out = |l: usize, w: &Layout| w.widths[l + 1] as i64;
        let inw = |l: usize, w: &Layout| w.widths[l] as i64;
        let policy_grad = zeros(&[policy.total as i64]);
        let critic_grad = zeros(&[2, critic.total as i64]);
        let xp = zeros(&[r, o as i64]);
        let ph: Vec<Tensor> = (0..layers).map(|l| zeros(&[r, out(l, &policy)])).collect();
        let xc = zeros(&[r, (o + a) as i64]);
        let xc2 = xc.f_unsqueeze(0)?.f_expand([2, r, (o + a) as i64], false)?;
        let ch: Vec<Tensor> = (0..layers).map(|l| zeros(&[2, r, out(l, &critic)])).collect();
        let xt = zeros(&[b, (o + a) as i64]);
        let xt2 = xt.f_unsqueeze(0)?.f_expand([2, b, (o + a) as i64], false)?;
        let th = (0..layers).map(|l| zeros(&[2, b, out(l, &critic)])).collect();
        let cd: Vec<Tensor> = (0..layers).map(|l| zeros(&[2, r, out(l, &critic)])).collect();
        let mut cd_top = Vec::new();
        let mut c_in_top_t = Vec::new();
        let mut p_in_bottom_t = Vec::new();
        for l in 0..layers {
            cd_top.push(cd[l].f_narrow(1, 0, b)?);
            let c_in = if l == 0 { &xc2 } else { &ch[l - 1] };
            c_in_top_t.push(c_in.f_narrow(1, 0, b)?.f_transpose(1, 2)?);
            let p_in = if l == 0 { &xp } else { &ph[l - 1] };
            p_in_bottom_t.push(p_in.f_narrow(0, b, b)?.f_transpose(0, 1)?);
        }
        let cgw = (0..layers).map(|l| zeros(&[2, inw(l, &critic), out(l, &critic)])).collect();
        let cd0_bottom = cd[0].f_narrow(1, b, b)?;
        let cdx = zeros(&[2, b, (o + a) as i64]);
        let pd = (0..layers).map(|l| zeros(&[b, out(l, &policy)])).collect();
        let transposed = |views: &[Tensor], d0: i64| -> Result<Vec<Tensor>> {
            Ok(views.iter().map(|w| w.f_transpose(d0, d0 + 1)).collect::<std::result::Result<_, _>>()?)
        };
        let p_w = policy.weight_views(policy_flat, &[])?;
        let c_w = critic.weight_views(critic_flat, &[2])?;
        let t_w = critic.weight_views(target_flat, &[2])?;
        let p_gw = policy.weight_views(&policy_grad, &[])?;
        let n = shapes.batch * a;
        Ok(Fused {
            p_wt: transposed(&p_w, 0)?,
            c_wt: transposed(&c_w, 1)?,
            p_w,
            c_w,
            t_w,
            p_gw,
            policy_grad,
            critic_grad,
            xp,
            ph,
            xc,
            xc2,
            ch,
            xt,
            xt2,
            th,
            cd,
            cd_top,
            c_in_top_t,
            cgw,
            cd0_bottom,
            cdx,
            pd,
            p_in_bottom_t,
            act: vec![0.0; n],
            log_std: vec![0.0; n],
            noise: vec![0.0; n],
            unclamped: vec![false; n],
            logp: vec![0.0; 2 * shapes.batch],
            target: vec![0.0; shapes.batch],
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
        tch::no_grad(|| -> Result<FusedLosses> {
            self.load_inputs(rows, noise_next, noise);
            self.policy_forward()?;
            self.sample();
            mlp2_forward(&self.xt2, &self.t_w, &self.th, &self.target_flat, &self.critic)?;
            self.bellman_targets(rows, alpha);
            mlp2_forward(&self.xc2, &self.c_w, &self.ch, &self.critic_flat, &self.critic)?;
            let losses = self.critic_head(alpha);
            self.critic_backward()?;
            self.policy_head(alpha);
            self.policy_backward()?;
            Ok(losses)
        })
    }

    /// Policy rows (`s′` then `s`), critic rows (`(s, a)`, then `s` beside the actions to
    /// come), target critic rows (`s′` beside the actions to come), and the noises.
    fn load_inputs(&mut self, rows: &Tensor, noise_next: &Tensor, noise: &Tensor) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let width = 2 * o + a + 2;
        let (src, xp, xc, xt) = (host(rows), host(&self.xp), host(&self.xc), host(&self.xt));
        let next = o + a + 1;
        for r in 0..b {
            let row = &src[r * width..(r + 1) * width];
            xp[r * o..(r + 1) * o].copy_from_slice(&row[next..next + o]);
            xp[(b + r) * o..(b + r + 1) * o].copy_from_slice(&row[..o]);
            xc[r * (o + a)..(r + 1) * (o + a)].copy_from_slice(&row[..o + a]);
            xc[(b + r) * (o + a)..(b + r) * (o + a) + o].copy_from_slice(&row[..o]);
            xt[r * (o + a)..r * (o + a) + o].copy_from_slice(&row[next..next + o]);
        }
        let noise_next = host(noise_next);
        self.noise.copy_from_slice(host(noise));
        // The target rows' noise goes into `act` until `sample` turns it into actions.
        self.act.copy_from_slice(noise_next);
    }

    fn policy_forward(&self) -> Result<()> {
        let layers = self.policy.layers();
        let params = host(&self.policy_flat);
        for l in 0..layers {
            let input = if l == 0 { &self.xp } else { &self.ph[l - 1] };
            let _ = input.f_mm_out(&self.ph[l], &self.p_w[l])?;
            let bias = &params[self.policy.b_off[l]..self.policy.b_off[l] + self.policy.widths[l + 1]];
            bias_act(host(&self.ph[l]), bias, l + 1 < layers);
        }
        Ok(())
    }

    /// Squashed samples and log-probabilities of both halves of the policy rows; writes the
    /// actions into the target and critic inputs and keeps the actor rows' for the backward pass.
    fn sample(&mut self) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let out = host(&self.ph[self.policy.layers() - 1]);
        let (xt, xc) = (host(&self.xt), host(&self.xc));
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
                    xc[r * (o + a) + o + j] = act;
                    self.log_std[k * a + j] = log_std;
                    self.unclamped[k * a + j] = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                } else {
                    xt[r * (o + a) + o + j] = act;
                }
                self.act[k * a + j] = act;
            }
            self.logp[r] = gauss - jac;
        }
    }

    /// `y = r + (1 − done)·γ·(min Q̄(s′, a′) − α·log π(a′|s′))`.
    fn bellman_targets(&mut self, rows: &Tensor, alpha: f32) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let width = 2 * o + a + 2;
        let (src, q) = (host(rows), host(&self.th[self.critic.layers() - 1]));
        for r in 0..b {
            let soft = q[r].min(q[b + r]) - self.logp[r] * alpha;
            let (reward, done) = (src[r * width + o + a], src[r * width + width - 1]);
            self.target[r] = reward + (1.0 - done) * soft * self.shapes.gamma;
        }
    }

    /// The Q losses and the actor loss from the critics' outputs, and the gradients of their
    /// sum (Q rows) and of the actor loss (actor rows, through the smaller Q: shared on a tie,
    /// as `amin`'s gradient) with respect to those outputs.
    fn critic_head(&self, alpha: f32) -> FusedLosses {
        let b = self.shapes.batch;
        let (q, d) = (host(&self.ch[self.critic.layers() - 1]), host(&self.cd[self.critic.layers() - 1]));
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
    fn critic_backward(&self) -> Result<()> {
        let (b, layers) = (self.shapes.batch, self.critic.layers());
        let total = self.critic.total;
        for l in (0..layers).rev() {
            let _ = self.c_in_top_t[l].f_bmm_out(&self.cgw[l], &self.cd_top[l])?;
            let (i, o) = (self.critic.widths[l], self.critic.widths[l + 1]);
            let (grad, scratch, d) = (host(&self.critic_grad), host(&self.cgw[l]), host(&self.cd[l]));
            for m in 0..2 {
                let at = m * total + self.critic.w_off[l];
                grad[at..at + i * o].copy_from_slice(&scratch[m * i * o..(m + 1) * i * o]);
                let bias = &mut grad[m * total + self.critic.b_off[l]..m * total + self.critic.b_off[l] + o];
                column_sums(&d[m * 2 * b * o..(m * 2 * b + b) * o], o, bias);
            }
            if l > 0 {
                let _ = self.cd[l].f_bmm_out(&self.cd[l - 1], &self.c_wt[l])?;
                relu_mask(host(&self.cd[l - 1]), host(&self.ch[l - 1]));
            } else {
                let _ = self.cd0_bottom.f_bmm_out(&self.cdx, &self.c_wt[0])?;
            }
        }
        Ok(())
    }

    /// The gradient of the actor loss with respect to the policy's outputs of the actor rows:
    /// through `ã = tanh(x)`, `x = μ + e^{log σ}·noise` and `log π = Σ(−½noise² − log σ − ½ln 2π)
    /// − Σ log(1 − tanh²x)` (whose `x` derivative is `2·tanh x`), and the log-std clamp.
    fn policy_head(&self, alpha: f32) {
        let (o, a, b) = (self.shapes.obs, self.shapes.act, self.shapes.batch);
        let (dx_in, d) = (host(&self.cdx), host(&self.pd[self.policy.layers() - 1]));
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
    fn policy_backward(&self) -> Result<()> {
        let (b, layers) = (self.shapes.batch, self.policy.layers());
        for l in (0..layers).rev() {
            let _ = self.p_in_bottom_t[l].f_mm_out(&self.p_gw[l], &self.pd[l])?;
            let o = self.policy.widths[l + 1];
            let grad = host(&self.policy_grad);
            column_sums(host(&self.pd[l]), o, &mut grad[self.policy.b_off[l]..self.policy.b_off[l] + o]);
            if l > 0 {
                let _ = self.pd[l].f_mm_out(&self.pd[l - 1], &self.p_wt[l])?;
                let h = host(&self.ph[l - 1]);
                let w = self.policy.widths[l];
                relu_mask(host(&self.pd[l - 1]), &h[b * w..2 * b * w]);
            }
        }
        Ok(())
    }
}

/// Forward pass of the twin critics (weights `[2, in, out]`) on `input [2, R, in]` into `out`.
fn mlp2_forward(input: &Tensor, w: &[Tensor], out: &[Tensor], flat: &Tensor, layout: &Layout) -> Result<()> {
    let layers = layout.layers();
    let params = host(flat);
    for l in 0..layers {
        let x = if l == 0 { input } else { &out[l - 1] };
        let _ = x.f_bmm_out(&out[l], &w[l])?;
        let width = layout.widths[l + 1];
        let h = host(&out[l]);
        let per_member = h.len() / 2;
        for m in 0..2 {
            let at = m * layout.total + layout.b_off[l];
            bias_act(&mut h[m * per_member..(m + 1) * per_member], &params[at..at + width], l + 1 < layers);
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
