//! Network parameters and the Adam optimiser over them.
//!
//! Small networks (SAC's) keep all their parameters in one contiguous tensor: one gradient
//! tensor, one Adam update and one soft target update per network instead of one per layer,
//! layers reading their weights as views. Large ones (the model ensemble) keep one tensor per
//! layer ([`mlp_layers`]): there the per-layer tensors stay cache-resident through Adam's passes
//! and the gradients need no concatenation.

use tch::{Device, Tensor};

use super::error::{Error, Result};
use super::rng::Rng;
use super::simd::Isa;
use super::snapshot::AgentState;
use super::tensor::KIND;

/// How a dense layer's weights are drawn.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Init {
    /// Glorot/Xavier uniform (SAC networks, as pranz24's SAC).
    XavierUniform,
    /// Normal with std 1/(2√fan_in), truncated at two deviations (MBPO's ensemble).
    TruncatedNormal,
}

/// The parameters of a stack of `lead` identical MLPs (`lead` = [] for one network,
/// [E] for an ensemble), laid out as `[lead.., total]`: per member W0 (in×out, x·W), b0, W1, b1, ...
#[derive(Debug)]
pub(crate) struct FlatParams {
    flat: Tensor,
    lead: Vec<i64>,
    shapes: Vec<Vec<i64>>,
    sizes: Vec<i64>,
}

impl FlatParams {
    /// A stack of MLPs with the given layer widths (`widths[0]` inputs, last outputs),
    /// weights drawn by `init` from `rng`, biases zero.
    pub(crate) fn mlp(lead: &[i64], widths: &[i64], init: Init, rng: &mut Rng, device: Device) -> FlatParams {
        let batched = !lead.is_empty();
        let members = lead.iter().product::<i64>().max(1) as usize;
        let mut shapes = Vec::new();
        for pair in widths.windows(2) {
            shapes.push(vec![pair[0], pair[1]]);
            shapes.push(if batched { vec![1, pair[1]] } else { vec![pair[1]] });
        }
        let sizes: Vec<i64> = shapes.iter().map(|s| s.iter().product()).collect();
        let total: i64 = sizes.iter().sum();
        let mut values = Vec::with_capacity(members * total as usize);
        for _ in 0..members {
            for pair in widths.windows(2) {
                values.extend(init_weights(init, pair[0] as usize, pair[1] as usize, rng));
                values.extend(std::iter::repeat_n(0.0, pair[1] as usize));
            }
        }
        let mut full = lead.to_vec();
        full.push(total);
        let flat = Tensor::from_slice(&values).view(full.as_slice()).to_device(device).set_requires_grad(true);
        FlatParams { flat, lead: lead.to_vec(), shapes, sizes }
    }

    /// The flat parameter tensor `[lead.., total]` (a leaf that requires grad).
    pub(crate) fn flat(&self) -> &Tensor {
        &self.flat
    }

    /// Per-layer views `[W0, b0, W1, b1, ..]` of the parameters (differentiable).
    pub(crate) fn views(&self) -> Vec<Tensor> {
        self.views_of(&self.flat)
    }

    /// The same views of another tensor with this layout (a target copy, a detached copy).
    pub(crate) fn views_of(&self, flat: &Tensor) -> Vec<Tensor> {
        flat.split_with_sizes(self.sizes.as_slice(), -1)
            .iter()
            .zip(&self.shapes)
            .map(|(piece, shape)| {
                let mut full = self.lead.clone();
                full.extend_from_slice(shape);
                piece.view(full.as_slice())
            })
            .collect()
    }

    /// Copies `source` (same layout) into the parameters, without tracking gradients.
    #[cfg(test)]
    pub(crate) fn assign(&mut self, source: &Tensor) {
        tch::no_grad(|| self.flat.copy_(source));
    }

    pub(crate) fn save_state(&self, name: &str, state: &mut AgentState) -> Result<()> {
        state.put_tensor(name.to_string(), &self.flat)
    }

    pub(crate) fn load_state(&self, name: &str, state: &AgentState) -> Result<()> {
        state.copy_into(name, &self.flat)
    }
}

fn init_weights(init: Init, fan_in: usize, fan_out: usize, rng: &mut Rng) -> Vec<f32> {
    let n = fan_in * fan_out;
    match init {
        Init::XavierUniform => {
            let bound = (6.0 / (fan_in + fan_out) as f32).sqrt();
            rng.uniform(n, -bound, bound)
        }
        Init::TruncatedNormal => rng.truncated_normal(n, 1.0 / (2.0 * (fan_in as f32).sqrt())),
    }
}

