//! # jm2d-shared: the JM2D engine and its contract
//!
//! Joint Model-based Model-free Diffusion (JM2D, CoRL 2025) samples a plan `x` from a learned
//! diffusion planner p_θ(x) *jointly* with a model-based variable `k` (e.g. a backup maneuver) from
//! p(x, k) ∝ p_θ(x) p(k) V(x, k), by one reverse diffusion over y = [x; k] whose score is estimated by
//! self-normalised importance sampling over fully denoised candidates (paper Thm. 1, Alg. 1, Alg. 2).
//!
//! Layout, from the bottom up (the math never depends on IPC; see `jm2d-service` for that):
//! - [`schedule`]: cumulative noise schedules ᾱ (cosine / linear-β) and I-step subsequences.
//! - [`reverse`]: one DDPM/DDIM step, σ from η, the Tweedie clean estimate.
//! - [`rng`]: counter-based random streams keyed by (seed, outer step, particle, lane).
//! - [`rows`]: row views of the flat row-major buffers (zero widths included).
//! - [`denoiser`]: the [`Denoiser`] seam (batched ε-prediction); [`gmm`]: an exact one for GMM data.
//! - [`potential`]: the [`Potential`] seam (log-weights of (x̂0, k̂0) pairs, log p0(k) included).
//! - [`chain`]: clean-candidate estimators (full chain, u-step + Tweedie, Tweedie, noisy).
//! - [`backend`]: the [`StepBackend`] seam the sampler is generic over, and its rayon version.
//! - [`sampler`]: the JM2D joint sampler (Alg. 1), the final k refinement, repair, diagnostics.
//! - [`baselines`]: plain planner sampling, conditional generation, MBD, sequential, Gibbs, projection.

pub mod backend;
pub mod baselines;
pub mod chain;
pub mod denoiser;
pub mod error;
pub mod gmm;
pub mod potential;
pub mod reverse;
pub mod rng;
pub mod rows;
pub mod sampler;
pub mod schedule;

pub use backend::{InProcessBackend, StepBackend};
pub use chain::{ChainJob, ChainRows, ChainSpec, CleanEstimator};
pub use denoiser::{Denoiser, NoPlanner, NoiseLevel};
pub use error::{ConfigError, DenoiseError, PotentialError, SampleError};
pub use potential::Potential;
pub use sampler::{Jm2dConfig, Jm2dSampler, Plan, PlanRequest, RepairKind, StepDiagnostics};
pub use schedule::{NoiseSchedule, SamplingSchedule};
