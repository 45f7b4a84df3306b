//! Fused, vectorised bias + activation passes over row-major blocks (rows × cols), and the
//! `vzeroupper` issued after faer's matmuls.
//!
//! Why it looks like this (DESIGN §7, re-measured by `jm2d-sim bench planner`): a libm `expf`
//! SiLU is scalar and, right after faer's AVX-512 kernels left the upper register state dirty,
//! each SSE-encoded `expf` paid an AVX→SSE transition (~200–345 ns instead of ~4 ns). Here the
//! activation uses a polynomial exp made of plain f32 arithmetic and bit casts only, so LLVM
//! vectorises the loop; the loop bodies are compiled three times (AVX-512F, AVX2+FMA, baseline
//! SSE2) and picked at run time, and [`zeroupper`] cleans the upper state after every matmul
//! so that any SSE code that follows (ours or the caller's) pays no transition.

use crate::arch::Activation;

/// How a kernel forms a·b + c: [`Fused`] (one rounding: the FMA instruction, in the AVX2+FMA and
/// AVX-512 builds of each kernel) or [`Separate`] (a product and a sum, in the baseline build,
/// where `mul_add` would be a slow software call). Why it matters: the activation passes are
/// bound by their arithmetic, and FMA cuts the polynomial exp's instruction count by a third.
pub trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

/// One rounding (FMA).
#[derive(Debug)]
pub struct Fused;
/// Two roundings (multiply, then add).
#[derive(Debug)]
pub struct Separate;

impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl MulAdd for Separate {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// e^y for y ∈ [−87.3, 88.3] (inputs are clamped to that range; the callers only use e^{−x} inside
/// σ(x), where the clamp changes σ by < 1e−38), relative error ≈ 2e−7 (Cephes `expf` polynomial).
/// Written without `as` casts or branches so that it vectorises: n = round(y·log2 e) by the
/// 1.5·2²³ magic constant, 2ⁿ by shifting the magic sum's low bits into the exponent field.
#[inline(always)]
fn exp_poly<M: MulAdd>(y: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³ + 127: adding it rounds to an integer and leaves n + 127 in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0 + 127.0;
    let y = y.clamp(-87.3, 88.3);
    let t = M::mul_add(y, LOG2E, MAGIC);
    let n = t - MAGIC;
    let r = M::mul_add(-n, LN2_LO, M::mul_add(-n, LN2_HI, y));
    let mut p = 1.987_569_2e-4f32;
    p = M::mul_add(p, r, 1.398_2e-3);
    p = M::mul_add(p, r, 8.333_452e-3);
    p = M::mul_add(p, r, 4.166_579_6e-2);
    p = M::mul_add(p, r, 0.166_666_65);
    p = M::mul_add(p, r, 0.5);
    let er = M::mul_add(p * r, r, r) + 1.0;
    // (n + 127) sits in bits 0..22 of t; shifting by 23 drops the magic's own exponent bits.
    er * f32::from_bits(t.to_bits() << 23)
}

/// σ(v) = 1/(1 + e^{−v}).
#[inline(always)]
fn sigmoid<M: MulAdd>(v: f32) -> f32 {
    1.0 / (1.0 + exp_poly::<M>(-v))
}

/// SiLU(v) = v·σ(v) = v/(1 + e^{−v}) (one division).
#[inline(always)]
fn silu_with<M: MulAdd>(v: f32) -> f32 {
    v / (1.0 + exp_poly::<M>(-v))
}

/// d SiLU / dv = σ(v)·(1 + v·(1 − σ(v))).
#[inline(always)]
fn silu_grad_with<M: MulAdd>(v: f32) -> f32 {
    let s = sigmoid::<M>(v);
    s * M::mul_add(v, 1.0 - s, 1.0)
}

/// Mish(v) = v·tanh(softplus(v)) with one exp: for e = eᵛ and n = e(e + 2),
/// tanh(ln(1 + e)) = n/(n + 2). Above v = 20 Mish(v) = v to f32 precision (and e² would overflow).
#[inline(always)]
fn mish_with<M: MulAdd>(v: f32) -> f32 {
    let e = exp_poly::<M>(v.min(20.0));
    let n = e * (e + 2.0);
    let m = v * n / (n + 2.0);
    if v > 20.0 { v } else { m }
}

/// d Mish / dv = tanh(sp) + v·(1 − tanh²(sp))·σ(v), sp = softplus(v).
#[inline(always)]
fn mish_grad_with<M: MulAdd>(v: f32) -> f32 {
    let e = exp_poly::<M>(v.min(20.0));
    let n = e * (e + 2.0);
    let w = n / (n + 2.0);
    let g = M::mul_add(v * (1.0 - w * w), e / (1.0 + e), w);
    if v > 20.0 { 1.0 } else { g }
}

/// SiLU(v) = v·σ(v) (scalar, [`Separate`] arithmetic; the vector kernels below use FMA where the
/// CPU has it, so they may differ from this in the last bit).
#[inline(always)]
pub fn silu(v: f32) -> f32 {
    silu_with::<Separate>(v)
}

/// d SiLU / dv (scalar, see [`silu`]).
#[inline(always)]
pub fn silu_grad(v: f32) -> f32 {
    silu_grad_with::<Separate>(v)
}

/// Mish(v) (scalar, see [`silu`]).
#[inline(always)]
pub fn mish(v: f32) -> f32 {
    mish_with::<Separate>(v)
}

/// d Mish / dv (scalar, see [`silu`]).
#[inline(always)]
pub fn mish_grad(v: f32) -> f32 {
    mish_grad_with::<Separate>(v)
}

/// An elementwise nonlinearity with its derivative, monomorphised into the loops below.
trait Act {
    fn f<M: MulAdd>(v: f32) -> f32;
    fn grad<M: MulAdd>(v: f32) -> f32;
}

struct SiluAct;
struct MishAct;

impl Act for SiluAct {
    #[inline(always)]
    fn f<M: MulAdd>(v: f32) -> f32 {
        silu_with::<M>(v)
    }
    #[inline(always)]
    fn grad<M: MulAdd>(v: f32) -> f32 {
        silu_grad_with::<M>(v)
    }
}

impl Act for MishAct {
    #[inline(always)]
    fn f<M: MulAdd>(v: f32) -> f32 {
        mish_with::<M>(v)
    }
    #[inline(always)]
    fn grad<M: MulAdd>(v: f32) -> f32 {
        mish_grad_with::<M>(v)
    }
}

/// Calls the generic kernel `$k` monomorphised for `$act`.
macro_rules! by_act {
    ($act:expr, $m:ty, $k:ident ($($arg:expr),*)) => {
        match $act {
            Activation::Silu => $k::<SiluAct, $m>($($arg),*),
            Activation::Mish => $k::<MishAct, $m>($($arg),*),
        }
    };
}

#[inline(always)]
fn g_bias_act<A: Act, M: MulAdd>(buf: &mut [f32], bias: &[f32]) {
    for row in buf.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = A::f::<M>(*v + *b);
        }
    }
}

#[inline(always)]
fn g_bias_act_split<A: Act, M: MulAdd>(pre: &mut [f32], bias: &[f32], act: &mut [f32]) {
    let c = bias.len();
    for (p, a) in pre.chunks_exact_mut(c).zip(act.chunks_exact_mut(c)) {
        for ((p, a), b) in p.iter_mut().zip(a.iter_mut()).zip(bias) {
            let v = *p + *b;
            *p = v;
            *a = A::f::<M>(v);
        }
    }
}

#[inline(always)]
fn g_residual_bias_act<A: Act, M: MulAdd>(
    pre: &mut [f32],
    resid: &[f32],
    bias: &[f32],
    act: &mut [f32],
) {
    let c = bias.len();
    let rows = pre.chunks_exact_mut(c).zip(resid.chunks_exact(c));
    for ((p, r), a) in rows.zip(act.chunks_exact_mut(c)) {
        for (((p, r), a), b) in p.iter_mut().zip(r).zip(a.iter_mut()).zip(bias) {
            let v = *p + *r + *b;
            *p = v;
            *a = A::f::<M>(v);
        }
    }
}

