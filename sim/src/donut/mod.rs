//! The Donut toy domain (paper Fig. 3 and Fig. 9).
//!
//! The model-free data is a ring ("donut") of radius [`RING_RADIUS`] in R², modelled as a mixture of
//! [`RING_COMPONENTS`] isotropic Gaussians of std [`RING_STD`] spaced evenly on the ring. Because
//! it is a mixture, the exact noisy score is known ([`jm2d_shared::gmm::GmmDenoiser`]), so the toy
//! isolates the sampler from planner training; a trained network can stand in (`--model net`).
//!
//! - [`constrained`]: x ∈ R² from the donut under a tight box constraint (Fig. 9): JM2D vs projection.
//! - [`joint`]: x = a start–goal pair on the donut, k = a via point of a two-segment path that must
//!   avoid inference-time obstacles (Fig. 3): sequential vs Gibbs vs JM2D.

pub mod constrained;
pub mod geometry;
pub mod joint;
pub mod metrics;
pub mod pair;
pub mod scenario;

use jm2d_shared::gmm::{Component, Gmm};

/// Radius of the ring (normalised units; data lies well inside [−1, 1]²).
pub const RING_RADIUS: f64 = 0.6;
/// Std of each ring component.
pub const RING_STD: f64 = 0.04;
/// Number of mixture components on the ring.
pub const RING_COMPONENTS: usize = 24;

/// The donut prior in R²: the planner's data distribution of the constrained experiment.
pub fn constrained_prior() -> Gmm {
    let components = (0..RING_COMPONENTS)
        .map(|c| {
            let th = 2.0 * std::f64::consts::PI * c as f64 / RING_COMPONENTS as f64;
            Component {
                weight: 1.0,
                mean: vec![RING_RADIUS * th.cos(), RING_RADIUS * th.sin()],
                std: RING_STD,
            }
        })
        .collect();
    Gmm::new(components).unwrap_or_else(|e| unreachable!("the ring mixture is valid: {e}"))
}

/// The joint experiment's prior in R⁴: start and goal independently on the donut.
pub fn joint_prior() -> Gmm {
    let ring = constrained_prior();
    ring.product(&ring)
}

/// Distance of a point from the ring, in units of the component std.
pub fn ring_offset_in_std(p: [f64; 2]) -> f64 {
    ((p[0] * p[0] + p[1] * p[1]).sqrt() - RING_RADIUS).abs() / RING_STD
}

/// A point is out of distribution when it is more than this many stds off the ring (p < 0.3%).
pub const OOD_STDS: f64 = 3.0;
