//! The Donut toy domain (paper Fig. 2/3 and Fig. 9), as the released code runs it.
//!
//! The planner's data is a 2-D "donut" given in the scenario file ([`data::DonutData`]): the
//! released tasks' annulus (radius uniform in [0.6, 1]) or the project's earlier ring mixture. Both
//! come with an exact or near-exact denoiser, so the toy isolates the sampler from planner
//! training; a trained network can stand in (`jm2d-sim donut --model net`).
//!
//! - [`constrained`]: x ∈ R² from the donut under a constraint unseen by the planner (Fig. 9):
//!   JM2D vs projection.
//! - [`joint`]: x = two points of the donut, k = a third point chosen by a model-based module that
//!   must keep both segments clear of obstacles (Fig. 2/3): sequential vs Gibbs vs JM2D.

pub mod annulus;
pub mod constrained;
pub mod data;
pub mod geometry;
pub mod joint;
pub mod metrics;
pub mod pair;
pub mod scenario;

use jm2d_shared::gmm::Gmm;

/// The joint experiment's prior in R⁴ when the data is a mixture: two independent points
/// (|mixture|² components; the service path serves it as one model file).
pub fn joint_prior(ring: &Gmm) -> Gmm {
    ring.product(ring)
}
