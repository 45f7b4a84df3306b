//! The U-Net's layers as GEMMs and fused passes, forward and backward, on row-major activations
//! `(samples·steps) × channels` (one row per plan step, channels contiguous).
//!
//! - Convolutions: `cols = im2col(x)` (rows × live taps·in) then `y = cols · Wmᵀ + b` over the
//!   live columns of `Wm` ([`Conv::live`]: taps that only ever read padding are left out);
//!   backward `dWm = dyᵀ · cols` (0 for the dead taps), `dcols = dy · Wm`, `dx = col2im(dcols)`
//!   (scatter-add over the taps).
//!   Transposed convolutions use the same gather with the taps that hit no input left at 0.
//! - GroupNorm + Mish in one pass over per-channel coefficients; FiLM as a broadcast over steps.

use faer::MatRef;

use crate::gemm::{col_sum, gemm, input_grad, linear, rm, rm_mut, weight_grad};
use crate::simd::{
    add_bias, add_col_sq_devs, add_col_sums, affine_mish, affine_mish_out, mish, mish_grad,
    scale_shift_rows, shift_rows,
};

use super::layout::{Conv, Lin, Norm};

/// PyTorch's GroupNorm ε.
pub const GN_EPS: f32 = 1e-5;

/// Gathers the live taps ([`Conv::live`]) of every output step: `cols` ((b·t_out) × live·in)
/// from `x` ((b·t_in) × in), one copy per run of consecutive taps ([`Conv::runs`]). Padding taps
/// are **not written**: `cols` must be a buffer used by this convolution only and allocated
/// zeroed, so those columns hold 0 from the start (why: at the short horizons of these plans most
/// output steps touch the padding, and re-zeroing it cost more than the copies).
pub fn im2col(conv: &Conv, x: &[f32], samples: usize, cols: &mut [f32]) {
    let (ci, lo) = (conv.inp, conv.live.start);
    let w = conv.cols();
    for s in 0..samples {
        let xs = &x[s * conv.t_in * ci..(s + 1) * conv.t_in * ci];
        let cs = &mut cols[s * conv.t_out * w..(s + 1) * conv.t_out * w];
        for (row, runs) in cs.chunks_exact_mut(w).zip(&conv.runs) {
            for &(q, src, n) in runs {
                row[(q - lo) * ci..(q - lo + n) * ci]
                    .copy_from_slice(&xs[src * ci..(src + n) * ci]);
            }
        }
    }
}

/// Scatter-adds `dcols` ((b·t_out) × live·in) back onto the input rows: `dx += col2im(dcols)`
/// (or `=` when not `accumulate`).
pub fn col2im(conv: &Conv, dcols: &[f32], samples: usize, dx: &mut [f32], accumulate: bool) {
    let (ci, taps, w) = (conv.inp, conv.taps, conv.cols());
    let n = samples * conv.t_in * ci;
    if !accumulate {
        dx[..n].iter_mut().for_each(|v| *v = 0.0);
    }
    for s in 0..samples {
        let xs = &mut dx[s * conv.t_in * ci..(s + 1) * conv.t_in * ci];
        let cs = &dcols[s * conv.t_out * w..(s + 1) * conv.t_out * w];
        for (t, row) in cs.chunks_exact(w).enumerate() {
            let srcs = &conv.src[t * taps + conv.live.start..t * taps + conv.live.end];
            for (g, &src) in row.chunks_exact(ci).zip(srcs) {
                if src >= 0 {
                    let i = src as usize * ci;
                    for (d, v) in xs[i..i + ci].iter_mut().zip(g) {
                        *d += *v;
                    }
                }
            }
        }
    }
}

/// The live columns of `Wm`: out × live·in, a column block of the out × taps·in matrix.
fn live_weight<'a>(conv: &Conv, p: &'a [f32]) -> MatRef<'a, f32> {
    rm(&p[conv.w..], conv.out, conv.weight_cols()).subcols(conv.live.start * conv.inp, conv.cols())
}

