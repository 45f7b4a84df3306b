//! The built-in demonstration potential behind `jm2d-service demo-evaluator`: it lives in
//! [`jm2d_client::demo`] (so that the Python package encodes its context with the same code).

pub use jm2d_client::demo::*;
