//! Subcommands of `jm2d-sim`, one module each.

pub mod donut;
