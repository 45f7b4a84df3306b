//! The planner's data distribution of a Donut scenario, with its exact (or near-exact) denoiser.
//!
//! - [`DonutData::Annulus`]: the released tasks' data, r ~ U[r_min, r_max], θ ~ U[0, 2π); denoiser
//!   [`AnnulusDenoiser`] (closed-form angle, dense quadrature in r). Out of distribution: r outside
//!   [r_min, r_max].
//! - [`DonutData::RingMixture`]: the project's earlier ring, `components` isotropic Gaussians of
//!   std `std` evenly on the circle of radius `radius`; denoiser [`GmmDenoiser`] (exact).
//!   Out of distribution: more than 3 stds off the ring (p < 0.3 %).

use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::{Denoiser, NoiseSchedule};
use rand::Rng;
use rand_distr::Distribution;
use serde::{Deserialize, Serialize};

use super::annulus::AnnulusDenoiser;

/// A ring-mixture point is out of distribution beyond this many component stds off the ring.
pub const OOD_STDS: f64 = 3.0;

/// The Donut planner's data p0(x), x ∈ R² (normalised units, inside [−1, 1]²).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DonutData {
    /// Uniform radius in [r_min, r_max], uniform angle.
    Annulus { r_min: f64, r_max: f64 },
    /// `components` Gaussians of std `std`, evenly spaced on the circle of radius `radius`.
    RingMixture {
        radius: f64,
        std: f64,
        components: usize,
    },
}

impl DonutData {
    /// The problem with the parameters, if any (field name and reason).
    pub fn check(&self) -> Option<(&'static str, String)> {
        match *self {
            DonutData::Annulus { r_min, r_max } => {
                (!(r_min.is_finite() && r_max.is_finite() && 0.0 <= r_min && r_min < r_max)).then(
                    || {
                        (
                            "data.r_min",
                            format!("needs finite 0 ≤ r_min < r_max, got {r_min} and {r_max}"),
                        )
                    },
                )
            }
            DonutData::RingMixture {
                radius,
                std,
                components,
            } => {
                if !(radius.is_finite() && radius > 0.0) {
                    Some(("data.radius", format!("must be positive, got {radius}")))
                } else if !(std.is_finite() && std > 0.0) {
                    Some(("data.std", format!("must be positive, got {std}")))
                } else if !(1..=4096).contains(&components) {
                    Some((
                        "data.components",
                        format!("must be in [1, 4096], got {components}"),
                    ))
                } else {
                    None
                }
            }
        }
    }

    /// One draw of p0.
    pub fn sample<R: Rng>(&self, rng: &mut R) -> [f64; 2] {
        match *self {
            DonutData::Annulus { r_min, r_max } => {
                let r = r_min + (r_max - r_min) * rng.random::<f64>();
                let t = std::f64::consts::TAU * rng.random::<f64>();
                [r * t.cos(), r * t.sin()]
            }
            DonutData::RingMixture {
                radius,
                std,
                components,
            } => {
                // Equal weights: a uniform component, then its isotropic Gaussian.
                let c = rng.random_range(0..components);
                let t = std::f64::consts::TAU * c as f64 / components as f64;
                let (zx, zy): (f64, f64) = (
                    rand_distr::StandardNormal.sample(rng),
                    rand_distr::StandardNormal.sample(rng),
                );
                [radius * t.cos() + std * zx, radius * t.sin() + std * zy]
            }
        }
    }

    /// Whether `p` is out of the data's support (see the module docs).
    pub fn is_ood(&self, p: [f64; 2]) -> bool {
        let r = p[0].hypot(p[1]);
        match *self {
            DonutData::Annulus { r_min, r_max } => r < r_min || r > r_max,
            DonutData::RingMixture { radius, std, .. } => (r - radius).abs() / std > OOD_STDS,
        }
    }

    /// The exact (ring mixture) or near-exact (annulus) denoiser under `schedule`.
    pub fn denoiser(&self, schedule: NoiseSchedule) -> Box<dyn Denoiser> {
        match *self {
            DonutData::Annulus { r_min, r_max } => {
                Box::new(AnnulusDenoiser::new(r_min, r_max, schedule))
            }
            DonutData::RingMixture { .. } => Box::new(GmmDenoiser::new(self.ring_gmm(), schedule)),
        }
    }

    /// The mixture itself, if the data is one (the service serves mixture model files).
    pub fn as_gmm(&self) -> Option<Gmm> {
        matches!(self, DonutData::RingMixture { .. }).then(|| self.ring_gmm())
    }

    fn ring_gmm(&self) -> Gmm {
        let DonutData::RingMixture {
            radius,
            std,
            components,
        } = *self
        else {
            unreachable!("ring_gmm is only called on ring mixtures")
        };
        let components = (0..components)
            .map(|c| {
                let th = std::f64::consts::TAU * c as f64 / components as f64;
                Component {
                    weight: 1.0,
                    mean: vec![radius * th.cos(), radius * th.sin()],
                    std,
                }
            })
            .collect();
        Gmm::new(components).unwrap_or_else(|e| unreachable!("checked ring mixture: {e}"))
    }

    /// Circles outlining the support, for plots.
    pub fn outline_radii(&self) -> Vec<f64> {
        match *self {
            DonutData::Annulus { r_min, r_max } => vec![r_min, r_max],
            DonutData::RingMixture { radius, .. } => vec![radius],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn annulus_draws_are_uniform_in_radius_and_in_support() {
        let d = DonutData::Annulus {
            r_min: 0.6,
            r_max: 1.0,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 20_000;
        let (mut inner_half, mut right_cap) = (0usize, 0usize);
        for _ in 0..n {
            let p = d.sample(&mut rng);
            assert!(!d.is_ood(p));
            inner_half += (p[0].hypot(p[1]) < 0.8) as usize;
            right_cap += (p[0] >= 0.8) as usize;
        }
        // P(r < 0.8) = 1/2; P(x ≥ 0.8) = ∫ (1/0.4) (1/π) acos(0.8/r) dr over [0.8, 1] ≈ 0.0699
        // (midpoint rule below).
        let cap: f64 = (0..10_000)
            .map(|q| {
                let r = 0.8 + 0.2 * (q as f64 + 0.5) / 10_000.0;
                (0.8 / r).acos() / std::f64::consts::PI * 0.2 / 10_000.0 / 0.4
            })
            .sum();
        assert!((inner_half as f64 / n as f64 - 0.5).abs() < 0.015);
        assert!((right_cap as f64 / n as f64 - cap).abs() < 0.006, "{cap}");
        assert!(d.is_ood([0.0, 0.59]) && d.is_ood([1.01, 0.0]));
    }

    #[test]
    fn bad_parameters_are_named() {
        let d = DonutData::Annulus {
            r_min: 1.0,
            r_max: 0.6,
        };
        assert_eq!(d.check().map(|c| c.0), Some("data.r_min"));
        let d = DonutData::RingMixture {
            radius: 0.6,
            std: 0.0,
            components: 24,
        };
        assert_eq!(d.check().map(|c| c.0), Some("data.std"));
    }
}
