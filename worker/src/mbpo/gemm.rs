//! Small single-precision matrix products for the fused SAC kernel (issue 46; BENCHMARKS.md,
//! "The fused SAC kernel's own GEMM"). At the study's shapes (256×64 by 64×64) MKL runs its
//! generic small-matrix path on AMD CPUs; these products are register-blocked instead: an
//! 8-row by 32-column tile of `C` stays in sixteen AVX-512 registers while the whole inner
//! dimension streams past, and the 32-column strip of `B` it reads stays in L1 across every
//! row tile. Products of at most [`NARROW`] columns (the critics' and the policy's output
//! layers) would leave most of a tile's lanes idle, so they run as dot products along `A`'s
//! rows, or as the transposed product when `A` is a transpose.
//!
//! The summation order is fixed by the shapes alone, never by the CPU: a tile sums each
//! element `p = 0, 1, ..`, one fused multiply-add a step from zero; a dot product keeps 16
//! interleaved partial sums (`p mod 16`) and adds them in a fixed tree. So the AVX-512, the
//! AVX2 and the plain kernels give the same bits: the products do not change with the CPU kind
//! (the rest of an update may: libtorch picks its own kernels by instruction set).

mod plain;
#[cfg(target_arch = "x86_64")]
mod x86;

use super::error::{Error, Result};
use super::simd::Isa;
pub(super) use plain::Strided;
use plain::{dots_plain, gemm_plain};

/// `c[i·n + j] = Σ_p a(i, p)·b[p·n + j]` for `a` `m × k`, `b` row-major `k × n` and `c`
/// row-major `m × n` (every element written).
pub(super) fn gemm(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) -> Result<()> {
    let (m, k) = (a.rows, a.cols);
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        c[..m * n].fill(0.0);
        return Ok(());
    }
    if a.last_index() >= a.data.len() || b.len() < k * n || c.len() < m * n {
        return Err(Error::invalid(
            "gemm",
            format!(
                "a {m}×{k} (strides {}, {}) in {} values, b {k}×{n} in {}, c {m}×{n} in {}",
                a.row_stride,
                a.col_stride,
                a.data.len(),
                b.len(),
                c.len()
            ),
        ));
    }
    if n <= NARROW && a.col_stride == 1 {
        let mut bt = vec![0.0; n * k];
        transpose_into(b, k, n, &mut bt);
        dots(a, &bt, n, c);
    } else if n <= NARROW && a.row_stride == 1 && a.col_stride == m {
        // Cᵀ = Bᵀ·Aᵀ with Aᵀ row-major: the tiles' strips then run along A's rows.
        let bt = Strided { data: b, rows: n, cols: k, row_stride: 1, col_stride: n };
        let mut ct = vec![0.0; n * m];
        tiles(bt, a.data, m, &mut ct);
        transpose_into(&ct, n, m, c);
    } else {
        tiles(a, b, n, c);
    }
    Ok(())
}

/// Products of at most this many columns run as dot products (or transposed).
const NARROW: usize = 4;

/// `out[j·rows + i] = x[i·cols + j]`.
pub(super) fn transpose_into(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    for i in 0..rows {
        for j in 0..cols {
            out[j * rows + i] = x[i * cols + j];
        }
    }
}

/// The register-blocked product on this CPU's widest kernel.
fn tiles(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) {
    match Isa::get() {
        // SAFETY (both): the CPU has the kernel's features, and `gemm` checked that every index
        // the kernels read or write is inside its slice.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::gemm_avx512(a, b, n, c) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::gemm_avx2(a, b, n, c) },
        _ => gemm_plain(a, b, n, c),
    }
}

/// `c[i·n + j] = a(i, ·) · bt[j·k ..]` for `a` with contiguous rows, on this CPU's widest kernel.
fn dots(a: Strided<'_>, bt: &[f32], n: usize, c: &mut [f32]) {
    match Isa::get() {
        // SAFETY (both): the CPU has the kernel's features; the kernel itself is safe code.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dots_avx512(a, bt, n, c) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::dots_avx2(a, bt, n, c) },
        _ => dots_plain(a, bt, n, c),
    }
}

#[cfg(test)]
mod tests {
    use super::plain::LANES;
    use super::*;

