//! JM2D sampler configuration (TOML/serde, unknown keys rejected, every default explicit).

use serde::{Deserialize, Serialize};

use crate::chain::CleanEstimator;
use crate::error::{ConfigError, check_nonzero, check_range};

/// Settings of a JM2D run. Defaults follow the paper where it states them (I = 25; Alg. 2's full
/// chains) and MBD's stand-alone settings for k otherwise (see the module docs of
/// [`crate::sampler`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Jm2dConfig {
    /// Outer diffusion levels I (the planner's training schedule is strided to these).
    pub steps: usize,
    /// Clean plan candidates per particle and step, N.
    pub n_chains: usize,
    /// Model-based candidates per particle and step, N_K (must be 1 when k has width 0).
    pub n_k: usize,
    /// η of the outer joint update in x (1 = DDPM-like, 0 = deterministic DDIM).
    pub eta: f64,
    /// How clean candidates are estimated.
    pub estimator: CleanEstimator,
    /// η of the nested chains (Alg. 2 needs stochastic chains: 1).
    pub inner_eta: f64,
    /// Inner levels skipped per inner chain step (1 = the paper; > 1 cuts the I(I+1)/2 cost).
    pub inner_stride: usize,
    /// Inner chain levels per outer level (1 = the paper; I·inner_substeps ≤ the planner's T).
    pub inner_substeps: usize,
    /// Clip clean plan estimates to [−clip_x, clip_x] (None: no clipping).
    pub clip_x: Option<f32>,
    /// Scale of every Gaussian draw in x: the initial x_I ~ N(0, s² I) and each step's σ z (outer
    /// update and nested chains) become s σ z, while the step's mean is unchanged (1 = the
    /// textbook sampler; DPCC and the released Avoiding code sample with 0.5, a low-temperature
    /// sampler that trades diversity for plans nearer the data's modes).
    pub noise_scale: f64,
    /// Model-based schedule: β linear from `k_beta_start` to `k_beta_end`, over the I outer levels
    /// (`k_levels` absent) or over a fixed grid of `k_levels` levels indexed by noise level.
    pub k_beta_start: f64,
    pub k_beta_end: f64,
    /// `Some(L)`: k's schedule is a fixed L-level linear-β schedule and outer level i uses its level
    /// ⌊t_i·L/T⌋, where t_i is the planner's training timestep at level i and T the planner's T. k's
    /// noise at a given noise level of x then does not depend on I (MBD's and the released code's
    /// choice: 100 levels, β 1e-4 → 0.02). `None`: the β are spread over the I outer levels, so
    /// ᾱk_I shrinks as I grows (MBD as a stand-alone optimiser; kept as the default for the
    /// scenarios tuned with it).
    pub k_levels: Option<usize>,
    /// Clip every model-based candidate k̂0 to [−clip_k, clip_k] (None: no clipping). The weighted
    /// mean of clipped candidates stays in the box, so k does too.
    pub clip_k: Option<f32>,
    /// Per-dimension bounds `[lo, hi]` of every model-based candidate k̂0 and of the refinement's
    /// samples (after `clip_k`), for a module whose admissible k is a sub-box of its normalised
    /// space: the released maze code's under-actuated backups keep the high-quality normalisation
    /// and restrict it to x+y+ = [0, 1]², x−y− = [−1, 0]², so k's Gaussian prior, centred at 0,
    /// sits on the box's corner and the clip puts mass on its faces. One pair per k dimension;
    /// None: no per-dimension box.
    pub clip_k_box: Option<Vec<[f32; 2]>>,
    /// Draw N_K model-based candidates for *each* clean plan candidate (N·N_K distinct k̂0, pair
    /// (j, l) = (x̂0_j, k̂0_jl)) instead of N_K shared by all N plan candidates. The released Donut
    /// code does this; needs a backend that supports it ([`crate::StepBackend::supports_k_per_x`]).
    pub k_per_x: bool,
    /// Final model-based refinement of k for the returned x_0 (before the final check), as the
    /// released code runs it at t = 0 for every joint method (None: no refinement).
    pub k_refine: Option<KRefine>,
    /// Largest rows of a step's B × N chain matrix per job/task, i.e. per batched forward (the
    /// rows are cut into at least one block per worker; performance only: results do not depend
    /// on it).
    pub chain_block: usize,
    /// Repair a final sample with V = 0 by one model-based step (and report it).
    pub repair: bool,
    /// Upper bound on the sample buffers of one request, in bytes.
    pub max_buffer_bytes: u64,
}

