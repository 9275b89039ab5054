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

use super::error::{Error, Result};
use super::simd::Isa;

/// A read-only matrix with element `(i, p)` at `data[i·row_stride + p·col_stride]`: a row-major
/// matrix (`col_stride` 1) or the transpose of one (`row_stride` 1).
#[derive(Debug, Clone, Copy)]
pub(super) struct Strided<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a> Strided<'a> {
    /// The row-major `rows × cols` matrix at the start of `data`.
    pub fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Strided { data, rows, cols, row_stride: cols, col_stride: 1 }
    }

    /// The transpose of the row-major `cols × rows` matrix at the start of `data`.
    pub fn transposed(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Strided { data, rows, cols, row_stride: 1, col_stride: rows }
    }

    fn last_index(&self) -> usize {
        (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
    }
}

/// Rows of `C` a tile holds; with 32 columns, 16 accumulator registers of AVX-512's 32.
const TILE_ROWS: usize = 8;
const LANES: usize = 16;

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

/// One row of `C` at a time, `C`'s row kept in L1 while `B`'s rows stream past; the compiler
/// vectorises the column loop (with the features of the caller it is inlined into).
#[inline(always)]
fn gemm_plain(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) {
    for (i, row) in c[..a.rows * n].chunks_exact_mut(n).enumerate() {
        row.fill(0.0);
        for p in 0..a.cols {
            let s = a.data[i * a.row_stride + p * a.col_stride];
            for (x, &y) in row.iter_mut().zip(&b[p * n..(p + 1) * n]) {
                *x = s.mul_add(y, *x);
            }
        }
    }
}

/// [`dots`]: per row of `a` and row of `bt`, 16 interleaved partial sums, then a fixed tree.
#[inline(always)]
fn dots_plain(a: Strided<'_>, bt: &[f32], n: usize, c: &mut [f32]) {
    let k = a.cols;
    for i in 0..a.rows {
        let row = &a.data[i * a.row_stride..i * a.row_stride + k];
        for j in 0..n {
            c[i * n + j] = dot(row, &bt[j * k..(j + 1) * k]);
        }
    }
}