#[inline(always)]
fn g_mul_act_grad<A: Act, M: MulAdd>(pre: &[f32], grad: &mut [f32]) {
    for (g, p) in grad.iter_mut().zip(pre) {
        *g *= A::grad::<M>(*p);
    }
}

#[inline(always)]
fn k_bias_act<M: MulAdd>(buf: &mut [f32], bias: &[f32], act: Activation) {
    by_act!(act, M, g_bias_act(buf, bias))
}

#[inline(always)]
fn k_bias_act_split<M: MulAdd>(pre: &mut [f32], bias: &[f32], out: &mut [f32], act: Activation) {
    by_act!(act, M, g_bias_act_split(pre, bias, out))
}

#[inline(always)]
fn k_residual_bias_act<M: MulAdd>(
    pre: &mut [f32],
    resid: &[f32],
    bias: &[f32],
    out: &mut [f32],
    act: Activation,
) {
    by_act!(act, M, g_residual_bias_act(pre, resid, bias, out))
}

#[inline(always)]
fn k_mul_act_grad<M: MulAdd>(pre: &[f32], grad: &mut [f32], act: Activation) {
    by_act!(act, M, g_mul_act_grad(pre, grad))
}

#[inline(always)]
fn k_bias_silu<M: MulAdd>(buf: &mut [f32], bias: &[f32]) {
    for row in buf.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = silu_with::<M>(*v + *b);
        }
    }
}

#[inline(always)]
fn k_bias_silu_split<M: MulAdd>(pre: &mut [f32], bias: &[f32], act: &mut [f32]) {
    let c = bias.len();
    for (p, a) in pre.chunks_exact_mut(c).zip(act.chunks_exact_mut(c)) {
        for ((p, a), b) in p.iter_mut().zip(a.iter_mut()).zip(bias) {
            let v = *p + *b;
            *p = v;
            *a = silu_with::<M>(v);
        }
    }
}

#[inline(always)]
fn k_add_bias(buf: &mut [f32], bias: &[f32]) {
    for row in buf.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += *b;
        }
    }
}

#[inline(always)]
fn k_mul_silu_grad<M: MulAdd>(pre: &[f32], grad: &mut [f32]) {
    for (g, p) in grad.iter_mut().zip(pre) {
        *g *= silu_grad_with::<M>(*p);
    }
}

#[inline(always)]
fn k_silu<M: MulAdd>(pre: &[f32], act: &mut [f32]) {
    for (a, p) in act.iter_mut().zip(pre) {
        *a = silu_with::<M>(*p);
    }
}

#[inline(always)]
fn k_residual_bias_silu<M: MulAdd>(pre: &mut [f32], resid: &[f32], bias: &[f32], act: &mut [f32]) {
    let c = bias.len();
    let rows = pre.chunks_exact_mut(c).zip(resid.chunks_exact(c));
    for ((p, r), a) in rows.zip(act.chunks_exact_mut(c)) {
        for (((p, r), a), b) in p.iter_mut().zip(r).zip(a.iter_mut()).zip(bias) {
            let v = *p + *r + *b;
            *p = v;
            *a = silu_with::<M>(v);
        }
    }
}

/// Coefficients of one fused AdamW + EMA update (see [`adamw_ema`]).
#[derive(Debug, Clone, Copy)]
pub struct AdamCoeffs {
    pub beta1: f32,
    pub beta2: f32,
    /// 1/(1 − β₁ᵗ) and 1/(1 − β₂ᵗ).
    pub c1: f32,
    pub c2: f32,
    pub lr: f32,
    pub eps: f32,
    /// 1 − lr·λ (1 for tensors without weight decay).
    pub decay: f32,
    /// EMA decay d: ema ← d·ema + (1 − d)·p.
    pub ema: f32,
}

