//! The network's architecture: widths and depth, as stored in a model file's metadata.

use serde::{Deserialize, Serialize};

use crate::error::ArchError;

/// The elementwise nonlinearity between layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// SiLU / swish: x·σ(x) (PyTorch `nn.SiLU`).
    Silu,
    /// Mish: x·tanh(softplus(x)) (PyTorch `nn.Mish`; Diffusion Policy's choice).
    Mish,
}

/// ε_θ(x_τ, τ, c) as a residual MLP (all widths in f32 values per row):
///
/// ```text
/// z   = [x (x_dim) | cond (cond_dim) | temb(τ) (time_embed_dim)]      in_dim = x_dim + cond_dim + time_embed_dim
/// h   = z·W_inᵀ + b_in                                                 hidden
/// for each of `blocks` residual blocks:
///     h = h + (act(act(h)·W_1ᵀ + b_1))·W_2ᵀ + b_2                        hidden
/// eps = act(h)·W_outᵀ + b_out                                          x_dim
/// ```
///
/// `temb(τ)` is Diffusion Policy's `SinusoidalPosEmb` of the integer training timestep τ
/// (see [`crate::embed`]). The condition enters by concatenation at the input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Architecture {
    /// Width of a sample row x (≥ 1).
    pub x_dim: usize,
    /// Width of a condition row (0 for an unconditional model).
    pub cond_dim: usize,
    /// Width of the hidden layers (≥ 1).
    pub hidden: usize,
    /// Number of residual blocks (0 allowed: then the net is input layer → output layer).
    pub blocks: usize,
    /// Width of the sinusoidal timestep embedding (even, ≥ 4).
    pub time_embed_dim: usize,
    /// The nonlinearity.
    pub activation: Activation,
}

/// Largest width accepted for any layer: a guard against absurd metadata (a 1e9-wide layer would
/// try to allocate gigabytes before any shape check could fail).
pub const MAX_WIDTH: usize = 1 << 16;
/// Largest number of residual blocks accepted.
pub const MAX_BLOCKS: usize = 1024;

/// `value` must lie in [min, max]; the error names `field` and both limits.
pub(crate) fn check_range(
    field: &'static str,
    value: usize,
    min: usize,
    max: usize,
) -> Result<(), ArchError> {
    if value < min || value > max {
        Err(ArchError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    } else {
        Ok(())
    }
}

impl Architecture {
    /// Width of the concatenated input [x | cond | temb].
    pub fn in_dim(&self) -> usize {
        self.x_dim + self.cond_dim + self.time_embed_dim
    }

    /// Checks every width against its limit.
    pub fn validate(&self) -> Result<(), ArchError> {
        let check = check_range;
        check("x_dim", self.x_dim, 1, MAX_WIDTH)?;
        check("cond_dim", self.cond_dim, 0, MAX_WIDTH)?;
        check("hidden", self.hidden, 1, MAX_WIDTH)?;
        check("blocks", self.blocks, 0, MAX_BLOCKS)?;
        check("time_embed_dim", self.time_embed_dim, 4, MAX_WIDTH)?;
        if !self.time_embed_dim.is_multiple_of(2) {
            return Err(ArchError::Odd {
                field: "time_embed_dim",
                value: self.time_embed_dim,
            });
        }
        Ok(())
    }

    /// Multiply-add FLOPs (2 per MAC) of one forward row, counting the full input layer.
    pub fn flops_per_row(&self) -> f64 {
        let h = self.hidden as f64;
        2.0 * (self.in_dim() as f64 * h + 2.0 * self.blocks as f64 * h * h + h * self.x_dim as f64)
    }

    /// Multiply-add FLOPs of one row on the serving path, which folds the timestep embedding into
    /// the input bias once per call (all rows of a call share τ): the input layer sees only
    /// [x | cond]. This is what the benchmark counts.
    pub fn serve_flops_per_row(&self) -> f64 {
        self.flops_per_row() - 2.0 * (self.time_embed_dim * self.hidden) as f64
    }

    /// Number of f32 parameters.
    pub fn parameter_count(&self) -> usize {
        let h = self.hidden;
        (self.in_dim() + 1) * h + self.blocks * 2 * (h + 1) * h + (h + 1) * self.x_dim
    }
}
