//! The temporal U-Net planner (Diffusion Policy's `ConditionalUnet1D`): architecture, parameter
//! layout, the GEMM-shaped layers, forward + backward on one tape, serving and model files.
//!
//! Shapes: a plan row x (x_dim = horizon × transition_dim, time-major) is read as `horizon` rows
//! of `transition_dim` channels, so a batch of B plans is one (B·horizon) × channels matrix and
//! every convolution is an im2col gather plus one faer GEMM over all B·horizon rows.

pub mod arch;
pub mod io;
pub mod layout;
pub mod model;
pub mod net;
pub mod ops;

pub use arch::{CondFourier, UnetArchitecture};
pub use layout::Layout;
pub use model::UnetDenoiser;
