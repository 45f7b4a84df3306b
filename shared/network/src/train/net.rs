//! The training-side network: forward with a tape of activations, and hand-written backprop, on
//! faer matmuls. Unlike the serving path ([`crate::MlpDenoiser`]) every row carries its own
//! timestep, so the input is the full concatenation z = [x | cond | temb(τ_r)].

use crate::arch::Architecture;
use crate::gemm::{col_sum, gemm, linear, rm, rm_mut, weight_grad};
use crate::simd::{add_bias, bias_act_split, mul_act_grad, residual_bias_act};
use crate::weights::Weights;

/// Activations of one batch of `capacity` rows (all row-major, rows × width).
#[derive(Debug)]
pub struct Tape {
    capacity: usize,
    /// Input z, rows × in_dim (filled by the caller through [`Tape::input_mut`]).
    z: Vec<f32>,
    /// Residual stream before block b (b = 0..blocks) and after the last one (b = blocks).
    pre: Vec<Vec<f32>>,
    /// SiLU(pre[b]).
    act: Vec<Vec<f32>>,
    /// Inner pre-activation of block b.
    upre: Vec<Vec<f32>>,
    /// SiLU(upre[b]).
    uact: Vec<Vec<f32>>,
    /// Output ε̂, rows × x_dim.
    y: Vec<f32>,
    /// Backward scratch, rows × hidden.
    g: Vec<f32>,
    gu: Vec<f32>,
    ga: Vec<f32>,
}

impl Tape {
    pub fn new(arch: &Architecture, capacity: usize) -> Self {
        let n = capacity * arch.hidden;
        let hv = || vec![0.0f32; n];
        Self {
            capacity,
            z: vec![0.0; capacity * arch.in_dim()],
            pre: (0..=arch.blocks).map(|_| hv()).collect(),
            act: (0..=arch.blocks).map(|_| hv()).collect(),
            upre: (0..arch.blocks).map(|_| hv()).collect(),
            uact: (0..arch.blocks).map(|_| hv()).collect(),
            y: vec![0.0; capacity * arch.x_dim],
            g: hv(),
            gu: hv(),
            ga: hv(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The input block z (capacity × in_dim) to fill before [`forward`].
    pub fn input_mut(&mut self) -> &mut [f32] {
        &mut self.z
    }

    /// The output ε̂ of the last [`forward`] (rows × x_dim for its `rows`).
    pub fn output(&self) -> &[f32] {
        &self.y
    }
}

/// Forward pass of the first `rows` rows of `tape.z`, recording activations; ε̂ in `tape.y`.
pub fn forward(arch: &Architecture, w: &Weights, tape: &mut Tape, rows: usize) {
    let (hd, ind, xd) = (arch.hidden, arch.in_dim(), arch.x_dim);
    let n = rows * hd;
    let input = w.input();
    linear(
        &mut tape.pre[0],
        false,
        &tape.z,
        rows,
        &input.weight,
        ind,
        hd,
    );
    bias_act_split(
        &mut tape.pre[0][..n],
        &input.bias,
        &mut tape.act[0][..n],
        arch.activation,
    );
    for b in 0..arch.blocks {
        let (fc1, fc2) = w.block(b);
        linear(
            &mut tape.upre[b],
            false,
            &tape.act[b],
            rows,
            &fc1.weight,
            hd,
            hd,
        );
        bias_act_split(
            &mut tape.upre[b][..n],
            &fc1.bias,
            &mut tape.uact[b][..n],
            arch.activation,
        );
        // pre[b+1] = uact·W_2ᵀ, then pre[b+1] += pre[b] + b_2 and act = SiLU in one pass.
        let (lo, hi) = tape.pre.split_at_mut(b + 1);
        linear(&mut hi[0], false, &tape.uact[b], rows, &fc2.weight, hd, hd);
        residual_bias_act(
            &mut hi[0][..n],
            &lo[b][..n],
            &fc2.bias,
            &mut tape.act[b + 1][..n],
            arch.activation,
        );
    }
    let out = w.output();
    let last = &tape.act[arch.blocks];
    linear(&mut tape.y, false, last, rows, &out.weight, hd, xd);
    add_bias(&mut tape.y[..rows * xd], &out.bias);
}

/// Backprop of the last [`forward`] with output gradient `dy` (rows × x_dim) into `grads`
/// (overwritten; same layout as the weights).
pub fn backward(
    arch: &Architecture,
    w: &Weights,
    tape: &mut Tape,
    rows: usize,
    dy: &[f32],
    grads: &mut Weights,
) {
    let (hd, ind, xd, nb) = (arch.hidden, arch.in_dim(), arch.x_dim, arch.blocks);
    let n = rows * hd;
    let dy = &dy[..rows * xd];
    let last = grads.layers.len() - 1;
    {
        let go = &mut grads.layers[last];
        weight_grad(&mut go.weight, dy, &tape.act[nb], rows, hd, xd);
        col_sum(dy, xd, &mut go.bias);
    }
    // g = dL/dpre[nb] = (dy·W_out) ⊙ σ'(pre[nb]).
    gemm(
        rm_mut(&mut tape.g, rows, hd),
        false,
        rm(dy, rows, xd),
        rm(&w.output().weight, xd, hd),
    );
    mul_act_grad(&tape.pre[nb][..n], &mut tape.g[..n], arch.activation);
    for b in (0..nb).rev() {
        let (fc1, fc2) = w.block(b);
        // pre[b+1] = pre[b] + SiLU(upre[b])·W_2ᵀ + b_2,  upre[b] = σ(pre[b])·W_1ᵀ + b_1.
        {
            let g2 = &mut grads.layers[2 + 2 * b];
            weight_grad(&mut g2.weight, &tape.g[..n], &tape.uact[b], rows, hd, hd);
            col_sum(&tape.g[..n], hd, &mut g2.bias);
        }
        gemm(
            rm_mut(&mut tape.gu, rows, hd),
            false,
            rm(&tape.g, rows, hd),
            rm(&fc2.weight, hd, hd),
        );
        mul_act_grad(&tape.upre[b][..n], &mut tape.gu[..n], arch.activation);
        {
            let g1 = &mut grads.layers[1 + 2 * b];
            weight_grad(&mut g1.weight, &tape.gu[..n], &tape.act[b], rows, hd, hd);
            col_sum(&tape.gu[..n], hd, &mut g1.bias);
        }
        gemm(
            rm_mut(&mut tape.ga, rows, hd),
            false,
            rm(&tape.gu, rows, hd),
            rm(&fc1.weight, hd, hd),
        );
        mul_act_grad(&tape.pre[b][..n], &mut tape.ga[..n], arch.activation);
        for (g, a) in tape.g[..n].iter_mut().zip(&tape.ga[..n]) {
            *g += *a;
        }
    }
    let gi = &mut grads.layers[0];
    weight_grad(&mut gi.weight, &tape.g[..n], &tape.z, rows, ind, hd);
    col_sum(&tape.g[..n], hd, &mut gi.bias);
}

/// Weighted MSE between `tape.y` and `target` (rows × x_dim) with per-coordinate `weights`
/// (see [`super::weighted_mse`]); writes dL/dy into `dy` when given.
pub fn mse(
    arch: &Architecture,
    tape: &Tape,
    rows: usize,
    target: &[f32],
    weights: &[f32],
    dy: Option<&mut [f32]>,
) -> f64 {
    let n = rows * arch.x_dim;
    super::weighted_mse(&tape.y[..n], &target[..n], weights, dy.map(|d| &mut d[..n]))
}
