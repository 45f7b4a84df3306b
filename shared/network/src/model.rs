//! [`MlpDenoiser`]: the serving forward pass (faer matmuls over row blocks, fused activations,
//! pooled workspaces) behind the engine's [`Denoiser`] seam.

use crate::pool::{ScratchPool, check_call};
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

use crate::aligned::AlignedVec;
use crate::arch::Architecture;
use crate::embed::sinusoidal;
use crate::error::{LoadError, NormError};
use crate::gemm::{gemm, rm, rm_mut};
use crate::norm::Normalization;
use crate::planner::check_rows;
use crate::simd::{add_bias, bias_act, bias_act_split};
use crate::weights::Weights;

/// Rows per block of the forward pass: the three hidden-width buffers of a block
/// (3 × 256 × 256 × 4 B = 768 KiB at hidden 256) stay within L2.
pub const BLOCK_ROWS: usize = 256;

/// Scratch of one forward call in flight. Allocated once per concurrent caller and reused.
#[derive(Debug)]
struct Workspace {
    /// Residual stream h, BLOCK_ROWS × hidden.
    h: AlignedVec,
    /// act(h), BLOCK_ROWS × hidden.
    a: AlignedVec,
    /// Inner activation of a block, BLOCK_ROWS × hidden.
    u: AlignedVec,
    /// temb(τ), time_embed_dim.
    temb: Vec<f32>,
    /// b_in + W_in[:, temb]·temb(τ): the input bias with the (row-independent) timestep folded in.
    bias_in: Vec<f32>,
    /// A one-row block as a pair of rows: x (2 × x_dim), cond (2 × cond_dim), ε (2 × x_dim).
    pair: Vec<f32>,
}

impl Workspace {
    fn new(arch: &Architecture) -> Self {
        let n = BLOCK_ROWS * arch.hidden;
        Self {
            h: AlignedVec::zeroed(n),
            a: AlignedVec::zeroed(n),
            u: AlignedVec::zeroed(n),
            temb: vec![0.0; arch.time_embed_dim],
            bias_in: vec![0.0; arch.hidden],
            pair: Vec::new(),
        }
    }
}

/// The serving copies of the weight matrices, transposed to in × out row-major (the trainer and
/// the file keep PyTorch's out × in). Why: faer multiplies a row-major in × out right operand
/// as it is, but repacks an out × in one on every call. Measured at hidden 256 (one thread,
/// rows × 256 · 256 × 256): 64-row blocks 119 → 140 GFLOP/s, 16-row blocks 82 → 113, 128 rows
/// unchanged (136).
#[derive(Debug, Clone)]
struct ServingWeights {
    /// W_in's x columns, x_dim × hidden.
    input_x: AlignedVec,
    /// W_in's cond columns, cond_dim × hidden.
    input_cond: AlignedVec,
    /// (fc1ᵀ, fc2ᵀ) of every residual block, hidden × hidden each.
    blocks: Vec<(AlignedVec, AlignedVec)>,
    /// W_outᵀ, hidden × x_dim.
    output: AlignedVec,
}

/// Columns `first .. first + count` of the row-major `out × inp` matrix `w`, transposed:
/// `count × out` row-major.
fn transposed_columns(w: &[f32], out: usize, inp: usize, first: usize, count: usize) -> AlignedVec {
    let mut t = AlignedVec::zeroed(count * out);
    for o in 0..out {
        for i in 0..count {
            t[i * out + o] = w[o * inp + first + i];
        }
    }
    t
}

impl ServingWeights {
    fn new(arch: &Architecture, weights: &Weights) -> Self {
        let (hd, xd, cd) = (arch.hidden, arch.x_dim, arch.cond_dim);
        let input = weights.input();
        let whole =
            |l: &crate::weights::Linear| transposed_columns(&l.weight, l.out, l.inp, 0, l.inp);
        Self {
            input_x: transposed_columns(&input.weight, hd, arch.in_dim(), 0, xd),
            input_cond: transposed_columns(&input.weight, hd, arch.in_dim(), xd, cd),
            blocks: (0..arch.blocks)
                .map(|b| {
                    let (fc1, fc2) = weights.block(b);
                    (whole(fc1), whole(fc2))
                })
                .collect(),
            output: whole(weights.output()),
        }
    }
}