/// `y = im2col(x) · Wmᵀ + b`; keeps `cols` for the backward pass (a 1×1 convolution reads `x`
/// directly and leaves `cols` untouched: its backward takes `x` as the columns).
pub fn conv_forward(
    conv: &Conv,
    p: &[f32],
    x: &[f32],
    samples: usize,
    cols: &mut [f32],
    y: &mut [f32],
) {
    let rows = samples * conv.t_out;
    let cols: &[f32] = if conv.is_pointwise() {
        x
    } else {
        im2col(conv, x, samples, cols);
        cols
    };
    let y = &mut y[..rows * conv.out];
    gemm(
        rm_mut(y, rows, conv.out),
        false,
        rm(cols, rows, conv.cols()),
        live_weight(conv, p).transpose(),
    );
    add_bias(y, &p[conv.b..conv.b + conv.out]);
}

/// Backward of [`conv_forward`]: parameter gradients into `grads` (overwritten), and the input
/// gradient into `dx` (added when `accumulate`) if given; `cols` is the forward's im2col (the
/// input itself for a 1×1 convolution), `dcols` scratch.
#[allow(clippy::too_many_arguments)]
pub fn conv_backward(
    conv: &Conv,
    p: &[f32],
    cols: &[f32],
    dy: &[f32],
    samples: usize,
    grads: &mut [f32],
    dcols: &mut [f32],
    dx: Option<(&mut [f32], bool)>,
) {
    let rows = samples * conv.t_out;
    let (k, o) = (conv.cols(), conv.out);
    let dy = &dy[..rows * o];
    let dw = &mut grads[conv.w..conv.w + o * conv.weight_cols()];
    if k < conv.weight_cols() {
        // The taps that only read padding get no gradient.
        dw.iter_mut().for_each(|v| *v = 0.0);
    }
    gemm(
        rm_mut(dw, o, conv.weight_cols()).subcols_mut(conv.live.start * conv.inp, k),
        false,
        rm(dy, rows, o).transpose(),
        rm(cols, rows, k),
    );
    col_sum(dy, o, &mut grads[conv.b..conv.b + o]);
    if let Some((dx, accumulate)) = dx {
        gemm(
            rm_mut(dcols, rows, k),
            false,
            rm(dy, rows, o),
            live_weight(conv, p),
        );
        col2im(conv, dcols, samples, dx, accumulate);
    }
}

/// `y = x · Wᵀ + b` for a [`Lin`] over `rows` rows.
pub fn lin_forward(l: &Lin, p: &[f32], x: &[f32], rows: usize, y: &mut [f32]) {
    let y = &mut y[..rows * l.out];
    linear(
        y,
        false,
        &x[..rows * l.inp],
        rows,
        &p[l.w..l.w + l.out * l.inp],
        l.inp,
        l.out,
    );
    add_bias(y, &p[l.b..l.b + l.out]);
}

/// Backward of [`lin_forward`]: parameter gradients into `grads` (overwritten) and `dx` added
/// to (when `accumulate`) or overwritten, if given.
pub fn lin_backward(
    l: &Lin,
    p: &[f32],
    x: &[f32],
    dy: &[f32],
    rows: usize,
    grads: &mut [f32],
    dx: Option<(&mut [f32], bool)>,
) {
    let dy = &dy[..rows * l.out];
    weight_grad(
        &mut grads[l.w..l.w + l.out * l.inp],
        dy,
        &x[..rows * l.inp],
        rows,
        l.inp,
        l.out,
    );
    col_sum(dy, l.out, &mut grads[l.b..l.b + l.out]);
    if let Some((dx, accumulate)) = dx {
        input_grad(
            &mut dx[..rows * l.inp],
            accumulate,
            dy,
            rows,
            &p[l.w..l.w + l.out * l.inp],
            l.inp,
            l.out,
        );
    }
}

