//! The temporal U-Net's shape, as stored in a model file's metadata.

use serde::{Deserialize, Serialize};

use crate::arch::{MAX_WIDTH, check_range};
use crate::error::ArchError;

/// Diffusion Policy's `ConditionalUnet1D` (Chi et al. 2023), on plans of `horizon` steps with
/// `transition_dim` values each (a plan row x is time-major: x[t·transition_dim + c]).
///
/// ```text
/// g    = [Lin(4E→E)(Mish(Lin(E→4E)(temb(τ)))) | cond]               global feature, E + cond_dim
/// down level i (channels in_i → d_i):  CRB(in_i→d_i), CRB(d_i→d_i), skip_i, Down (all but last)
/// mid:                                 CRB(d_L→d_L) × 2
/// up level j (d_{L−1−j} ↔ d_{L−j}):    cat(x, skip) → CRB(2d→d'), CRB(d'→d'), Up
/// final:                               Conv(d_0→d_0, k) → GroupNorm → Mish → Conv1×1(d_0→transition_dim)
/// CRB(a→b):  h = Mish(GN(Conv_k(x)));  h = s⊙h + β  with [s | β] = Lin(Mish(g));
///            out = Mish(GN(Conv_k(h))) + Conv1×1(x)  (identity when a = b)
/// Down = Conv(k 3, stride 2, pad 1); Up = ConvTranspose(k 4, stride 2, pad 1)
/// ```
///
/// With `film_scale = false` the FiLM term is a bias only (`h = h + β`). As in the reference
/// implementation the highest-resolution skip (level 0) is not consumed by the up path.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetArchitecture {
    /// Plan steps T (the 1-D "image" length); divisible by 2^(levels − 1).
    pub horizon: usize,
    /// Values per plan step (the input channels).
    pub transition_dim: usize,
    /// Width of the global condition row (0: conditioned by the timestep alone).
    pub cond_dim: usize,
    /// Channels per resolution level (`down_dims` of `ConditionalUnet1D`), each divisible by
    /// `n_groups`; 1 to 6 levels.
    pub down_dims: Vec<usize>,
    /// Convolution kernel size (odd).
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub n_groups: usize,
    /// Width E of the sinusoidal diffusion-step embedding (even, ≥ 4).
    pub time_embed_dim: usize,
    /// FiLM with scale and bias (`cond_predict_scale = true`) or bias only.
    pub film_scale: bool,
}

/// Most resolution levels accepted (each halves the horizon).
pub const MAX_LEVELS: usize = 6;
/// Largest kernel accepted.
pub const MAX_KERNEL: usize = 31;

impl UnetArchitecture {
    /// Width of a plan row: horizon × transition_dim.
    pub fn x_dim(&self) -> usize {
        self.horizon * self.transition_dim
    }

    /// Width of the global feature [step embedding | cond] every FiLM layer reads.
    pub fn global_dim(&self) -> usize {
        self.time_embed_dim + self.cond_dim
    }

    pub fn levels(&self) -> usize {
        self.down_dims.len()
    }

    /// Checks every field against its limit.
    pub fn validate(&self) -> Result<(), ArchError> {
        let check = check_range;
        check("down_dims (levels)", self.down_dims.len(), 1, MAX_LEVELS)?;
        check("transition_dim", self.transition_dim, 1, MAX_WIDTH)?;
        check("cond_dim", self.cond_dim, 0, MAX_WIDTH)?;
        check("kernel_size", self.kernel_size, 1, MAX_KERNEL)?;
        check("n_groups", self.n_groups, 1, MAX_WIDTH)?;
        check("time_embed_dim", self.time_embed_dim, 4, MAX_WIDTH)?;
        let stride = 1usize << (self.down_dims.len() - 1);
        check("horizon", self.horizon, stride, MAX_WIDTH)?;
        check(
            "x_dim (horizon × transition_dim)",
            self.x_dim(),
            1,
            MAX_WIDTH,
        )?;
        // Odd so that `same` padding (k/2 on both sides) keeps the horizon.
        if self.kernel_size.is_multiple_of(2) {
            return Err(ArchError::Even {
                field: "kernel_size",
                value: self.kernel_size,
            });
        }
        if !self.time_embed_dim.is_multiple_of(2) {
            return Err(ArchError::Odd {
                field: "time_embed_dim",
                value: self.time_embed_dim,
            });
        }
        if !self.horizon.is_multiple_of(stride) {
            return Err(ArchError::NotMultiple {
                field: "horizon",
                value: self.horizon,
                of: stride,
                why: "each level below the first halves the horizon",
            });
        }
        for &d in &self.down_dims {
            check("down_dims", d, 1, MAX_WIDTH)?;
            if !d.is_multiple_of(self.n_groups) {
                return Err(ArchError::NotMultiple {
                    field: "down_dims",
                    value: d,
                    of: self.n_groups,
                    why: "GroupNorm splits the channels into n_groups groups",
                });
            }
        }
        Ok(())
    }

    /// (channels in, channels out) of each down level: (transition_dim, d_0), (d_0, d_1), …
    pub fn in_out(&self) -> Vec<(usize, usize)> {
        let mut v = Vec::with_capacity(self.down_dims.len());
        let mut prev = self.transition_dim;
        for &d in &self.down_dims {
            v.push((prev, d));
            prev = d;
        }
        v
    }
}