/// Per-layer leaf tensors `[W0, b0, W1, b1, ..]` of `members` stacked MLPs with the given
/// widths: `W` `[members, in, out]`, `b` `[members, 1, out]` (zero), weights drawn member by
/// member.
pub(crate) fn mlp_layers(members: usize, widths: &[i64], init: Init, rng: &mut Rng, device: Device) -> Vec<Tensor> {
    let mut weights: Vec<Vec<f32>> = vec![Vec::new(); widths.len() - 1];
    for _ in 0..members {
        for (l, pair) in widths.windows(2).enumerate() {
            weights[l].extend(init_weights(init, pair[0] as usize, pair[1] as usize, rng));
        }
    }
    let e = members as i64;
    let mut out = Vec::with_capacity(2 * weights.len());
    for (w, pair) in weights.iter().zip(widths.windows(2)) {
        out.push(Tensor::from_slice(w).view([e, pair[0], pair[1]]).to_device(device).set_requires_grad(true));
        out.push(Tensor::zeros([e, 1, pair[1]], (KIND, device)).set_requires_grad(true));
    }
    out
}

/// One linear layer per (weight, bias) pair of `views`, `activation` between layers.
/// `x` is `[B, in]` for a single network or `[lead, B, in]` for a stack.
pub(crate) fn mlp_forward(views: &[Tensor], x: &Tensor, activation: fn(&Tensor) -> Tensor) -> Tensor {
    let layers = views.len() / 2;
    let mut h = linear(&views[0], &views[1], x);
    for l in 1..layers {
        h = linear(&views[2 * l], &views[2 * l + 1], &activation(&h));
    }
    h
}

fn linear(w: &Tensor, b: &Tensor, x: &Tensor) -> Tensor {
    if w.dim() == 3 {
        b.baddbmm(x, w, 1.0, 1.0)
    } else {
        b.addmm(x, w)
    }
}

/// Adam (Kingma & Ba 2015) with L2 weight decay added to the gradient, the arithmetic of
/// `torch.optim.Adam`. On the CPU each parameter is updated in one pass over its parameter,
/// gradient and moments (torch's own per-op loop makes nine passes over memory that, for the
/// model ensemble, does not fit in cache); elsewhere by in-place tensor ops.
///
/// Moments of parameters whose gradients vanish decay into the subnormal range (below
/// 1.2e-38), where x86 arithmetic takes microcode assists: measured in a paper-hopper epoch,
/// that made SAC's Adam pass 5× slower than on fresh data. By default the CPU pass therefore
/// treats subnormals as zero (x86 FTZ/DAZ, for that pass only), as TensorFlow, which the
/// original MBPO ran on, does in its CPU threads. The parameters it produces are the same:
/// a subnormal moment moves a parameter by less than 1e-32, and a subnormal second moment
/// is lost against `eps` (1e-8) in the denominator. [`Adam::set_flush_subnormals`] keeps
/// IEEE subnormals instead.
#[derive(Debug)]
pub(crate) struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    steps: i32,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Per parameter: its L2 coefficient (0: none).
    weight_decay: Vec<f64>,
    /// Whether the CPU pass treats subnormal numbers as zero.
    flush_subnormals: bool,
}

/// One step's scalars, shared by both update paths.
#[derive(Debug, Clone, Copy)]
struct AdamStep {
    beta1: f64,
    beta2: f64,
    eps: f64,
    step_size: f64,
    bias2_sqrt: f64,
    flush_subnormals: bool,
}