/// The planner's ε-network ε_θ(x_τ, τ, cond) (see [`Architecture`] for the layers).
///
/// [`Denoiser::predict_eps`] works in *normalised* units (min-max to [−1, 1] per dimension, the
/// statistics stored in the model): use [`MlpDenoiser::normalize_x`] / [`MlpDenoiser::normalize_cond`]
/// on raw inputs and [`MlpDenoiser::denormalize_x`] on sampled plans.
#[derive(Clone)]
pub struct MlpDenoiser {
    arch: Architecture,
    weights: Weights,
    /// `weights` transposed for the serving forward (see [`ServingWeights`]).
    serving: ServingWeights,
    norm: Normalization,
    schedule: NoiseSchedule,
    /// Free workspaces (steady-state calls do not allocate).
    pool: ScratchPool<Workspace>,
}

impl std::fmt::Debug for MlpDenoiser {
    // Not derived: the weights would print hundreds of thousands of floats.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MlpDenoiser")
            .field("arch", &self.arch)
            .field("parameters", &self.arch.parameter_count())
            .field("train_steps", &self.schedule.train_steps())
            .finish_non_exhaustive()
    }
}

impl MlpDenoiser {
    /// Assembles a model, checking every layer shape, finiteness and the normalisation.
    pub fn new(
        arch: Architecture,
        weights: Weights,
        norm: Normalization,
        schedule: NoiseSchedule,
    ) -> Result<Self, LoadError> {
        arch.validate()?;
        norm.validate(arch.x_dim, arch.cond_dim)?;
        let shapes = Weights::shapes(&arch);
        let names = Weights::names(&arch);
        if weights.layers.len() != shapes.len() {
            let name = if weights.layers.len() < shapes.len() {
                format!("{}.weight", names[weights.layers.len()])
            } else {
                format!("layer #{}", shapes.len())
            };
            return Err(if weights.layers.len() < shapes.len() {
                LoadError::MissingTensor { name }
            } else {
                LoadError::UnexpectedTensor { name }
            });
        }
        for ((layer, (inp, out)), name) in weights.layers.iter().zip(&shapes).zip(&names) {
            if layer.inp != *inp || layer.out != *out || layer.weight.len() != inp * out {
                return Err(LoadError::Shape {
                    name: format!("{name}.weight"),
                    expected: vec![*out, *inp],
                    got: vec![layer.out, layer.inp],
                });
            }
            if layer.bias.len() != *out {
                return Err(LoadError::Shape {
                    name: format!("{name}.bias"),
                    expected: vec![*out],
                    got: vec![layer.bias.len()],
                });
            }
            for (suffix, data) in [("weight", &layer.weight), ("bias", &layer.bias)] {
                if let Some(index) = data.iter().position(|v| !v.is_finite()) {
                    return Err(LoadError::NonFinite {
                        name: format!("{name}.{suffix}"),
                        index,
                    });
                }
            }
        }
        let serving = ServingWeights::new(&arch, &weights);
        Ok(Self {
            arch,
            weights,
            serving,
            norm,
            schedule,
            pool: ScratchPool::default(),
        })
    }

    pub fn architecture(&self) -> &Architecture {
        &self.arch
    }

    pub fn weights(&self) -> &Weights {
        &self.weights
    }

    pub fn normalization(&self) -> &Normalization {
        &self.norm
    }

    /// Raw → normalised x rows (rows × x_dim), in place.
    pub fn normalize_x(&self, x: &mut [f32]) -> Result<(), NormError> {
        check_rows("x", x, self.arch.x_dim)?;
        self.norm.x.normalize(x);
        Ok(())
    }

    /// Normalised → raw x rows (rows × x_dim), in place.
    pub fn denormalize_x(&self, x: &mut [f32]) -> Result<(), NormError> {
        check_rows("x", x, self.arch.x_dim)?;
        self.norm.x.denormalize(x);
        Ok(())
    }

    /// Raw → normalised condition rows (rows × cond_dim), in place.
    pub fn normalize_cond(&self, cond: &mut [f32]) -> Result<(), NormError> {
        check_rows("cond", cond, self.arch.cond_dim)?;
        self.norm.cond.normalize(cond);
        Ok(())
    }

    /// Normalised → raw condition rows (rows × cond_dim), in place.
    pub fn denormalize_cond(&self, cond: &mut [f32]) -> Result<(), NormError> {
        check_rows("cond", cond, self.arch.cond_dim)?;
        self.norm.cond.denormalize(cond);
        Ok(())
    }

