//! The bias and swish of the ensemble's hidden layers (MBPO's model, Janner et al. 2019,
//! appendix C) in passes of their own over CPU memory. Forward, after a bias-free matmul: `z =
//! pre + b`, `post = z·σ(z)`, keeping `σ(z)` in place of `z`; libtorch instead broadcasts the
//! bias into the output before the matmul and runs a separate swish pass. Backward, from `σ(z)`
//! and `post` without another `exp` or division, in place: `grad ← grad·(σ + post·(1 − σ))`, the
//! bias gradient summed in the same pass. The passes are bound by memory (an ensemble layer's
//! activations, 1.4 MB each, do not stay in a core's L2 together), so each reads and writes
//! every buffer once.
//!
//! The passes run where the CPU has AVX-512 or AVX2 with FMA, and `ATEN_CPU_CAPABILITY` leaves
//! them in use (`simd`; the same element operations at either width, so both give identical
//! results), and otherwise report themselves unavailable,
//! and the caller keeps libtorch's ops. `exp` is a Cephes-style polynomial (within 2 ulp of
//! the exact value, tested), written so that the compiler vectorises it.

use tch::{Device, Tensor};

use super::error::{Error, Result};
use super::simd::Isa;
use super::tensor::KIND;

/// Whether the fused passes run for tensors on `device`.
pub(crate) fn available(device: Device) -> bool {
    device == Device::Cpu && widest().is_some()
}

