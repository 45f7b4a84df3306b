//! Subcommands of `jm2d-sim`, one module each.

pub mod donut;
pub mod train;
pub mod bench;
pub mod maze;
