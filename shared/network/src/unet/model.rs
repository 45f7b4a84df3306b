//! [`UnetDenoiser`]: the U-Net behind the engine's [`Denoiser`] seam, with pooled tapes.

use crate::pool::{ScratchPool, check_call};
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

use crate::error::LoadError;
use crate::norm::Normalization;

use super::arch::UnetArchitecture;
use super::layout::Layout;
use super::net::{Tape, Timesteps, forward};

/// Activation rows (samples × horizon) per forward block on the serving path. Measured with
/// `jm2d-sim bench planner` on the Avoiding U-Net: 256 rows keep a block's tape in L2 and ran
/// 10–20 % faster in absolute GFLOP/s at batch ≥ 512 than 2048-row blocks (0.54–0.56 of the
/// same-blocking GEMMs vs 0.40–0.45).
pub const BLOCK_STEP_ROWS: usize = 256;

/// The temporal U-Net ε_θ(x_τ, τ, cond) (see [`UnetArchitecture`]).
///
/// Like [`crate::MlpDenoiser`], [`Denoiser::predict_eps`] works in normalised units (statistics
/// in the model). Safe to call concurrently: each call takes a tape from a pool.
#[derive(Clone)]
pub struct UnetDenoiser {
    arch: UnetArchitecture,
    layout: Layout,
    params: Vec<f32>,
    norm: Normalization,
    schedule: NoiseSchedule,
    pool: ScratchPool<Serving>,
}

/// Scratch of one serving call: its tape and the inputs of a one-sample block run as a pair.
#[derive(Debug)]
struct Serving {
    tape: Tape,
    /// x (2 × x_dim) then cond (2 × cond_dim) of the pair.
    pair: Vec<f32>,
}

impl std::fmt::Debug for UnetDenoiser {
    // Not derived: the parameters would print millions of floats.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UnetDenoiser")
            .field("arch", &self.arch)
            .field("parameters", &self.params.len())
            .field("train_steps", &self.schedule.train_steps())
            .finish_non_exhaustive()
    }
}

impl UnetDenoiser {
    /// Assembles a model from its flat parameters (the [`Layout`] order), checking their count,
    /// finiteness and the normalisation.
    pub fn new(
        arch: UnetArchitecture,
        params: Vec<f32>,
        norm: Normalization,
        schedule: NoiseSchedule,
    ) -> Result<Self, LoadError> {
        arch.validate()?;
        norm.validate(arch.x_dim(), arch.cond_dim)?;
        let layout = Layout::new(&arch);
        if params.len() != layout.total {
            return Err(LoadError::Shape {
                name: "(all parameters)".into(),
                expected: vec![layout.total],
                got: vec![params.len()],
            });
        }
        for slot in &layout.tensors {
            if let Some(i) = params[slot.range()].iter().position(|v| !v.is_finite()) {
                return Err(LoadError::NonFinite {
                    name: slot.name.clone(),
                    index: i,
                });
            }
        }
        Ok(Self {
            arch,
            layout,
            params,
            norm,
            schedule,
            pool: ScratchPool::default(),
        })
    }

    pub fn architecture(&self) -> &UnetArchitecture {
        &self.arch
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The flat parameters in [`Layout`] order.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    pub fn normalization(&self) -> &Normalization {
        &self.norm
    }

    /// Samples per serving block.
    pub fn block_samples(&self) -> usize {
        (BLOCK_STEP_ROWS / self.arch.horizon).max(1)
    }

    /// Multiply-add FLOPs (2 per MAC) of one sample on the serving path: every convolution (the
    /// transposed ones counted with their structural zeros, as the GEMM runs them) and, per
    /// sample, the FiLM layers when a condition makes them per-sample.
    pub fn flops_per_row(&self) -> f64 {
        let film = if self.arch.cond_dim > 0 {
            self.layout.film_flops()
        } else {
            0.0
        };
        self.layout.conv_flops() + film
    }

    fn take_scratch(&self) -> Serving {
        // At least 2 samples: a one-sample block runs as a pair (see `predict_eps`).
        self.pool.take(|| Serving {
            tape: Tape::new(&self.arch, &self.layout, self.block_samples().max(2)),
            pair: Vec::new(),
        })
    }

    /// The serving forward of `n` samples (x: n × x_dim, cond: n × cond_dim) into the tape.
    fn forward_into(&self, tape: &mut Tape, n: usize, x: &[f32], cond: &[f32], timestep: usize) {
        forward(
            &self.arch,
            &self.layout,
            &self.params,
            tape,
            n,
            x,
            cond,
            Timesteps::Shared(timestep),
        );
    }
}

impl Denoiser for UnetDenoiser {
    fn x_dim(&self) -> usize {
        self.arch.x_dim()
    }

    fn flops_per_row(&self) -> Option<f64> {
        Some(UnetDenoiser::flops_per_row(self))
    }

    fn cond_dim(&self) -> usize {
        self.arch.cond_dim
    }

    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    /// ε̂ for normalised `x` (rows × x_dim) and `cond` (rows × cond_dim) at `level.timestep`.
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
        let (xd, cd) = (self.arch.x_dim(), self.arch.cond_dim);
        let Serving { mut tape, mut pair } = self.take_scratch();
        let block = self.block_samples();
        let mut start = 0;
        while start < rows {
            let end = (start + block).min(rows);
            let n = end - start;
            let (xs, cs) = (&x[start * xd..end * xd], &cond[start * cd..end * cd]);
            if n == 1 {
                // faer multiplies a one-row operand (the per-sample FiLM layers) by another
                // kernel, with another summation order: the sample goes through as a pair with
                // a copy of itself, so that its ε is bitwise the one it gets in any larger
                // batch (chain blocks, service jobs and shared first steps rely on it).
                pair.clear();
                pair.extend(xs.iter().chain(xs).chain(cs).chain(cs));
                let (px, pc) = pair.split_at(2 * xd);
                self.forward_into(&mut tape, 2, px, pc, level.timestep);
            } else {
                self.forward_into(&mut tape, n, xs, cs, level.timestep);
            }
            eps[start * xd..end * xd].copy_from_slice(&tape.output()[..n * xd]);
            start = end;
        }
        self.pool.give(Serving { tape, pair });
        Ok(())
    }
}