impl Adam {
    /// Adam over `params` (betas 0.9, 0.999, eps 1e-8); `weight_decay[i]` is parameter i's L2
    /// coefficient (missing or 0: none).
    pub(crate) fn new(params: &[&Tensor], lr: f64, weight_decay: &[f64]) -> Adam {
        let zeros = |p: &&Tensor| p.zeros_like().detach();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            steps: 0,
            exp_avg: params.iter().map(zeros).collect(),
            exp_avg_sq: params.iter().map(zeros).collect(),
            weight_decay: (0..params.len()).map(|i| weight_decay.get(i).copied().unwrap_or(0.0)).collect(),
            flush_subnormals: true,
        }
    }

    /// Whether the CPU pass treats subnormal numbers as zero (default) or keeps them.
    pub(crate) fn set_flush_subnormals(&mut self, on: bool) {
        self.flush_subnormals = on;
    }

    /// Step count and moments under `prefix`.
    pub(crate) fn save_state(&self, prefix: &str, state: &mut AgentState) -> Result<()> {
        state.put_int(format!("{prefix}.steps"), self.steps as i64);
        for (i, (m, v)) in self.exp_avg.iter().zip(&self.exp_avg_sq).enumerate() {
            state.put_tensor(format!("{prefix}.exp_avg.{i}"), m)?;
            state.put_tensor(format!("{prefix}.exp_avg_sq.{i}"), v)?;
        }
        Ok(())
    }

    pub(crate) fn load_state(&mut self, prefix: &str, state: &AgentState) -> Result<()> {
        let steps = state.int(&format!("{prefix}.steps"))?;
        self.steps =
            i32::try_from(steps).map_err(|_| Error::invalid("snapshot", format!("{prefix}.steps is {steps}")))?;
        for (i, (m, v)) in self.exp_avg.iter().zip(&self.exp_avg_sq).enumerate() {
            state.copy_into(&format!("{prefix}.exp_avg.{i}"), m)?;
            state.copy_into(&format!("{prefix}.exp_avg_sq.{i}"), v)?;
        }
        Ok(())
    }

    /// One update of `params` with their gradients `grads` (same order as at construction;
    /// the gradients may be used as scratch space).
    pub(crate) fn step(&mut self, params: &mut [&mut Tensor], grads: &mut [Tensor]) {
        self.steps += 1;
        let bias1 = 1.0 - self.beta1.powi(self.steps);
        let step = AdamStep {
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            step_size: self.lr / bias1,
            bias2_sqrt: (1.0 - self.beta2.powi(self.steps)).sqrt(),
            flush_subnormals: self.flush_subnormals,
        };
        tch::no_grad(|| {
            for (i, (p, g)) in params.iter_mut().zip(grads.iter_mut()).enumerate() {
                let (m, v, wd) = (&self.exp_avg[i], &self.exp_avg_sq[i], self.weight_decay[i]);
                if !fused_update(p, g, m, v, wd, step) {
                    tensor_update(p, g, m, v, wd, step);
                }
            }
        });
    }
}

/// Whether `t` is a plain contiguous `f32` CPU tensor of `numel` elements (raw-slice access is
/// sound on it).
fn host_f32(t: &Tensor, numel: usize) -> bool {
    t.device() == Device::Cpu && t.kind() == KIND && t.is_contiguous() && t.numel() == numel
}

/// The update of [`tensor_update`] in one pass over CPU memory; false (nothing done) when a
/// tensor is not a contiguous `f32` CPU tensor of the parameter's size.
fn fused_update(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, wd: f64, s: AdamStep) -> bool {
    let n = p.numel();
    if ![p, g, m, v].iter().all(|t| host_f32(t, n)) {
        return false;
    }
    let storages = [p, g, m, v].map(|t| t.data_ptr() as usize);
    if (1..4).any(|i| storages[..i].contains(&storages[i])) {
        return false;
    }
    // SAFETY: the four tensors are distinct, contiguous f32 CPU tensors of n elements each (checked
    // above), alive for this call, and nothing else touches them while the slices live.
    let (p, g, m, v) = unsafe {
        (
            std::slice::from_raw_parts_mut(p.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts(g.data_ptr() as *const f32, n),
            std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, n),
        )
    };
    let _flush = s.flush_subnormals.then(SubnormalsAsZero::set);
    match Isa::get() {
        // SAFETY (both): the CPU has the features (`Isa::get` is never wider than the CPU).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { adam_avx512(p, g, m, v, wd, s) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { adam_avx2(p, g, m, v, wd, s) },
        _ => adam_loop(p, g, m, v, wd, s),
    }
    true
}

/// While alive, this thread's x86 floating-point unit flushes subnormal results to zero and
/// reads subnormal inputs as zero (MXCSR FTZ and DAZ); dropping it restores the previous mode.
/// Elsewhere than x86-64 it does nothing.
struct SubnormalsAsZero {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl SubnormalsAsZero {
    /// MXCSR bits: flush to zero (15) and denormals are zero (6).
    #[cfg(target_arch = "x86_64")]
    const FTZ_DAZ: u32 = 0x8040;