/// Per-sample GroupNorm statistics of `x` (samples × t × c): mean and 1/√(var + ε) per
/// (sample, group), two-pass (mean, then squared deviations) so that a large mean does not
/// cancel the variance. Both passes run along the contiguous channel rows (vectorised, also
/// when a group has only a few channels: the second pass subtracts a per-channel copy of the
/// group means); `acc` is scratch of 2c.
#[allow(clippy::too_many_arguments)]
pub fn group_stats(
    x: &[f32],
    samples: usize,
    t: usize,
    c: usize,
    groups: usize,
    mean: &mut [f32],
    rstd: &mut [f32],
    acc: &mut [f32],
) {
    let cg = c / groups;
    let n = (t * cg) as f32;
    let (acc, mrow) = acc[..2 * c].split_at_mut(c);
    for s in 0..samples {
        let xs = &x[s * t * c..(s + 1) * t * c];
        acc.iter_mut().for_each(|v| *v = 0.0);
        add_col_sums(acc, xs);
        let mu = &mut mean[s * groups..(s + 1) * groups];
        for (g, m) in mu.iter_mut().enumerate() {
            *m = acc[g * cg..(g + 1) * cg].iter().sum::<f32>() / n;
        }
        for (ch, m) in mrow.iter_mut().enumerate() {
            *m = mu[ch / cg];
        }
        acc.iter_mut().for_each(|v| *v = 0.0);
        add_col_sq_devs(acc, xs, mrow);
        for (g, r) in rstd[s * groups..(s + 1) * groups].iter_mut().enumerate() {
            let var = acc[g * cg..(g + 1) * cg].iter().sum::<f32>() / n;
            *r = 1.0 / (var + GN_EPS).sqrt();
        }
    }
}

/// GroupNorm → affine → Mish: `pre = γ·(x − μ)·rstd + β` (kept when `pre` is given, for the
/// backward pass), `out = Mish(pre)`; statistics into
/// `mean`/`rstd` (samples × groups). `coef` is scratch of 4·c.
#[allow(clippy::too_many_arguments)]
pub fn gn_mish_forward(
    norm: &Norm,
    p: &[f32],
    x: &[f32],
    samples: usize,
    t: usize,
    groups: usize,
    mean: &mut [f32],
    rstd: &mut [f32],
    mut pre: Option<&mut [f32]>,
    out: &mut [f32],
    coef: &mut [f32],
) {
    let c = norm.c;
    let cg = c / groups;
    let (a, rest) = coef[..4 * c].split_at_mut(c);
    let (sh, acc) = rest.split_at_mut(c);
    group_stats(x, samples, t, c, groups, mean, rstd, acc);
    let (gamma, beta) = (&p[norm.g..norm.g + c], &p[norm.b..norm.b + c]);
    for s in 0..samples {
        for ch in 0..c {
            let g = s * groups + ch / cg;
            a[ch] = gamma[ch] * rstd[g];
            sh[ch] = beta[ch] - mean[g] * a[ch];
        }
        let r = s * t * c..(s + 1) * t * c;
        match pre.as_deref_mut() {
            Some(pre) => affine_mish(&x[r.clone()], a, sh, &mut pre[r.clone()], &mut out[r]),
            None => affine_mish_out(&x[r.clone()], a, sh, &mut out[r]),
        }
    }
}

/// Backward of [`gn_mish_forward`]: from `dout` (gradient w.r.t. `out`) to `dx` (overwritten),
/// with γ, β gradients into `grads` (overwritten).
#[allow(clippy::too_many_arguments)]
pub fn gn_mish_backward(
    norm: &Norm,
    p: &[f32],
    x: &[f32],
    pre: &[f32],
    mean: &[f32],
    rstd: &[f32],
    dout: &[f32],
    samples: usize,
    t: usize,
    groups: usize,
    grads: &mut [f32],
    dx: &mut [f32],
) {
    let c = norm.c;
    let cg = c / groups;
    let n = (t * cg) as f32;
    let gamma = &p[norm.g..norm.g + c];
    let len = samples * t * c;
    // dy = dout ⊙ Mish'(pre), kept in dx until the normalisation's backward overwrites it.
    for ((d, g), v) in dx[..len].iter_mut().zip(&dout[..len]).zip(&pre[..len]) {
        *d = *g * mish_grad(*v);
    }
    debug_assert_eq!(norm.b, norm.g + c, "γ and β are adjacent in the layout");
    let (dgamma, dbeta) = grads[norm.g..norm.g + 2 * c].split_at_mut(c);
    dgamma.iter_mut().for_each(|v| *v = 0.0);
    dbeta.iter_mut().for_each(|v| *v = 0.0);
    for s in 0..samples {
        let r = s * t * c..(s + 1) * t * c;
        let (xs, ds) = (&x[r.clone()], &mut dx[r]);
        for g in 0..groups {
            let (mu, rs) = (mean[s * groups + g], rstd[s * groups + g]);
            let chans = g * cg..(g + 1) * cg;
            // Σ dx̂ and Σ dx̂·x̂ over the group, with dx̂ = dy·γ.
            let (mut m1, mut m2) = (0.0f32, 0.0f32);
            for (xr, dr) in xs.chunks_exact(c).zip(ds.chunks_exact(c)) {
                for ch in chans.clone() {
                    let xh = (xr[ch] - mu) * rs;
                    let dy = dr[ch];
                    dgamma[ch] += dy * xh;
                    dbeta[ch] += dy;
                    let dxh = dy * gamma[ch];
                    m1 += dxh;
                    m2 += dxh * xh;
                }
            }
            let (m1, m2) = (m1 / n, m2 / n);
            for (xr, dr) in xs.chunks_exact(c).zip(ds.chunks_exact_mut(c)) {
                for ch in chans.clone() {
                    let xh = (xr[ch] - mu) * rs;
                    dr[ch] = rs * (dr[ch] * gamma[ch] - m1 - xh * m2);
                }
            }
        }
    }
}

