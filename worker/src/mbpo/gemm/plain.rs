//! The plain products and the operand type every kernel of [`super`] shares; the leaf both the
//! dispatching module and the x86 kernels import. The plain loops fix the summation order the
//! vector kernels must reproduce bit for bit.

/// A read-only matrix with element `(i, p)` at `data[i·row_stride + p·col_stride]`: a row-major
/// matrix (`col_stride` 1) or the transpose of one (`row_stride` 1).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Strided<'a> {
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

    pub(super) fn last_index(&self) -> usize {
        (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
    }
}

/// Rows of `C` a tile holds; with 32 columns, 16 accumulator registers of AVX-512's 32.
pub(super) const TILE_ROWS: usize = 8;
pub(super) const LANES: usize = 16;

/// One row of `C` at a time, `C`'s row kept in L1 while `B`'s rows stream past; the compiler
/// vectorises the column loop (with the features of the caller it is inlined into).
#[inline(always)]
pub(super) fn gemm_plain(a: Strided<'_>, b: &[f32], n: usize, c: &mut [f32]) {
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

/// [`super::dots`]: per row of `a` and row of `bt`, 16 interleaved partial sums, then a fixed tree.
#[inline(always)]
pub(super) fn dots_plain(a: Strided<'_>, bt: &[f32], n: usize, c: &mut [f32]) {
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
