//! Test fixtures shared by the engine's integration tests.
#![allow(dead_code)]

use jm2d_shared::backend::{StepBackend, StepInput, check_no_nan};
use jm2d_shared::chain::ChainSpec;
use jm2d_shared::error::{PotentialError, SampleError};
use jm2d_shared::gmm::{Component, Gmm};
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::rng::{Lane, stream};
use jm2d_shared::{NoiseSchedule, Potential};

/// V(x, k) = exp(−|x − k − c|²/(2 s²)) with a Gaussian prior p0(k) = N(0, I): the joint of a
/// Gaussian planner and this potential is Gaussian, so the noisy joint score is closed-form.
#[derive(Debug, Clone)]
pub struct GaussianCoupling {
    pub dim: usize,
    pub c: f64,
    pub s: f64,
}

impl Potential for GaussianCoupling {
    fn x_dim(&self) -> usize {
        self.dim
    }
    fn k_dim(&self) -> usize {
        self.dim
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        let d = self.dim;
        for j in 0..nx {
            for l in 0..nk {
                let mut e = 0.0;
                let mut prior = 0.0;
                for t in 0..d {
                    let (x, k) = (xs[j * d + t] as f64, ks[l * d + t] as f64);
                    e += (x - k - self.c).powi(2);
                    prior += k * k;
                }
                out[j * nk + l] = -0.5 * e / (self.s * self.s) - 0.5 * prior;
            }
        }
        Ok(())
    }
}

/// A one-component "mixture": p_θ(x) = N(μ, σ² I).
pub fn gaussian_prior(dim: usize, mean: f64, std: f64) -> Gmm {
    Gmm::new(vec![Component {
        weight: 1.0,
        mean: vec![mean; dim],
        std,
    }])
    .expect("valid")
}

/// A backend whose clean candidates are *exact* posterior draws p_θ(x0 | x_i) of a GMM prior, so
/// that the only approximation left is the importance-sampling estimator under test.
#[derive(Debug)]
pub struct ExactPosteriorBackend<'a, P> {
    pub gmm: Gmm,
    pub schedule: NoiseSchedule,
    pub potential: &'a P,
}

impl<P: Potential> StepBackend for ExactPosteriorBackend<'_, P> {
    fn x_dim(&self) -> usize {
        self.gmm.dim()
    }
    fn k_dim(&self) -> usize {
        self.potential.k_dim()
    }
    fn cond_dim(&self) -> usize {
        0
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }
    fn candidates(
        &mut self,
        spec: &ChainSpec,
        input: &StepInput<'_>,
        x_hat: &mut [f32],
        log_w: &mut [f64],
    ) -> Result<(), SampleError> {
        let (xd, kd, n, nk) = (self.x_dim(), self.k_dim(), input.n_chains, input.n_k);
        let alpha = spec.schedule.alpha(input.step * spec.substeps);
        for b in 0..input.particles {
            let xi: Vec<f64> = input.x_noisy[b * xd..(b + 1) * xd]
                .iter()
                .map(|v| *v as f64)
                .collect();
            for j in 0..n {
                let mut rng = stream(input.seed, input.step, b, Lane::Chain(j as u32));
                let s = self.gmm.sample_posterior(&xi, alpha, &mut rng);
                for (o, v) in x_hat[(b * n + j) * xd..(b * n + j + 1) * xd]
                    .iter_mut()
                    .zip(&s)
                {
                    *o = *v as f32;
                }
            }
            let xs = &x_hat[b * n * xd..(b + 1) * n * xd];
            let ks = &input.k_hat[b * nk * kd..(b + 1) * nk * kd];
            self.potential
                .log_weights(xs, n, ks, nk, &mut log_w[b * n * nk..(b + 1) * n * nk])?;
        }
        check_no_nan(log_w, 0)?;
        Ok(())
    }
    fn evaluate(
        &mut self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), SampleError> {
        self.potential.log_weights(xs, nx, ks, nk, out)?;
        Ok(())
    }
}