    /// A deterministic, sign-mixed fill.
    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// The order the module promises, written out: dot products for narrow products with
    /// contiguous rows, otherwise one fused multiply-add a step.
    fn reference(a: Strided<'_>, b: &[f32], n: usize) -> Vec<f32> {
        let mut c = vec![0.0; a.rows * n];
        for i in 0..a.rows {
            for j in 0..n {
                let mut s = 0.0f32;
                if n <= NARROW && a.col_stride == 1 {
                    let mut part = [0.0f32; LANES];
                    for p in 0..a.cols {
                        part[p % LANES] = a.data[i * a.row_stride + p].mul_add(b[p * n + j], part[p % LANES]);
                    }
                    for width in [8, 4, 2, 1] {
                        for l in 0..width {
                            part[l] += part[l + width];
                        }
                    }
                    s = part[0];
                } else {
                    for p in 0..a.cols {
                        s = a.data[i * a.row_stride + p * a.col_stride].mul_add(b[p * n + j], s);
                    }
                }
                c[i * n + j] = s;
            }
        }
        c
    }

    /// Every tile height and strip width, narrow products, both layouts of `A`, against the
    /// promised order.
    #[test]
    fn products_follow_the_promised_order_bit_for_bit() {
        let shapes = [
            (1, 1, 1),
            (3, 4, 1),
            (9, 3, 2),
            (512, 64, 1),
            (64, 256, 2),
            (17, 64, 17),
            (64, 256, 64),
            (256, 64, 33),
            (13, 5, 48),
            (19, 7, 8),
            (11, 6, 24),
            (9, 5, 200),
            (10, 3, 40),
            (7, 4, 29),
        ];
        for &(m, k, n) in &shapes {
            let (ad, b) = (values(m * k, 1), values(k * n, 2));
            let at = values(m * k, 3);
            for a in [Strided::rows(&ad, m, k), Strided::transposed(&at, m, k)] {
                let mut c = vec![f32::NAN; m * n];
                gemm(a, &b, n, &mut c).unwrap();
                assert_eq!(c, reference(a, &b, n), "{m}×{k}×{n}, strides {} {}", a.row_stride, a.col_stride);
            }
        }
    }

    /// Each kernel against the plain loop, on every tile height and strip width of both vector
    /// widths (masked tails included) and both layouts of `A`.
    #[test]
    fn every_kernel_gives_the_same_bits() {
        for &(m, k, n) in
            &[(37, 29, 45), (13, 5, 48), (19, 7, 8), (11, 6, 24), (9, 5, 200), (7, 4, 29), (6, 3, 16), (5, 2, 3)]
        {
            let (ad, at, b) = (values(m * k, 4), values(m * k, 7), values(k * n, 5));
            for a in [Strided::rows(&ad, m, k), Strided::transposed(&at, m, k)] {
                let mut plain = vec![0.0; m * n];
                gemm_plain(a, &b, n, &mut plain);
                #[cfg(target_arch = "x86_64")]
                {
                    let mut c = vec![f32::NAN; m * n];
                    if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl") {
                        // SAFETY: the CPU has AVX-512F and VL; the slices hold every element.
                        unsafe { x86::gemm_avx512(a, &b, n, &mut c) };
                        assert_eq!(c, plain, "avx512 {m}×{k}×{n}");
                    }
                    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                        c.fill(f32::NAN);
                        // SAFETY: the CPU has AVX2 and FMA; the slices hold every element.
                        unsafe { x86::gemm_avx2(a, &b, n, &mut c) };
                        assert_eq!(c, plain, "avx2 {m}×{k}×{n}");
                    }
                }
            }
        }
        let (m, k) = (37, 29);
        let (ad, bt) = (values(m * k, 4), values(3 * k, 6));
        let a = Strided::rows(&ad, m, k);
        let mut plain_dots = vec![0.0; m * 3];
        dots_plain(a, &bt, 3, &mut plain_dots);
        #[cfg(target_arch = "x86_64")]
        {
            let mut d = vec![0.0; m * 3];
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F; the slices hold every element.
                unsafe { x86::dots_avx512(a, &bt, 3, &mut d) };
                assert_eq!(d, plain_dots);
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has AVX2 and FMA; the slices hold every element.
                unsafe { x86::dots_avx2(a, &bt, 3, &mut d) };
                assert_eq!(d, plain_dots);
            }
        }
    }

    #[test]
    fn short_operands_are_refused() {
        let (a, b, mut c) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 3]);
        assert!(gemm(Strided::rows(&a, 2, 3), &b, 2, &mut c).is_err());
        assert!(gemm(Strided::rows(&a, 2, 3), &b[..5], 2, &mut [0.0; 4]).is_err());
        assert!(gemm(Strided::rows(&a[..5], 2, 3), &b, 2, &mut [0.0; 4]).is_err());
        let mut ok = vec![f32::NAN; 4];
        gemm(Strided::rows(&a, 2, 0), &b, 2, &mut ok).unwrap();
        assert_eq!(ok, [0.0; 4]);
    }
}