    fn set() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let mut saved: u32 = 0;
            let flushing = Self::FTZ_DAZ;
            // SAFETY: stmxcsr/ldmxcsr only read and write this thread's MXCSR through the two
            // local variables; setting FTZ/DAZ changes no memory and raises no exception.
            unsafe {
                std::arch::asm!("stmxcsr [{}]", in(reg) &mut saved, options(nostack, preserves_flags));
                let mode = saved | flushing;
                std::arch::asm!("ldmxcsr [{}]", in(reg) &mode, options(nostack, preserves_flags, readonly));
            }
            SubnormalsAsZero { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        SubnormalsAsZero {}
    }
}

impl Drop for SubnormalsAsZero {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: restores the MXCSR value read in `set`.
        unsafe {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &self.saved, options(nostack, preserves_flags, readonly));
        }
    }
}

/// The same loop compiled for AVX-512 (16 lanes; the per-element IEEE operations are the same,
/// so the results are identical to [`adam_loop`]'s).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_avx512(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], wd: f64, s: AdamStep) {
    adam_loop(p, g, m, v, wd, s);
}

/// The same loop compiled for AVX2 (8 lanes; identical results, as above).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adam_avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], wd: f64, s: AdamStep) {
    adam_loop(p, g, m, v, wd, s);
}

/// The update of [`tensor_update`] element by element, in `f32`.
#[inline(always)]
fn adam_loop(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], wd: f64, s: AdamStep) {
    let (wd, w1, w2) = (wd as f32, (1.0 - s.beta1) as f32, (1.0 - s.beta2) as f32);
    let (inv_bias2, eps, step_size) = ((1.0 / s.bias2_sqrt) as f32, s.eps as f32, s.step_size as f32);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let g = g + wd * *p;
        *m += w1 * (g - *m);
        *v += w2 * (g * g - *v);
        *p -= step_size * *m / (v.sqrt() * inv_bias2 + eps);
    }
}

