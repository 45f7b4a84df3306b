//! # jm2d-network: the planner's ε-network
//!
//! - [`MlpDenoiser`]: ε_θ(x_τ, τ, cond), a residual SiLU MLP with a sinusoidal timestep embedding
//!   and the condition concatenated at the input ([`Architecture`] has the exact layers). It
//!   implements [`jm2d_shared::Denoiser`]: a forward pass on faer (`Par::Seq`, rows in blocks of
//!   [`model::BLOCK_ROWS`]), with fused vectorised bias + SiLU ([`simd`]) and workspaces pooled
//!   across calls (safe to call concurrently from rayon tasks). It works in **normalised units**
//!   (min-max to [−1, 1] per dimension); the statistics live in the model
//!   ([`MlpDenoiser::normalize_x`], [`MlpDenoiser::denormalize_x`], [`MlpDenoiser::normalize_cond`]).
//! - Model files: safetensors, PyTorch `nn.Linear` layout, architecture / schedule /
//!   normalisation in `__metadata__` ([`MlpDenoiser::load`], [`MlpDenoiser::save`]; the format is
//!   documented in `shared/network/FORMAT.md`, and `python/export_model.py` writes one from NumPy).
//! - [`train`]: the trainer (hand-written backprop on faer, AdamW, EMA, warm-up + cosine LR,
//!   validation loss and early stopping, inpainted coordinates). Measured with
//!   `jm2d-sim bench train`: ~110–125 optimiser steps/s at batch 256 for the maze shape
//!   (hidden 256, 3 blocks) on one core of the 2-vCPU AVX-512 machines, under load from others.
//! - [`models`]: where binaries find shipped default models (`models/NAME.safetensors`).
//!
//! ## Training API (stable; used by the Donut, maze and Avoiding scenarios)
//!
//! ```no_run
//! use jm2d_network::train::{train, Dataset, TrainConfig};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // n rows of raw x (n × x_dim) and raw conditions (n × cond_dim; empty when cond_dim = 0).
//! let (x_dim, cond_dim) = (2, 0);
//! let x: Vec<f32> = vec![0.0; 1000 * x_dim];
//! let data = Dataset::new(x, x_dim, Vec::new(), cond_dim)?;
//! let config = TrainConfig { steps: 2000, ..TrainConfig::default() };
//! let model = train(&config, &data)?; // min-max statistics fitted on `data` and stored
//! model.save(std::path::Path::new("models/my.safetensors"), None)?;
//! # Ok(()) }
//! ```
//!
//! - `Dataset::new(x, x_dim, cond, cond_dim)`: raw units, n ≥ 2 rows, finite values.
//! - `TrainConfig` (serde/TOML, unknown keys rejected; `TrainConfig::default()` documents every
//!   default): widths, schedule (cosine T = 100 default), AdamW, EMA, LR schedule, validation
//!   split / interval / patience, `seed`, `inpaint` (x coordinates replaced by their clean values
//!   in the noisy input and excluded from the loss), `normalize` (fit min-max statistics, or
//!   store the identity for data already in sampler units), `progress`.
//! - `train_with_report` also returns a [`train::TrainReport`] (losses, validation history,
//!   steps/s).
//! - The returned model predicts ε in normalised units: normalise x and cond with
//!   [`MlpDenoiser::normalize_x`] / [`MlpDenoiser::normalize_cond`] before sampling and
//!   [`MlpDenoiser::denormalize_x`] the result.

mod aligned;
pub mod arch;
pub mod embed;
pub mod error;
pub mod gemm;
pub mod io;
pub mod model;
pub mod models;
pub mod norm;
pub mod planner;
mod pool;
pub mod simd;
pub mod train;
pub mod unet;
pub mod weights;

pub use arch::{Activation, Architecture};
pub use error::{ArchError, LoadError, NormError, SaveError};
pub use model::MlpDenoiser;
pub use norm::{MinMax, Normalization};
pub use planner::{PlannerNet, load_denoiser};
pub use unet::{UnetArchitecture, UnetDenoiser};
pub use weights::{Linear, Weights};
