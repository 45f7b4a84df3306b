//! The joint experiment's planner from a ring planner: start and goal are independent draws of
//! the donut, so the noisy density factorises and so does its score: ε([s; g]) = [ε(s); ε(g)].
//! This makes any 2-D ring denoiser (the exact mixture or a trained network) an exact 4-D one.

use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

/// Applies a 2-D (unconditional) denoiser to both halves of a 4-D row.
#[derive(Debug)]
pub struct PairDenoiser<D> {
    inner: D,
}

impl<D: Denoiser> PairDenoiser<D> {
    /// Fails if `inner` is conditional (the Donut has no condition).
    pub fn new(inner: D) -> Result<Self, DenoiseError> {
        if inner.cond_dim() != 0 {
            return Err(DenoiseError::Shape {
                field: "cond",
                expected: 0,
                got: inner.cond_dim(),
            });
        }
        Ok(Self { inner })
    }
}

impl<D: Denoiser> Denoiser for PairDenoiser<D> {
    fn x_dim(&self) -> usize {
        2 * self.inner.x_dim()
    }
    fn cond_dim(&self) -> usize {
        0
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        self.inner.train_schedule()
    }
    /// A pair row is two inner rows.
    fn flops_per_row(&self) -> Option<f64> {
        self.inner.flops_per_row().map(|f| 2.0 * f)
    }
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        let rows = check_shapes(self, x, cond, eps)?;
        let d = self.inner.x_dim();
        // Rows [s; g] become 2·rows rows of width d: the same memory layout, so no copy needed.
        debug_assert_eq!(x.len(), 2 * rows * d);
        self.inner.predict_eps(level, x, &[], eps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use jm2d_shared::gmm::GmmDenoiser;

    #[test]
    fn pair_of_ring_denoisers_equals_the_exact_product_denoiser() {
        let schedule = NoiseSchedule::cosine(100).expect("valid");
        let data = crate::donut::data::DonutData::RingMixture {
            radius: 0.6,
            std: 0.04,
            components: 24,
        };
        let ring = data.as_gmm().expect("a mixture");
        let pair = PairDenoiser::new(GmmDenoiser::new(ring.clone(), schedule.clone()))
            .expect("unconditional");
        let product = GmmDenoiser::new(crate::donut::joint_prior(&ring), schedule);
        let x = [0.3f32, -0.2, 0.5, 0.4, -0.6, 0.1, 0.0, 0.7];
        for (t, a) in [(10usize, 0.9f64), (60, 0.3)] {
            let level = NoiseLevel {
                timestep: t,
                alpha_bar: a,
            };
            let (mut e1, mut e2) = ([0f32; 8], [0f32; 8]);
            pair.predict_eps(level, &x, &[], &mut e1).expect("pair");
            product
                .predict_eps(level, &x, &[], &mut e2)
                .expect("product");
            for (a, b) in e1.iter().zip(&e2) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
    }
}
