//! Subcommands of `jm2d-sim`, one module each.

pub mod avoiding;
pub mod bench;
pub mod demo;
pub mod denoiser;
pub mod donut;
pub mod evaluator;
pub mod maze;
pub mod net_flags;
pub mod report;
pub mod train;
