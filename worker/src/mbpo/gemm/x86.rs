//! The AVX-512 and AVX2 builds of [`super`]'s products: register tiles for the general product,
//! the plain dot products compiled for each width.

use std::arch::x86_64::*;

use super::plain::{dots_plain, Strided, LANES, TILE_ROWS};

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
/// [`super::plain::gemm_plain`] runs, every fused multiply-add loads and stores `C`, and the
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
    unsafe fn run_avx2<const R: usize, const V: usize, const MASKED: bool>(&self, out: *mut f32, masks: [__m256i; V]) {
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