#[inline(always)]
fn k_adamw_ema(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    e: &mut [f32],
    k: &AdamCoeffs,
) {
    let n = p.len();
    let (g, m, v, e) = (&g[..n], &mut m[..n], &mut v[..n], &mut e[..n]);
    for i in 0..n {
        let gi = g[i];
        let mi = k.beta1 * m[i] + (1.0 - k.beta1) * gi;
        let vi = k.beta2 * v[i] + (1.0 - k.beta2) * gi * gi;
        m[i] = mi;
        v[i] = vi;
        let pi = p[i] * k.decay - k.lr * (mi * k.c1) / ((vi * k.c2).sqrt() + k.eps);
        p[i] = pi;
        e[i] = k.ema * e[i] + (1.0 - k.ema) * pi;
    }
}

/// Defines a public dispatcher `$name` over the generic body `$body`, compiled for AVX-512F and
/// AVX2+FMA (with [`Fused`] multiply-adds) and for the baseline (with [`Separate`] ones).
macro_rules! dispatch {
    ($(#[$doc:meta])* $name:ident => $body:ident ($($arg:ident : $ty:ty),*)) => {
        dispatch!(@emit $(#[$doc])* $name => [$body::<Fused>, $body::<Separate>] ($($arg: $ty),*));
    };
    // A body without multiply-adds to choose (not generic over `MulAdd`).
    ($(#[$doc:meta])* plain $name:ident => $body:ident ($($arg:ident : $ty:ty),*)) => {
        dispatch!(@emit $(#[$doc])* $name => [$body, $body] ($($arg: $ty),*));
    };
    (@emit $(#[$doc:meta])* $name:ident => [$fused:path, $separate:path] ($($arg:ident : $ty:ty),*)) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) { $fused($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { $fused($($arg),*) }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $separate($($arg),*)
        }
    };
}

dispatch!(
    /// `buf[r, c] = SiLU(buf[r, c] + bias[c])` for a row-major block with `bias.len()` columns.
    bias_silu => k_bias_silu(buf: &mut [f32], bias: &[f32])
);
dispatch!(
    /// `pre[r, c] += bias[c]; act[r, c] = SiLU(pre[r, c])` (keeps the pre-activation).
    bias_silu_split => k_bias_silu_split(pre: &mut [f32], bias: &[f32], act: &mut [f32])
);
dispatch!(
    /// `buf[r, c] += bias[c]`.
    plain add_bias => k_add_bias(buf: &mut [f32], bias: &[f32])
);
dispatch!(
    /// `grad[i] *= SiLU'(pre[i])` (backprop through the activation).
    mul_silu_grad => k_mul_silu_grad(pre: &[f32], grad: &mut [f32])
);
dispatch!(
    /// `act[i] = SiLU(pre[i])`.
    silu_into => k_silu(pre: &[f32], act: &mut [f32])
);

dispatch!(
    /// `pre[r, c] += resid[r, c] + bias[c]; act[r, c] = SiLU(pre[r, c])` (a residual block's end).
    residual_bias_silu => k_residual_bias_silu(pre: &mut [f32], resid: &[f32], bias: &[f32], act: &mut [f32])
);
dispatch!(
    /// One AdamW step of parameters `p` with gradient `g` and moments `m`, `v` (PyTorch AdamW:
    /// p ← p·decay − lr·m̂/(√v̂ + ε)), followed by the EMA update of `e` towards the new `p`.
    plain adamw_ema => k_adamw_ema(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], e: &mut [f32], k: &AdamCoeffs)
);

dispatch!(
    /// `buf[r, c] = act(buf[r, c] + bias[c])` for a row-major block with `bias.len()` columns.
    bias_act => k_bias_act(buf: &mut [f32], bias: &[f32], act: Activation)
);
dispatch!(
    /// `pre[r, c] += bias[c]; out[r, c] = act(pre[r, c])` (keeps the pre-activation).
    bias_act_split => k_bias_act_split(pre: &mut [f32], bias: &[f32], out: &mut [f32], act: Activation)
);
dispatch!(
    /// `pre[r, c] += resid[r, c] + bias[c]; out[r, c] = act(pre[r, c])` (a residual block's end).
    residual_bias_act => k_residual_bias_act(pre: &mut [f32], resid: &[f32], bias: &[f32], out: &mut [f32], act: Activation)
);
dispatch!(
    /// `grad[i] *= act'(pre[i])` (backprop through the activation).
    mul_act_grad => k_mul_act_grad(pre: &[f32], grad: &mut [f32], act: Activation)
);

#[inline(always)]
fn k_affine_mish<M: MulAdd>(x: &[f32], a: &[f32], s: &[f32], pre: &mut [f32], out: &mut [f32]) {
    let c = a.len();
    let rows = x.chunks_exact(c).zip(pre.chunks_exact_mut(c));
    for ((x, p), o) in rows.zip(out.chunks_exact_mut(c)) {
        for ((((x, p), o), a), s) in x.iter().zip(p.iter_mut()).zip(o.iter_mut()).zip(a).zip(s) {
            let v = *a * *x + *s;
            *p = v;
            *o = mish_with::<M>(v);
        }
    }
}

#[inline(always)]
fn k_affine_mish_out<M: MulAdd>(x: &[f32], a: &[f32], s: &[f32], out: &mut [f32]) {
    let c = a.len();
    for (x, o) in x.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
        for (((x, o), a), s) in x.iter().zip(o.iter_mut()).zip(a).zip(s) {
            *o = mish_with::<M>(*a * *x + *s);
        }
    }
}

dispatch!(
    /// [`affine_mish`] without keeping the pre-activation (the serving path, which never runs
    /// a backward pass): the same arithmetic, one output stream fewer.
    affine_mish_out => k_affine_mish_out(x: &[f32], a: &[f32], s: &[f32], out: &mut [f32])
);

dispatch!(
    /// `pre[r, c] = a[c]·x[r, c] + s[c]; out[r, c] = Mish(pre[r, c])` (GroupNorm's normalise +
    /// affine folded into per-channel a, s, then the activation, in one pass).
    affine_mish => k_affine_mish(x: &[f32], a: &[f32], s: &[f32], pre: &mut [f32], out: &mut [f32])
);

#[inline(always)]
fn k_add_col_sums(acc: &mut [f32], x: &[f32]) {
    for row in x.chunks_exact(acc.len()) {
        for (a, v) in acc.iter_mut().zip(row) {
            *a += *v;
        }
    }
}

#[inline(always)]
fn k_add_col_sq_devs(acc: &mut [f32], x: &[f32], mean: &[f32]) {
    for row in x.chunks_exact(acc.len()) {
        for ((a, v), m) in acc.iter_mut().zip(row).zip(mean) {
            let d = *v - *m;
            *a += d * d;
        }
    }
}

#[inline(always)]
fn k_scale_shift_rows(h: &[f32], scale: &[f32], bias: &[f32], f: &mut [f32]) {
    let c = scale.len();
    for (hr, fr) in h.chunks_exact(c).zip(f.chunks_exact_mut(c)) {
        for (((o, v), a), b) in fr.iter_mut().zip(hr).zip(scale).zip(bias) {
            *o = *a * *v + *b;
        }
    }
}

#[inline(always)]
fn k_shift_rows(h: &[f32], bias: &[f32], f: &mut [f32]) {
    for (hr, fr) in h
        .chunks_exact(bias.len())
        .zip(f.chunks_exact_mut(bias.len()))
    {
        for ((o, v), b) in fr.iter_mut().zip(hr).zip(bias) {
            *o = *v + *b;
        }
    }
}

dispatch!(
    /// `acc[c] += Σ_r x[r, c]` for a row-major block with `acc.len()` columns (rows in order, so
    /// the same sums as the scalar loop).
    plain add_col_sums => k_add_col_sums(acc: &mut [f32], x: &[f32])
);
dispatch!(
    /// `acc[c] += Σ_r (x[r, c] − mean[c])²` (GroupNorm's second statistics pass).
    plain add_col_sq_devs => k_add_col_sq_devs(acc: &mut [f32], x: &[f32], mean: &[f32])
);
dispatch!(
    /// `f[r, c] = scale[c]·h[r, c] + bias[c]` (FiLM; multiply then add, not fused).
    plain scale_shift_rows => k_scale_shift_rows(h: &[f32], scale: &[f32], bias: &[f32], f: &mut [f32])
);
dispatch!(
    /// `f[r, c] = h[r, c] + bias[c]` (FiLM without a scale).
    plain shift_rows => k_shift_rows(h: &[f32], bias: &[f32], f: &mut [f32])
);

/// Clears the upper halves of the vector registers (`vzeroupper`) if the CPU has AVX: call after
/// faer kernels so that SSE-encoded code that follows pays no AVX→SSE transition.
#[inline]
pub fn zeroupper() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked just above); vzeroupper has no other effect
            // than zeroing the upper lanes, which no live Rust value occupies across this call.
            unsafe { std::arch::x86_64::_mm256_zeroupper() };
        }
    }
}

