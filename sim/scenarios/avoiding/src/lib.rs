//! # jm2d-avoiding: the D3IL Avoiding scenario of JM2D (paper Sec. 6.2, Tables 2 and 3)
//!
//! - [`env`]: the planar end-effector simulator (state, lag dynamics, obstacles, success);
//! - [`geometry`], [`scenario`]: test-time constraints (DPCC's half-planes and circles) from TOML;
//! - [`expert`], [`modes`]: scripted demonstrations in all 24 modes, D3IL mode labels and entropy;
//! - [`demo_set`]: a demonstration set (per-mode count, seed, expert style) as a TOML file;
//! - [`plan`]: the Diffuser-style plan layout (H = 8 (s, a) pairs, x ∈ R^48), normalisation and
//!   the inpainting wrapper that conditions a denoiser on the current state;
//! - [`methods`]: planner alone, JM2D (conditional generation), DPCC, SafeDiffuser, MPD;
//! - [`eval`]: closed-loop episodes and the metrics of Table 2;
//! - [`context`]: JM2D's potential as plain data for an evaluator process.

pub mod context;
pub mod demo_set;
pub mod env;
pub mod eval;
pub mod expert;
pub mod geometry;
pub mod kde;
pub mod methods;
pub mod modes;
pub mod plan;
pub mod scenario;