/// With `pre [E, B, H]` a bias-free matmul's output and `z = pre + bias [E, 1, H]`: `post =
/// swish(z) = z·σ(z)`, and `pre` is overwritten with `σ(z)`, which is all the backward pass
/// needs besides `post`.
pub(crate) fn bias_swish(pre: &Tensor, bias: &Tensor, post: &Tensor) -> Result<()> {
    let (members, rows, width) = shape_of(pre, bias)?;
    let n = members * rows * width;
    check_like("swish output", post, n)?;
    distinct(&[pre, bias, post])?;
    // SAFETY: the three tensors are distinct, contiguous f32 CPU tensors of the checked sizes,
    // alive for this call, and nothing else touches them while the slices live.
    let (pre, bias, post) = unsafe {
        (
            std::slice::from_raw_parts_mut(pre.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts(bias.data_ptr() as *const f32, members * width),
            std::slice::from_raw_parts_mut(post.data_ptr() as *mut f32, n),
        )
    };
    dispatch(|simd| match simd {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `dispatch` picks a width the CPU has.
        Simd::Avx512 => unsafe { forward_avx512(pre, bias, post, rows, width) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Simd::Avx2 => unsafe { forward_avx2(pre, bias, post, rows, width) },
    })
}

/// In place, `grad [E, B, H]` from the gradient at the swish output to the one at its input,
/// `grad · swish'(z)`, from the forward pass's `sigmoid = σ(z)` and `post = z·σ(z)` (`swish'(z) =
/// σ + z·σ·(1 − σ) = σ + post·(1 − σ)`); and `bias_grad [E, 1, H] = Σ_B` of the result.
pub(crate) fn swish_backward(sigmoid: &Tensor, post: &Tensor, grad: &Tensor, bias_grad: &Tensor) -> Result<()> {
    let (members, rows, width) = shape_of(sigmoid, bias_grad)?;
    let n = members * rows * width;
    check_like("swish output", post, n)?;
    check_like("swish gradient", grad, n)?;
    distinct(&[sigmoid, post, grad, bias_grad])?;
    // SAFETY: as in `bias_swish`, for the four tensors.
    let (sigmoid, post, grad, bias_grad) = unsafe {
        (
            std::slice::from_raw_parts(sigmoid.data_ptr() as *const f32, n),
            std::slice::from_raw_parts(post.data_ptr() as *const f32, n),
            std::slice::from_raw_parts_mut(grad.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts_mut(bias_grad.data_ptr() as *mut f32, members * width),
        )
    };
    dispatch(|simd| match simd {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `dispatch` picks a width the CPU has.
        Simd::Avx512 => unsafe { backward_avx512(sigmoid, post, grad, bias_grad, rows, width) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Simd::Avx2 => unsafe { backward_avx2(sigmoid, post, grad, bias_grad, rows, width) },
    })
}

enum Simd {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

/// The width of the passes in this process ([`Isa::get`]); none where it is the plain code's.
fn widest() -> Option<Simd> {
    match Isa::get() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => Some(Simd::Avx512),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => Some(Simd::Avx2),
        _ => None,
    }
}

/// Runs `pass` at the widest width the CPU has; an error where [`available`] is false.
fn dispatch(pass: impl FnOnce(Simd)) -> Result<()> {
    let simd = widest().ok_or_else(|| {
        Error::invalid("swish pass", "neither AVX-512 nor AVX2 with FMA in use (the CPU's or ATEN_CPU_CAPABILITY)")
    })?;
    pass(simd);
    Ok(())
}

/// `(members, rows, width)` of `pre [E, B, H]` with `per_member [E, 1, H]`, both plain f32 CPU.
fn shape_of(pre: &Tensor, per_member: &Tensor) -> Result<(usize, usize, usize)> {
    let size = pre.size();
    let [e, b, h] = size[..] else {
        return Err(Error::invalid("swish pass", format!("activations of shape {size:?}, not [E, B, H]")));
    };
    let (e, b, h) = (e as usize, b as usize, h as usize);
    check_like("swish activations", pre, e * b * h)?;
    check_like("swish bias", per_member, e * h)?;
    Ok((e, b, h))
}

fn check_like(what: &'static str, t: &Tensor, numel: usize) -> Result<()> {
    if t.device() != Device::Cpu || t.kind() != KIND || !t.is_contiguous() {
        return Err(Error::invalid(what, "not a contiguous f32 CPU tensor"));
    }
    Error::check_dim(what, numel, t.numel())
}

/// No two of `tensors` (contiguous, checked before) overlap in memory.
fn distinct(tensors: &[&Tensor]) -> Result<()> {
    let ranges: Vec<(usize, usize)> = tensors
        .iter()
        .map(|t| {
            let start = t.data_ptr() as usize;
            (start, start + t.numel() * std::mem::size_of::<f32>())
        })
        .collect();
    let overlap = |i: usize, j: usize| ranges[i].0 < ranges[j].1 && ranges[j].0 < ranges[i].1;
    if (0..ranges.len()).any(|i| (0..i).any(|j| overlap(i, j))) {
        return Err(Error::invalid("swish pass", "input and output tensors share memory"));
    }
    Ok(())
}

/// A pass's loop compiled for AVX-512 and for AVX2 + FMA, as two functions that the CPU must
/// support to be called (the same element operations at either width).
macro_rules! at_both_widths {
    ($pass:ident => $avx512:ident, $avx2:ident ($($arg:ident: $ty:ty),* $(,)?)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $avx512($($arg: $ty),*) {
            $pass($($arg),*);
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx2($($arg: $ty),*) {
            $pass($($arg),*);
        }
    };
}

at_both_widths!(forward_loop => forward_avx512, forward_avx2(
    pre: &mut [f32], bias: &[f32], post: &mut [f32], rows: usize, width: usize,
));
at_both_widths!(backward_loop => backward_avx512, backward_avx2(
    sigmoid: &[f32], post: &[f32], grad: &mut [f32], bias_grad: &mut [f32], rows: usize, width: usize,
));

/// Elements per block of the passes: one AVX-512 vector, two AVX2 vectors.
const LANES: usize = 16;

// A member's activations are one flat run of blocks, not rows: a row's tail (200 = 12·16 + 8)
// would leave 8 elements per row to a one-at-a-time loop (which made a row-by-row version no
// faster than libtorch's ops). The bias repeats every `width`
// elements, so it is laid out repeated over `lcm(width, 16)` elements (its period in blocks).

/// Blocks in `lcm(width, LANES)` elements: the period of a per-column value.
fn period_blocks(width: usize) -> usize {
    width / gcd(width, LANES)
}

/// `bias` repeated over `lcm(width, LANES)` elements, as blocks.
fn repeated(bias: &[f32]) -> Vec<[f32; LANES]> {
    let flat: Vec<f32> = bias.iter().copied().cycle().take(period_blocks(bias.len()) * LANES).collect();
    flat.as_chunks::<LANES>().0.to_vec()
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[inline(always)]
fn forward_loop(pre: &mut [f32], bias: &[f32], post: &mut [f32], rows: usize, width: usize) {
    let per_member = rows * width;
    let members = pre.chunks_exact_mut(per_member).zip(post.chunks_exact_mut(per_member)).zip(bias.chunks_exact(width));
    for ((pre, post), bias) in members {
        let bias = repeated(bias);
        let (x_blocks, x_tail) = pre.as_chunks_mut::<LANES>();
        let (y_blocks, y_tail) = post.as_chunks_mut::<LANES>();
        let mut b = bias.iter().cycle();
        for (x, y) in x_blocks.iter_mut().zip(y_blocks.iter_mut()) {
            forward_block(x, b.next().expect("cycles"), y);
        }
        if !x_tail.is_empty() {
            let (mut x, mut y) = (padded(x_tail), [0.0; LANES]);
            forward_block(&mut x, b.next().expect("cycles"), &mut y);
            x_tail.copy_from_slice(&x[..x_tail.len()]);
            y_tail.copy_from_slice(&y[..y_tail.len()]);
        }
    }
}

/// `z = x + b`, `y = z·σ(z)`, `x = σ(z)`.
#[inline(always)]
fn forward_block(x: &mut [f32; LANES], b: &[f32; LANES], y: &mut [f32; LANES]) {
    for i in 0..LANES {
        let z = x[i] + b[i];
        let sigmoid = 1.0 / (1.0 + exp(-z));
        y[i] = z * sigmoid;
        x[i] = sigmoid;
    }
}

#[inline(always)]
fn backward_loop(sigmoid: &[f32], post: &[f32], grad: &mut [f32], bias_grad: &mut [f32], rows: usize, width: usize) {
    let per_member = rows * width;
    let members = sigmoid
        .chunks_exact(per_member)
        .zip(post.chunks_exact(per_member))
        .zip(grad.chunks_exact_mut(per_member))
        .zip(bias_grad.chunks_exact_mut(width));
    for (((sigmoid, post), grad), bias_grad) in members {
        // Column sums over the bias's period, folded onto the bias at the end.
        let mut sums = vec![[0.0; LANES]; period_blocks(width)];
        let (s_blocks, s_tail) = sigmoid.as_chunks::<LANES>();
        let (y_blocks, y_tail) = post.as_chunks::<LANES>();
        let (g_blocks, g_tail) = grad.as_chunks_mut::<LANES>();
        let mut k = 0;
        for ((s, y), g) in s_blocks.iter().zip(y_blocks).zip(g_blocks.iter_mut()) {
            backward_block(s, y, g, &mut sums[k]);
            k = if k + 1 == sums.len() { 0 } else { k + 1 };
        }
        if !g_tail.is_empty() {
            let (s, y, mut g) = (padded(s_tail), padded(y_tail), padded(g_tail));
            backward_block(&s, &y, &mut g, &mut sums[k]);
            g_tail.copy_from_slice(&g[..g_tail.len()]);
        }
        bias_grad.fill(0.0);
        for repeat in sums.as_flattened().chunks_exact(width) {
            for (b, &s) in bias_grad.iter_mut().zip(repeat) {
                *b += s;
            }
        }
    }
}

/// `g ← g·(s + y·(1 − s))` (the swish derivative from `s = σ(z)` and `y = z·σ(z)`), summed into
/// `sum`.
#[inline(always)]
fn backward_block(s: &[f32; LANES], y: &[f32; LANES], g: &mut [f32; LANES], sum: &mut [f32; LANES]) {
    for i in 0..LANES {
        g[i] *= s[i] + y[i] * (1.0 - s[i]);
        sum[i] += g[i];
    }
}

/// A member's tail of fewer than [`LANES`] elements, zero-padded to a block.
#[inline(always)]
fn padded(tail: &[f32]) -> [f32; LANES] {
    let mut block = [0.0; LANES];
    block[..tail.len()].copy_from_slice(tail);
    block
}

/// `eˣ` for f32 (Cephes `expf`): `x = k·ln 2 + r` with `|r| ≤ ln 2 / 2`, a degree-6 polynomial
/// for `eʳ`, and `2ᵏ` built in the exponent bits. Inputs are clamped to [−87, 88], where `2ᵏ`
/// stays a normal number; swish needs no more (`e⁸⁸ ≈ 1.7·10³⁸`). NaN stays NaN.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5·2²³ rounds to the nearest integer and leaves it in the low
    // mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x.mul_add(LOG2E, SHIFTER);
    let k = shifted - SHIFTER;
    let r = k.mul_add(-LN2_LO, k.mul_add(-LN2_HI, x));
    let p = 1.987_569_1e-4_f32
        .mul_add(r, 1.398_199_9e-3)
        .mul_add(r, 8.333_452e-3)
        .mul_add(r, 4.166_579_6e-2)
        .mul_add(r, 1.666_666_5e-1)
        .mul_add(r, 0.5);
    let p = p.mul_add(r * r, r) + 1.0;
    let exponent = (shifted.to_bits().wrapping_sub(SHIFTER.to_bits()) as i32).wrapping_add(127) << 23;
    p * f32::from_bits(exponent as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mbpo::testutil::assert_close;
    use tch::Kind;

    /// Activations of a hidden layer: mostly N(0, 3), with a few far out where `exp` saturates.
    fn activations(members: i64, rows: i64, width: i64) -> Tensor {
        tch::manual_seed(7);
        let x = Tensor::randn([members, rows, width], (KIND, Device::Cpu)) * 3.0;
        let far = Tensor::rand([members, rows, width], (KIND, Device::Cpu)).lt(0.02);
        x.where_self(&far.logical_not(), &(&x * 40.0))
    }

    #[test]
    fn passes_equal_libtorch_ops_at_any_width() {
        if !available(Device::Cpu) {
            return;
        }
        // Widths with and without a tail, a member size that is no whole number of blocks.
        for (members, rows, width) in [(7, 256, 200), (3, 5, 13), (2, 3, 1), (1, 17, 16), (4, 9, 37)] {
            let pre = activations(members, rows, width);
            let bias = Tensor::randn([members, 1, width], (KIND, Device::Cpu));
            let z = &pre + &bias;
            let (sigmoid, post) = (pre.copy(), pre.empty_like());
            bias_swish(&sigmoid, &bias, &post).unwrap();
            assert_close("swish", &post, &z.silu());
            assert_close("sigmoid", &sigmoid, &z.sigmoid());

            let d_post = Tensor::randn([members, rows, width], (KIND, Device::Cpu));
            let expected = z.silu_backward(&d_post);
            let (grad, bias_grad) = (d_post.copy(), bias.zeros_like());
            swish_backward(&sigmoid, &post, &grad, &bias_grad).unwrap();
            assert_close("swish gradient", &grad, &expected);
            assert_close("bias gradient", &bias_grad, &expected.sum_dim_intlist([1i64].as_slice(), true, KIND));
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx512_and_avx2_give_identical_bits() {
        if !(std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma")) {
            return;
        }
        let (rows, width) = (11, 37);
        let pre: Vec<f32> = Vec::try_from(activations(2, rows, width).reshape([-1])).unwrap();
        let bias: Vec<f32> = (0..2 * width).map(|i| (i as f32 * 0.37).sin()).collect();
        let (rows, width) = (rows as usize, width as usize);
        let run = |wide: bool| {
            let (mut sigmoid, mut post) = (pre.clone(), vec![0.0; pre.len()]);
            let mut grad: Vec<f32> = pre.iter().map(|x| x.cos()).collect();
            let mut bias_grad = vec![0.0; bias.len()];
            // SAFETY: this CPU has both (checked above).
            unsafe {
                if wide {
                    forward_avx512(&mut sigmoid, &bias, &mut post, rows, width);
                    backward_avx512(&sigmoid, &post, &mut grad, &mut bias_grad, rows, width);
                } else {
                    forward_avx2(&mut sigmoid, &bias, &mut post, rows, width);
                    backward_avx2(&sigmoid, &post, &mut grad, &mut bias_grad, rows, width);
                }
            }
            [sigmoid, post, grad, bias_grad].map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
        };
        assert_eq!(run(true), run(false));
    }

    #[test]
    fn exp_is_within_two_ulp_on_its_range_and_keeps_nan() {
        let mut worst: f64 = 0.0;
        for i in 0..=1_750_000 {
            let x = -87.0 + i as f32 * 1e-4;
            let exact = (x as f64).exp();
            worst = worst.max(((exp(x) as f64) - exact).abs() / exact);
        }
        assert!(worst < 2.0 * f32::EPSILON as f64, "worst relative error {worst}");
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn bad_tensors_are_refused() {
        let cpu = (KIND, Device::Cpu);
        let pre = Tensor::zeros([2, 3, 4], cpu);
        let bias = Tensor::zeros([2, 1, 4], cpu);
        assert!(bias_swish(&pre, &Tensor::zeros([2, 1, 5], cpu), &pre.empty_like()).is_err());
        assert!(bias_swish(&pre, &bias, &Tensor::zeros([2, 3, 5], cpu)).is_err());
        assert!(bias_swish(&pre, &bias, &pre).is_err(), "output aliasing its input");
        let both = Tensor::zeros([2 * 2 * 3 * 4 + 4], cpu);
        let (first, shifted) = (both.narrow(0, 0, 24).view([2, 3, 4]), both.narrow(0, 4, 24).view([2, 3, 4]));
        assert!(bias_swish(&first, &bias, &shifted).is_err(), "overlapping tensors");
        assert!(bias_swish(&pre.transpose(1, 2), &bias, &pre.empty_like()).is_err());
        assert!(bias_swish(&pre.to_kind(Kind::Double), &bias, &pre.empty_like()).is_err());
        assert!(bias_swish(&pre.get(0), &bias, &pre.empty_like()).is_err());
        let grad = pre.empty_like();
        assert!(swish_backward(&pre, &pre.empty_like(), &grad, &Tensor::zeros([2, 1, 3], cpu)).is_err());
    }
}
