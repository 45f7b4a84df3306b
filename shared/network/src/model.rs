//! [`MlpDenoiser`]: the serving forward pass (faer matmuls over row blocks, fused activations,
//! pooled workspaces) behind the engine's [`Denoiser`] seam.

use crate::pool::{ScratchPool, check_call};
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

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
    h: Vec<f32>,
    /// act(h), BLOCK_ROWS × hidden.
    a: Vec<f32>,
    /// Inner activation of a block, BLOCK_ROWS × hidden.
    u: Vec<f32>,
    /// temb(τ), time_embed_dim.
    temb: Vec<f32>,
    /// b_in + W_in[:, temb]·temb(τ): the input bias with the (row-independent) timestep folded in.
    bias_in: Vec<f32>,
}

impl Workspace {
    fn new(arch: &Architecture) -> Self {
        let n = BLOCK_ROWS * arch.hidden;
        Self {
            h: vec![0.0; n],
            a: vec![0.0; n],
            u: vec![0.0; n],
            temb: vec![0.0; arch.time_embed_dim],
            bias_in: vec![0.0; arch.hidden],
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
        Ok(Self {
            arch,
            weights,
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
        let w_in = rm(&self.weights.input().weight, hd, a.in_dim());
        // h = x·W_in[:, x]ᵀ + cond·W_in[:, cond]ᵀ + bias_in; act = σ(h) (σ: SiLU or Mish).
        gemm(
            rm_mut(h, rows, hd),
            false,
            rm(x, rows, xd),
            w_in.subcols(0, xd).transpose(),
        );
        if cd > 0 {
            gemm(
                rm_mut(h, rows, hd),
                true,
                rm(cond, rows, cd),
                w_in.subcols(xd, cd).transpose(),
            );
        }
        bias_act_split(h, &ws.bias_in, act, a.activation);
        for b in 0..a.blocks {
            let (fc1, fc2) = self.weights.block(b);
            // u = σ(act·W_1ᵀ + b_1); h += u·W_2ᵀ + b_2; act = σ(h).
            gemm(
                rm_mut(u, rows, hd),
                false,
                rm(act, rows, hd),
                rm(&fc1.weight, hd, hd).transpose(),
            );
            bias_act(u, &fc1.bias, a.activation);
            gemm(
                rm_mut(h, rows, hd),
                true,
                rm(u, rows, hd),
                rm(&fc2.weight, hd, hd).transpose(),
            );
            bias_act_split(h, &fc2.bias, act, a.activation);
        }
        let out = self.weights.output();
        gemm(
            rm_mut(eps, rows, xd),
            false,
            rm(act, rows, hd),
            rm(&out.weight, xd, hd).transpose(),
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
            self.forward_block(
                &mut ws,
                &x[start * xd..end * xd],
                &cond[start * cd..end * cd],
                &mut eps[start * xd..end * xd],
            );
            start = end;
        }
        self.return_workspace(ws);
        Ok(())
    }
}