/// The libm reference SiLU, used by tests and by the benchmark's "scalar" comparison.
pub fn silu_libm(v: f32) -> f32 {
    v / (1.0 + (-v).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly_exp_matches_libm() {
        let mut worst = 0.0f64;
        let mut y = -87.0f32;
        while y < 88.0 {
            for got in [exp_poly::<Separate>(y), exp_poly::<Fused>(y)] {
                let rel = ((got as f64) - (y as f64).exp()).abs() / (y as f64).exp();
                worst = worst.max(rel);
            }
            y += 0.0137;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
    }

    #[test]
    fn fused_kernels_match_scalar_reference() {
        let cols = 37;
        let bias: Vec<f32> = (0..cols).map(|c| c as f32 * 0.1 - 2.0).collect();
        let pre: Vec<f32> = (0..cols * 5)
            .map(|i| ((i * 7919) % 200) as f32 * 0.15 - 15.0)
            .collect();
        let mut a = pre.clone();
        bias_silu(&mut a, &bias);
        let mut p = pre.clone();
        let mut b = vec![0.0; pre.len()];
        bias_silu_split(&mut p, &bias, &mut b);
        for i in 0..pre.len() {
            let v = pre[i] + bias[i % cols];
            let want = silu_libm(v);
            assert!((a[i] - want).abs() <= 1e-6 * (1.0 + want.abs()), "{i}");
            assert_eq!(a[i], b[i]);
            assert_eq!(p[i], v);
        }
        let mut g = vec![1.0; pre.len()];
        mul_silu_grad(&pre, &mut g);
        for i in 0..pre.len() {
            let h = 1e-3f64;
            let f = |v: f64| v / (1.0 + (-v).exp());
            let x = pre[i] as f64;
            let fd = (f(x + h) - f(x - h)) / (2.0 * h);
            assert!((g[i] as f64 - fd).abs() < 1e-5, "{i}: {} vs {fd}", g[i]);
        }
        let mish_ref = |v: f64| v * (v.exp().ln_1p()).tanh();
        for &p in &pre {
            let v = p as f64;
            let m = mish(p) as f64;
            assert!(
                (m - mish_ref(v)).abs() < 1e-6 * (1.0 + v.abs()),
                "mish({v}) = {m}"
            );
            let fd = (mish_ref(v + 1e-4) - mish_ref(v - 1e-4)) / 2e-4;
            assert!((mish_grad(p) as f64 - fd).abs() < 1e-4, "mish'({v})");
        }
        for v in [25.0f32, 100.0, -100.0] {
            assert!(mish(v).is_finite() && mish_grad(v).is_finite());
        }
        // NaN propagates (the clamp must not turn NaN into a number).
        let mut n = vec![f32::NAN; cols];
        bias_silu(&mut n, &bias);
        assert!(n.iter().all(|v| v.is_nan()));
    }
}