    /// The forward pass of one block of `rows ≤ BLOCK_ROWS` rows, into `eps` (rows × x_dim).
    fn forward_block(&self, ws: &mut Workspace, x: &[f32], cond: &[f32], eps: &mut [f32]) {
        let a = &self.arch;
        let (hd, xd, cd) = (a.hidden, a.x_dim, a.cond_dim);
        let rows = x.len() / xd;
        let n = rows * hd;
        let (h, act, u) = (&mut ws.h[..n], &mut ws.a[..n], &mut ws.u[..n]);
        let w = &self.serving;
        // h = x·W_in[:, x]ᵀ + cond·W_in[:, cond]ᵀ + bias_in; act = σ(h) (σ: SiLU or Mish).
        gemm(
            rm_mut(h, rows, hd),
            false,
            rm(x, rows, xd),
            rm(&w.input_x, xd, hd),
        );
        if cd > 0 {
            gemm(
                rm_mut(h, rows, hd),
                true,
                rm(cond, rows, cd),
                rm(&w.input_cond, cd, hd),
            );
        }
        bias_act_split(h, &ws.bias_in, act, a.activation);
        for (b, (fc1_t, fc2_t)) in w.blocks.iter().enumerate() {
            let (fc1, fc2) = self.weights.block(b);
            // u = σ(act·W_1ᵀ + b_1); h += u·W_2ᵀ + b_2; act = σ(h).
            gemm(
                rm_mut(u, rows, hd),
                false,
                rm(act, rows, hd),
                rm(fc1_t, hd, hd),
            );
            bias_act(u, &fc1.bias, a.activation);
            gemm(
                rm_mut(h, rows, hd),
                true,
                rm(u, rows, hd),
                rm(fc2_t, hd, hd),
            );
            bias_act_split(h, &fc2.bias, act, a.activation);
        }
        let out = self.weights.output();
        gemm(
            rm_mut(eps, rows, xd),
            false,
            rm(act, rows, hd),
            rm(&w.output, hd, xd),
        );
        add_bias(eps, &out.bias);
    }

    /// Folds temb(τ) into the input bias: bias_in = b_in + W_in[:, temb]·temb(τ).
    fn prepare_timestep(&self, ws: &mut Workspace, timestep: usize) {
        let a = &self.arch;
        sinusoidal(timestep, &mut ws.temb);
        let off = a.x_dim + a.cond_dim;
        let input = self.weights.input();
        for (o, b) in ws.bias_in.iter_mut().enumerate() {
            let row = &input.weight[o * a.in_dim() + off..(o + 1) * a.in_dim()];
            // f64 accumulation: this is done once per call, and keeps the fold from adding
            // rounding the trainer's concatenated input does not have.
            let dot: f64 = row
                .iter()
                .zip(&ws.temb)
                .map(|(w, t)| *w as f64 * *t as f64)
                .sum();
            *b = (input.bias[o] as f64 + dot) as f32;
        }
    }

    fn take_workspace(&self) -> Workspace {
        self.pool.take(|| Workspace::new(&self.arch))
    }

    fn return_workspace(&self, ws: Workspace) {
        self.pool.give(ws);
    }
}

impl Denoiser for MlpDenoiser {
    fn x_dim(&self) -> usize {
        self.arch.x_dim
    }

    fn flops_per_row(&self) -> Option<f64> {
        Some(self.arch.serve_flops_per_row())
    }

    fn cond_dim(&self) -> usize {
        self.arch.cond_dim
    }

    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    /// ε̂ for normalised `x` (rows × x_dim) and `cond` (rows × cond_dim) at `level.timestep`.
    /// `level.alpha_bar` is not used: the network is conditioned on the timestep.
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        let rows = check_call(self, level, x, cond, eps)?;
        if rows == 0 {
            return Ok(());
        }
        let (xd, cd) = (self.arch.x_dim, self.arch.cond_dim);
        let mut ws = self.take_workspace();
        self.prepare_timestep(&mut ws, level.timestep);
        let mut start = 0;
        while start < rows {
            let end = (start + BLOCK_ROWS).min(rows);
            if end - start == 1 {
                // faer multiplies a single row by a different kernel (another summation
                // order): the row goes through as a pair with a copy of itself, so that its
                // result is bitwise the one it gets inside any larger block.
                let mut pair = std::mem::take(&mut ws.pair);
                pair.clear();
                for _ in 0..2 {
                    pair.extend_from_slice(&x[start * xd..end * xd]);
                }
                for _ in 0..2 {
                    pair.extend_from_slice(&cond[start * cd..end * cd]);
                }
                pair.resize(4 * xd + 2 * cd, 0.0);
                let (px, rest) = pair.split_at_mut(2 * xd);
                let (pc, pe) = rest.split_at_mut(2 * cd);
                self.forward_block(&mut ws, px, pc, pe);
                eps[start * xd..end * xd].copy_from_slice(&pe[..xd]);
                ws.pair = pair;
            } else {
                self.forward_block(
                    &mut ws,
                    &x[start * xd..end * xd],
                    &cond[start * cd..end * cd],
                    &mut eps[start * xd..end * xd],
                );
            }
            start = end;
        }
        self.return_workspace(ws);
        Ok(())
    }
}