/// FiLM: `f[s, τ, c] = scale[s, c]·h[s, τ, c] + bias[s, c]` (`scale` ≡ 1 without `film_scale`),
/// with `emb` rows `[scale | bias]` (or `[bias]`) per sample, or one row shared by every sample
/// when `shared`.
#[allow(clippy::too_many_arguments)]
pub fn film_forward(
    h: &[f32],
    emb: &[f32],
    samples: usize,
    t: usize,
    c: usize,
    film_scale: bool,
    shared: bool,
    f: &mut [f32],
) {
    let w = if film_scale { 2 * c } else { c };
    for s in 0..samples {
        let e = &emb[if shared { 0 } else { s * w }..][..w];
        let r = s * t * c..(s + 1) * t * c;
        if film_scale {
            let (sc, bi) = e.split_at(c);
            scale_shift_rows(&h[r.clone()], sc, bi, &mut f[r]);
        } else {
            shift_rows(&h[r.clone()], e, &mut f[r]);
        }
    }
}

/// Backward of [`film_forward`] (per-sample embeddings only): `dh` (overwritten) and `demb`
/// (samples × width, overwritten).
#[allow(clippy::too_many_arguments)]
pub fn film_backward(
    h: &[f32],
    emb: &[f32],
    df: &[f32],
    samples: usize,
    t: usize,
    c: usize,
    film_scale: bool,
    dh: &mut [f32],
    demb: &mut [f32],
) {
    let w = if film_scale { 2 * c } else { c };
    demb[..samples * w].iter_mut().for_each(|v| *v = 0.0);
    for s in 0..samples {
        let e = &emb[s * w..(s + 1) * w];
        let de = &mut demb[s * w..(s + 1) * w];
        let r = s * t * c..(s + 1) * t * c;
        let rows = h[r.clone()]
            .chunks_exact(c)
            .zip(df[r.clone()].chunks_exact(c));
        for ((hr, dfr), dhr) in rows.zip(dh[r].chunks_exact_mut(c)) {
            if film_scale {
                let (dsc, dbi) = de.split_at_mut(c);
                for ch in 0..c {
                    dsc[ch] += dfr[ch] * hr[ch];
                    dbi[ch] += dfr[ch];
                    dhr[ch] = dfr[ch] * e[ch];
                }
            } else {
                for (d, g) in de.iter_mut().zip(dfr) {
                    *d += *g;
                }
                dhr.copy_from_slice(dfr);
            }
        }
    }
}

/// `out[i] = Mish(x[i])`.
pub fn mish_into(x: &[f32], out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o = mish(*v);
    }
}

/// `g[i] *= Mish'(x[i])`.
pub fn mul_mish_grad(x: &[f32], g: &mut [f32]) {
    for (d, v) in g.iter_mut().zip(x) {
        *d *= mish_grad(*v);
    }
}