#[inline(always)]
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (xs, ys) = (x.chunks_exact(LANES), y.chunks_exact(LANES));
    let (xr, yr) = (xs.remainder(), ys.remainder());
    for (u, v) in xs.zip(ys) {
        for l in 0..LANES {
            acc[l] = u[l].mul_add(v[l], acc[l]);
        }
    }
    for l in 0..xr.len() {
        acc[l] = xr[l].mul_add(yr[l], acc[l]);
    }
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{dots_plain, Strided, LANES, TILE_ROWS};

    /// [`dots_plain`] with AVX-512F.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dots_avx512(a: Strided<'_>, bt: &[f32], n: usize, c: &mut [f32]) {
        dots_plain(a, bt, n, c)
    }

    /// [`dots_plain`] with AVX2 and FMA.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dots_avx2(a: Strided<'_>, bt: &[f32], n: usize, c: &mut [f32]) {
        dots_plain(a, bt, n, c)
    }

    /// Column strips of 16 (two 256-bit vectors; the last one narrower, masked), in each strip
    /// tiles of 6 rows: 12 accumulators, the strip's 2 vectors of `B` and a broadcast of `A`
    /// fill 15 of AVX2's 16 registers (the shape of BLIS's Haswell kernel). Row by row, as
    /// [`super::gemm_plain`] runs, every fused multiply-add loads and stores `C`, and the
    /// ensemble step ran 2× slower than libtorch's at AVX2 (BENCHMARKS.md, "An AVX2-only CPU").
    /// Each element still sums one fused multiply-add a step from zero, so the tiles change no
    /// bit.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `a`, `b` and `c` hold the elements [`super::gemm`] checked.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm_avx2(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) {
        let strip = 2 * HALF;
        for j in (0..n).step_by(strip) {
            let width = (n - j).min(strip);
            let lanes = |live: usize| {
                let on: [i32; HALF] = std::array::from_fn(|l| if l < live { -1 } else { 0 });
                _mm256_loadu_si256(on.as_ptr().cast())
            };
            let masks = [lanes(width.min(HALF)), lanes(width.saturating_sub(HALF))];
            strip_tiles(a, b, n, c, j, TILE_ROWS_AVX2, |t, rows, out| {
                // One monomorph per tile shape, as in `gemm_avx512`.
                macro_rules! by_rows {
                    ($v:literal, $masked:literal, $masks:expr) => {
                        match rows {
                            6 => t.run_avx2::<6, $v, $masked>(out, $masks),
                            5 => t.run_avx2::<5, $v, $masked>(out, $masks),
                            4 => t.run_avx2::<4, $v, $masked>(out, $masks),
                            3 => t.run_avx2::<3, $v, $masked>(out, $masks),
                            2 => t.run_avx2::<2, $v, $masked>(out, $masks),
                            _ => t.run_avx2::<1, $v, $masked>(out, $masks),
                        }
                    };
                }
                match width {
                    16 => by_rows!(2, false, masks),
                    w if w > HALF => by_rows!(2, true, masks),
                    _ => by_rows!(1, true, [masks[0]]),
                }
            });
        }
    }

    /// Rows of `C` an AVX2 tile holds (with 2 vectors a row: 12 accumulators).
    const TILE_ROWS_AVX2: usize = 6;

    /// Column strips of 32 (the last one narrower, masked), in each strip tiles of 8 rows. A
    /// strip's last 8 or fewer columns take a 256-bit vector: where 512-bit arithmetic is two
    /// 256-bit halves (Zen 4), a half-empty 512-bit vector would cost a whole one. Each element
    /// still sums one fused multiply-add a step, so the width changes no bit.
    ///
    /// # Safety
    /// The CPU has AVX-512F and AVX-512VL; `a`, `b` and `c` hold the elements [`super::gemm`]
    /// checked.
    #[target_feature(enable = "avx512f,avx512vl")]
    pub(super) unsafe fn gemm_avx512(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) {
        let strip = 2 * LANES;
        for j in (0..n).step_by(strip) {
            let width = (n - j).min(strip);
            // 512-bit vectors for all but the last 8 or fewer columns where those fill a half.
            let (wide, half) = match width {
                w if w > LANES + HALF => (2, 0),
                w if w > LANES => (1, w - LANES),
                w if w > HALF => (1, 0),
                w => (0, w),
            };
            let lanes = |live: usize| ((1u32 << live) - 1) as __mmask16;
            let covered = width - half;
            let masks = [lanes(covered.min(LANES)), lanes(covered.saturating_sub(LANES))];
            let half_mask = lanes(half) as __mmask8;
            strip_tiles(a, b, n, c, j, TILE_ROWS, |t, rows, out| {
                // One monomorph per tile shape: the accumulators must be a fixed set of registers.
                macro_rules! by_rows {
                    ($v:literal, $h:literal, $masks:expr) => {
                        match rows {
                            8 => t.run::<8, $v, $h>(out, $masks, half_mask),
                            7 => t.run::<7, $v, $h>(out, $masks, half_mask),
                            6 => t.run::<6, $v, $h>(out, $masks, half_mask),
                            5 => t.run::<5, $v, $h>(out, $masks, half_mask),
                            4 => t.run::<4, $v, $h>(out, $masks, half_mask),
                            3 => t.run::<3, $v, $h>(out, $masks, half_mask),
                            2 => t.run::<2, $v, $h>(out, $masks, half_mask),
                            _ => t.run::<1, $v, $h>(out, $masks, half_mask),
                        }
                    };
                }
                match (wide, half > 0) {
                    (2, _) => by_rows!(2, 0, masks),
                    (1, true) => by_rows!(1, 1, [masks[0]]),
                    (1, false) => by_rows!(1, 0, [masks[0]]),
                    _ => by_rows!(0, 1, []),
                }
            });
        }
    }

    /// The tiles of `C`'s strip from column `j`, `tile_rows` rows each (the last one fewer):
    /// `run` gets each tile's operands, its row count and its first element of `C`.
    ///
    /// # Safety
    /// `a`, `b` and `c` hold the elements [`super::gemm`] checked, and `j < n`.
    #[inline(always)]
    unsafe fn strip_tiles(
        a: Strided<'_>,
        b: &[f32],
        n: usize,
        c: &mut [f32],
        j: usize,
        tile_rows: usize,
        mut run: impl FnMut(&Tile, usize, *mut f32),
    ) {
        let mut i = 0;
        while i < a.rows {
            let rows = (a.rows - i).min(tile_rows);
            let tile = Tile {
                a: a.data.as_ptr().add(i * a.row_stride),
                rs: a.row_stride,
                cs: a.col_stride,
                b: b.as_ptr().add(j),
                n,
                k: a.cols,
            };
            run(&tile, rows, c.as_mut_ptr().add(i * n + j));
            i += rows;
        }
    }

    /// Lanes of a 256-bit vector.
    const HALF: usize = 8;

    /// One tile's operands: `A`'s first row of the tile, `B`'s first column of the strip.
    struct Tile {
        a: *const f32,
        rs: usize,
        cs: usize,
        b: *const f32,
        n: usize,
        k: usize,
    }

    impl Tile {
        /// `R` rows by `V` vectors of 8 columns; with `MASKED`, the lanes off in `masks` are
        /// neither read nor written.
        ///
        /// # Safety
        /// AVX2 and FMA; every element of the tile (every unmasked one, with `MASKED`) is inside
        /// its slice.
        #[target_feature(enable = "avx2,fma")]
        #[inline]
        unsafe fn run_avx2<const R: usize, const V: usize, const MASKED: bool>(
            &self,
            out: *mut f32,
            masks: [__m256i; V],
        ) {
            let mut acc = [[_mm256_setzero_ps(); V]; R];
            // The index arithmetic wraps, as in `run`.
            for p in 0..self.k {
                let row = self.b.add(p.wrapping_mul(self.n));
                let mut bv = [_mm256_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = if MASKED {
                        _mm256_maskload_ps(row.add(v * HALF), masks[v])
                    } else {
                        _mm256_loadu_ps(row.add(v * HALF))
                    };
                }
                for (r, acc) in acc.iter_mut().enumerate() {
                    let s = _mm256_set1_ps(*self.a.add(r.wrapping_mul(self.rs).wrapping_add(p.wrapping_mul(self.cs))));
                    for (x, &y) in acc.iter_mut().zip(&bv) {
                        *x = _mm256_fmadd_ps(s, y, *x);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for (v, &x) in acc.iter().enumerate() {
                    let at = out.add(r.wrapping_mul(self.n).wrapping_add(v * HALF));
                    if MASKED {
                        _mm256_maskstore_ps(at, masks[v], x);
                    } else {
                        _mm256_storeu_ps(at, x);
                    }
                }
            }
        }

        /// `R` rows by `V` vectors of 16 columns and `H` (0 or 1) of 8 after them (lanes off in
        /// `masks` and `half_mask` neither read nor written).
        ///
        /// # Safety
        /// AVX-512F and AVX-512VL; every unmasked element of the tile is inside its slice.
        #[target_feature(enable = "avx512f,avx512vl")]
        #[inline]
        unsafe fn run<const R: usize, const V: usize, const H: usize>(
            &self,
            out: *mut f32,
            masks: [__mmask16; V],
            half_mask: __mmask8,
        ) {
            let mut acc = [[_mm512_setzero_ps(); V]; R];
            let mut acc_half = [[_mm256_setzero_ps(); H]; R];
            let tail = V * LANES;
            // The index arithmetic wraps: `gemm` bounded every index, and with the dev profile's
            // overflow checks the compiler could not step pointers through this loop (a debug
            // build's ensemble step took 15 % longer, its SAC update 11 %; BENCHMARKS.md).
            for p in 0..self.k {
                let row = self.b.add(p.wrapping_mul(self.n));
                let mut bv = [_mm512_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_maskz_loadu_ps(masks[v], row.add(v * LANES));
                }
                let mut bh = [_mm256_setzero_ps(); H];
                for x in bh.iter_mut() {
                    *x = _mm256_maskz_loadu_ps(half_mask, row.add(tail));
                }
                for r in 0..R {
                    let s = *self.a.add(r.wrapping_mul(self.rs).wrapping_add(p.wrapping_mul(self.cs)));
                    let s16 = _mm512_set1_ps(s);
                    for (x, &y) in acc[r].iter_mut().zip(&bv) {
                        *x = _mm512_fmadd_ps(s16, y, *x);
                    }
                    let s8 = _mm256_set1_ps(s);
                    for (x, &y) in acc_half[r].iter_mut().zip(&bh) {
                        *x = _mm256_fmadd_ps(s8, y, *x);
                    }
                }
            }
            for r in 0..R {
                for (v, &x) in acc[r].iter().enumerate() {
                    _mm512_mask_storeu_ps(out.add(r.wrapping_mul(self.n).wrapping_add(v * LANES)), masks[v], x);
                }
                for &x in &acc_half[r] {
                    _mm256_mask_storeu_ps(out.add(r.wrapping_mul(self.n).wrapping_add(tail)), half_mask, x);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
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
