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
/// With `cond_fourier` set, g also carries fixed sinusoidal features of chosen condition
/// columns ([`CondFourier`]): `g = [step encoding | cond | fourier(cond)]`.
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
    /// Fixed sinusoidal features of some condition columns, appended to the global feature
    /// (none in Diffusion Policy's network; absent from model files written without them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cond_fourier: Option<CondFourier>,
}

/// Fourier features of condition columns (NeRF-style positional encoding): for each listed
/// column c (in normalised units, [−1, 1]) and each octave k = 0 … `octaves` − 1, with
/// f_k = 2^(`lowest_octave` + k) cycles per normalised unit, the pair
/// (sin 2π f_k c, cos 2π f_k c), column-major (all pairs of the first column first).
///
/// Why: every FiLM layer reads g through one linear map, so without them a function of
/// position with walls in it (which way is free at this cell?) has to be built by the
/// convolutions; with them it is close to linear in g. They have no parameters, so training
/// is unchanged apart from the wider g.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CondFourier {
    /// Condition columns to encode (indices < cond_dim, each at most once).
    pub columns: Vec<usize>,
    /// Octaves per column (1 … [`MAX_OCTAVES`]).
    pub octaves: usize,
    /// log2 of the lowest frequency in cycles per normalised unit
    /// ([−[`MAX_OCTAVE_LOG2`], [`MAX_OCTAVE_LOG2`]]).
    pub lowest_octave: i32,
}

/// Most octaves per encoded column.
pub const MAX_OCTAVES: usize = 16;
/// Largest |log2 frequency| of an octave.
pub const MAX_OCTAVE_LOG2: i32 = 16;

impl CondFourier {
    /// Features it adds to g: 2 × columns × octaves.
    pub fn dim(&self) -> usize {
        2 * self.columns.len() * self.octaves
    }

    /// Angular frequencies 2π f_k (radians per normalised unit), lowest first.
    pub fn angular_frequencies(&self) -> Vec<f32> {
        (0..self.octaves)
            .map(|k| {
                let f = 2f64.powi(self.lowest_octave + k as i32);
                (std::f64::consts::TAU * f) as f32
            })
            .collect()
    }

    /// Writes the features of one condition row (cond_dim values) into `out` (`dim()` values);
    /// `omegas` = [`CondFourier::angular_frequencies`], computed once by the caller (the serving
    /// tape keeps them) so that the forward pass does not allocate.
    pub fn features_into(&self, cond: &[f32], omegas: &[f32], out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.dim());
        let angles = self
            .columns
            .iter()
            .flat_map(|&c| omegas.iter().map(move |&w| w * cond[c]));
        for (pair, a) in out.chunks_exact_mut(2).zip(angles) {
            (pair[0], pair[1]) = a.sin_cos();
        }
    }

    fn validate(&self, cond_dim: usize) -> Result<(), ArchError> {
        check_range("cond_fourier.octaves", self.octaves, 1, MAX_OCTAVES)?;
        check_range(
            "cond_fourier.columns (count)",
            self.columns.len(),
            1,
            cond_dim.max(1),
        )?;
        let top = self.lowest_octave as i64 + self.octaves as i64 - 1;
        for (field, v) in [
            ("cond_fourier.lowest_octave", self.lowest_octave as i64),
            (
                "cond_fourier highest octave (lowest_octave + octaves − 1)",
                top,
            ),
        ] {
            let m = MAX_OCTAVE_LOG2 as i64;
            if !(-m..=m).contains(&v) {
                return Err(ArchError::OutOfRangeSigned {
                    field,
                    value: v,
                    min: -m,
                    max: m,
                });
            }
        }
        for (i, &c) in self.columns.iter().enumerate() {
            check_range("cond_fourier.columns", c, 0, cond_dim.saturating_sub(1))?;
            if self.columns[..i].contains(&c) {
                return Err(ArchError::Repeated {
                    field: "cond_fourier.columns",
                    value: c,
                });
            }
        }
        Ok(())
    }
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

    /// Width of the global feature [step embedding | cond | Fourier features] every FiLM layer
    /// reads.
    pub fn global_dim(&self) -> usize {
        self.time_embed_dim + self.cond_dim + self.fourier_dim()
    }

    /// Fourier features of the condition in g (0 without `cond_fourier`).
    pub fn fourier_dim(&self) -> usize {
        self.cond_fourier.as_ref().map_or(0, CondFourier::dim)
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
        if let Some(f) = &self.cond_fourier {
            if self.cond_dim == 0 {
                return Err(ArchError::OutOfRange {
                    field: "cond_dim (with cond_fourier)",
                    value: 0,
                    min: 1,
                    max: MAX_WIDTH,
                });
            }
            f.validate(self.cond_dim)?;
            check("global_dim", self.global_dim(), 1, MAX_WIDTH)?;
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