impl Default for Jm2dConfig {
    fn default() -> Self {
        Self {
            steps: 25,
            n_chains: 32,
            n_k: 32,
            eta: 1.0,
            estimator: CleanEstimator::FullChain,
            inner_eta: 1.0,
            inner_stride: 1,
            inner_substeps: 1,
            clip_x: Some(1.0),
            noise_scale: 1.0,
            k_beta_start: 1e-4,
            k_beta_end: 0.2,
            k_levels: None,
            clip_k: None,
            clip_k_box: None,
            k_per_x: false,
            k_refine: None,
            chain_block: 256,
            repair: true,
            max_buffer_bytes: 1 << 30,
        }
    }
}

/// The final refinement of k given the returned plan x_0: `iterations` rounds of `samples`
/// candidates k̂ = k + s_m z (clipped like every candidate) weighted by exp ℓ(x_0, k̂); k moves to
/// the weighted mean, and the best feasible candidate seen (or the incoming k, if better) is kept.
/// Round m = 0..iterations uses the noise of k-schedule training level (iterations − 1 − m)·stride,
/// s_m² = 1/ᾱk − 1: coarse to fine, ending at level 0 (the released code: 10 × 512, stride 5 of
/// 100 levels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KRefine {
    pub iterations: usize,
    pub samples: usize,
    pub level_stride: usize,
}

impl Default for KRefine {
    fn default() -> Self {
        Self {
            iterations: 10,
            samples: 512,
            level_stride: 5,
        }
    }
}

/// Hard upper limits that protect a long-running service from absurd requests.
pub const MAX_STEPS: usize = 1000;
pub const MAX_CANDIDATES: usize = 1 << 16;
pub const MAX_PARTICLES: usize = 1 << 16;

impl Jm2dConfig {
    /// Validates every field against its documented range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_nonzero("steps", self.steps)?;
        check_nonzero("n_chains", self.n_chains)?;
        check_nonzero("n_k", self.n_k)?;
        check_nonzero("inner_stride", self.inner_stride)?;
        check_nonzero("inner_substeps", self.inner_substeps)?;
        check_nonzero("chain_block", self.chain_block)?;
        check_range("steps", self.steps as f64, 1.0, MAX_STEPS as f64)?;
        check_range("n_chains", self.n_chains as f64, 1.0, MAX_CANDIDATES as f64)?;
        check_range("n_k", self.n_k as f64, 1.0, MAX_CANDIDATES as f64)?;
        check_range("eta", self.eta, 0.0, 1.0)?;
        check_range("inner_eta", self.inner_eta, 0.0, 1.0)?;
        check_range("noise_scale", self.noise_scale, f64::MIN_POSITIVE, 1.0)?;
        check_range("k_beta_start", self.k_beta_start, 0.0, 0.999)?;
        check_range("k_beta_end", self.k_beta_end, 0.0, 0.999)?;
        if let Some(c) = self.clip_x {
            check_range("clip_x", c as f64, f64::MIN_POSITIVE, f64::MAX)?;
        }
        if let Some(c) = self.clip_k {
            check_range("clip_k", c as f64, f64::MIN_POSITIVE, f64::MAX)?;
        }
        for [lo, hi] in self.clip_k_box.iter().flatten() {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(ConfigError::Unsupported {
                    field: "clip_k_box",
                    reason: format!("every bound needs finite lo < hi, got [{lo}, {hi}]"),
                });
            }
        }
        if let Some(l) = self.k_levels {
            check_range("k_levels", l as f64, 1.0, MAX_STEPS as f64)?;
        }
        if let Some(r) = &self.k_refine {
            check_range(
                "k_refine.iterations",
                r.iterations as f64,
                1.0,
                MAX_STEPS as f64,
            )?;
            check_range(
                "k_refine.samples",
                r.samples as f64,
                1.0,
                MAX_CANDIDATES as f64,
            )?;
            check_nonzero("k_refine.level_stride", r.level_stride)?;
        }
        Ok(())
    }

    /// Bytes of the buffers one request of `particles` holds (candidates, weights, state).
    pub fn buffer_bytes(&self, particles: usize, x_dim: usize, k_dim: usize) -> u64 {
        let b = particles as u64;
        let (n, nk) = (self.n_chains as u64, self.n_k as u64);
        let x_hat = b * n * x_dim as u64 * 4;
        let k_rows = if self.k_per_x { n * nk } else { nk };
        let k_hat = b * k_rows * k_dim as u64 * 4;
        let log_w = b * n * nk * 8;
        let state = b * (x_dim + k_dim) as u64 * 4 * 2;
        x_hat + k_hat + log_w + state
    }
}