/// `torch.optim.Adam`'s update by in-place tensor ops (any device); uses `g` as scratch.
fn tensor_update(p: &mut Tensor, g: &mut Tensor, m: &Tensor, v: &Tensor, wd: f64, s: AdamStep) {
    if wd != 0.0 {
        let _ = g.g_add_(&p.g_mul_scalar(wd));
    }
    let _ = m.shallow_clone().lerp_(g, 1.0 - s.beta1);
    let _ = v.shallow_clone().lerp_(&g.square(), 1.0 - s.beta2);
    // g = (√v / √(1 − β2^t) + eps) · (−1/step), so that p + m / g = p − step · m / (√v̂ + eps)
    let _ = v.sqrt_out(g);
    let _ = g.g_mul_scalar_(-1.0 / (s.bias2_sqrt * s.step_size)).g_add_scalar_(-s.eps / s.step_size);
    let _ = p.addcdiv_(m, g);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_share_storage_and_shapes() {
        let mut rng = Rng::new(0);
        let p = FlatParams::mlp(&[3], &[4, 5, 2], Init::TruncatedNormal, &mut rng, Device::Cpu);
        assert_eq!(p.flat().size(), vec![3, 4 * 5 + 5 + 5 * 2 + 2]);
        let v = p.views();
        assert_eq!(v[0].size(), vec![3, 4, 5]);
        assert_eq!(v[1].size(), vec![3, 1, 5]);
        assert_eq!(v[2].size(), vec![3, 5, 2]);
        let y = mlp_forward(&v, &Tensor::ones([3, 7, 4], (KIND, Device::Cpu)), |h| h.silu());
        assert_eq!(y.size(), vec![3, 7, 2]);
        let layers = mlp_layers(3, &[4, 5, 2], Init::TruncatedNormal, &mut rng, Device::Cpu);
        let shapes: Vec<Vec<i64>> = layers.iter().map(|t| t.size()).collect();
        assert_eq!(shapes, vec![vec![3, 4, 5], vec![3, 1, 5], vec![3, 5, 2], vec![3, 1, 2]]);
        assert!(f64::try_from(layers[0].abs().max()).unwrap() <= 2.0 / (2.0 * 2.0) + 1e-6);
    }

    #[test]
    fn fused_adam_equals_tensor_ops() {
        let mut rng = Rng::new(3);
        let shape = [5i64, 37];
        let start = Tensor::from_slice(&rng.normal(185)).view(shape);
        let (fused, mut plain) = (start.copy(), start.copy());
        let zeros = || start.zeros_like();
        let (mf, vf, mp, vp) = (zeros(), zeros(), zeros(), zeros());
        for t in 1..=4 {
            let grad = Tensor::from_slice(&rng.normal(185)).view(shape);
            let s = AdamStep {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                step_size: 1e-3 / (1.0 - 0.9f64.powi(t)),
                bias2_sqrt: (1.0 - 0.999f64.powi(t)).sqrt(),
                flush_subnormals: t % 2 == 0,
            };
            assert!(fused_update(&fused, &grad, &mf, &vf, 1e-2, s));
            tensor_update(&mut plain, &mut grad.copy(), &mp, &vp, 1e-2, s);
        }
        crate::mbpo::testutil::assert_close("params", &fused, &plain);
        crate::mbpo::testutil::assert_close("exp_avg_sq", &vf, &vp);
        assert!(!fused_update(
            &fused,
            &start.transpose(0, 1),
            &mf,
            &vf,
            0.0,
            AdamStep { beta1: 0.9, beta2: 0.999, eps: 1e-8, step_size: 1e-3, bias2_sqrt: 1.0, flush_subnormals: true }
        ));
    }

    #[test]
    fn flushing_zeroes_subnormal_moments_and_nothing_else() {
        let tiny = f32::MIN_POSITIVE / 4.0;
        let values = [1e-3f32, -2.5, 0.7];
        let run = |flush: bool| {
            let p = Tensor::from_slice(&values);
            let g = Tensor::from_slice(&[0.0f32, 0.5, 0.0]);
            let m = Tensor::from_slice(&[tiny, 0.1, 0.0]);
            let v = Tensor::from_slice(&[tiny, 0.2, tiny]);
            let s = AdamStep {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                step_size: 1e-3,
                bias2_sqrt: 1.0,
                flush_subnormals: flush,
            };
            assert!(fused_update(&p, &g, &m, &v, 0.0, s));
            let host = |t: &Tensor| Vec::<f32>::try_from(t).unwrap();
            (host(&p), host(&m), host(&v))
        };
        let (p_exact, m_exact, v_exact) = run(false);
        let (p_flush, m_flush, v_flush) = run(true);
        assert!(m_exact[0] > 0.0 && v_exact[0] > 0.0 && v_exact[2] > 0.0, "IEEE keeps the subnormals");
        assert_eq!((m_flush[0], v_flush[0], v_flush[2]), (0.0, 0.0, 0.0));
        assert_eq!(p_flush, p_exact, "the parameters move the same");
        assert_eq!((m_flush[1], v_flush[1]), (m_exact[1], v_exact[1]));
        // The thread's mode is restored: subnormal arithmetic works again.
        assert!(std::hint::black_box(tiny) * 0.5 > 0.0);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_passes_give_the_plain_loops_bits() {
        let mut rng = Rng::new(4);
        let n = 16 * 9 + 5;
        let (p, g, m) = (rng.normal(n), rng.normal(n), rng.normal(n));
        let v: Vec<f32> = rng.normal(n).iter().map(|x| x * x).collect();
        let s =
            AdamStep { beta1: 0.9, beta2: 0.999, eps: 1e-8, step_size: 3e-4, bias2_sqrt: 0.3, flush_subnormals: true };
        let mut plain = (p.clone(), m.clone(), v.clone());
        adam_loop(&mut plain.0, &g, &mut plain.1, &mut plain.2, 1e-2, s);
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        type Pass = unsafe fn(&mut [f32], &[f32], &mut [f32], &mut [f32], f64, AdamStep);
        let passes: [(bool, Pass); 2] = [
            (std::arch::is_x86_feature_detected!("avx512f"), adam_avx512),
            (std::arch::is_x86_feature_detected!("avx2"), adam_avx2),
        ];
        for (_, pass) in passes.into_iter().filter(|(has, _)| *has) {
            let mut wide = (p.clone(), m.clone(), v.clone());
            // SAFETY: the CPU has the pass's features (filtered above).
            unsafe { pass(&mut wide.0, &g, &mut wide.1, &mut wide.2, 1e-2, s) };
            assert_eq!((bits(&wide.0), bits(&wide.1), bits(&wide.2)), (bits(&plain.0), bits(&plain.1), bits(&plain.2)));
        }
    }
}
