//! Thin wrappers over faer's matmul for row-major f32 blocks, always single-threaded
//! (`Par::Seq`: callers parallelise over row blocks; DESIGN §7 measured `Par::rayon` only paying at
//! batch ≥ 512 and costing 1.4–3× below 32), followed by `vzeroupper`.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::simd::zeroupper;

/// A row-major `rows × cols` view.
pub fn rm(data: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(&data[..rows * cols], rows, cols)
}

/// A mutable row-major `rows × cols` view.
pub fn rm_mut(data: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(&mut data[..rows * cols], rows, cols)
}

/// dst (m × n) = (or +=) lhs (m × k) · rhs (k × n).
pub fn gemm(dst: MatMut<'_, f32>, accumulate: bool, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    matmul(dst, acc, lhs, rhs, 1.0f32, Par::Seq);
    zeroupper();
}

/// Y (rows × out) = (or +=) X (rows × in) · Wᵀ for W out × in row-major (PyTorch layout).
pub fn linear(
    y: &mut [f32],
    accumulate: bool,
    x: &[f32],
    rows: usize,
    w: &[f32],
    inp: usize,
    out: usize,
) {
    gemm(
        rm_mut(y, rows, out),
        accumulate,
        rm(x, rows, inp),
        rm(w, out, inp).transpose(),
    );
}

/// dW (out × in) = dYᵀ (out × rows) · X (rows × in): the weight gradient of [`linear`].
pub fn weight_grad(dw: &mut [f32], dy: &[f32], x: &[f32], rows: usize, inp: usize, out: usize) {
    gemm(
        rm_mut(dw, out, inp),
        false,
        rm(dy, rows, out).transpose(),
        rm(x, rows, inp),
    );
}

/// dX (rows × in) = (or +=) dY (rows × out) · W (out × in): the input gradient of [`linear`].
pub fn input_grad(
    dx: &mut [f32],
    accumulate: bool,
    dy: &[f32],
    rows: usize,
    w: &[f32],
    inp: usize,
    out: usize,
) {
    gemm(
        rm_mut(dx, rows, inp),
        accumulate,
        rm(dy, rows, out),
        rm(w, out, inp),
    );
}

/// out (cols) = Σ over rows of g (rows × cols): a bias gradient.
pub fn col_sum(g: &[f32], cols: usize, out: &mut [f32]) {
    out.iter_mut().for_each(|o| *o = 0.0);
    for row in g.chunks_exact(cols) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += *v;
        }
    }
}
