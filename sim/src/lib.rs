//! # jm2d-sim: scenarios and experiments
//!
//! Scenarios plug into the engine through its seams: a scenario provides a planner (a
//! [`jm2d_shared::Denoiser`]) and a model-based module (a [`jm2d_shared::Potential`]); the engine
//! and the service know nothing about donuts or mazes.
//! - [`donut`]: the paper's toy domain (Fig. 3 joint sampling, Fig. 9 constrained generation).
//! - PointMaze and Avoiding live in their own crates (`jm2d-maze`, `jm2d-avoiding`).

pub mod avoiding_service;
pub mod donut;
pub mod maze_service;
pub mod plot;
pub mod service_ctx;
pub mod service_run;
