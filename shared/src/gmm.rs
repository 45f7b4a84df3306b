//! Gaussian-mixture data with exact noisy scores and posteriors.
//!
//! Data p0(x) = Σ_c π_c N(μ_c, s_c² I) in R^d. Under the forward kernel N(√ᾱ x0, (1−ᾱ) I):
//!   p_ᾱ(x) = Σ_c π_c N(√ᾱ μ_c, v_c I),  v_c = ᾱ s_c² + 1 − ᾱ,
//!   ∇ log p_ᾱ(x) = −Σ_c r_c(x) (x − √ᾱ μ_c)/v_c,  ε*(x) = −√(1−ᾱ) ∇ log p_ᾱ(x),
//! and the posterior p(x0 | x) = Σ_c r_c(x) N(m_c, q_c I) with
//!   m_c = μ_c + (√ᾱ s_c²/v_c)(x − √ᾱ μ_c),  q_c = s_c² (1−ᾱ)/v_c,
//! where r_c(x) ∝ π_c N(x; √ᾱ μ_c, v_c I) are the component responsibilities.
//! Used as the exact denoiser in tests and in the Donut toy domain.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::denoiser::{Denoiser, NoiseLevel, check_shapes};
use crate::error::{ConfigError, DenoiseError, check_finite};
use crate::schedule::NoiseSchedule;

/// One isotropic component of a mixture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Component {
    pub weight: f64,
    pub mean: Vec<f64>,
    pub std: f64,
}

/// A Gaussian mixture with isotropic components.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gmm {
    dim: usize,
    components: Vec<Component>,
}

impl Gmm {
    /// Validates and normalises the weights.
    pub fn new(mut components: Vec<Component>) -> Result<Self, ConfigError> {
        let Some(first) = components.first() else {
            return Err(ConfigError::Zero {
                field: "components",
            });
        };
        let dim = first.mean.len();
        let mut total = 0.0;
        for c in &components {
            if c.mean.len() != dim {
                return Err(ConfigError::DimensionMismatch {
                    field: "components.mean",
                    expected: dim,
                    got: c.mean.len(),
                });
            }
            if !(c.weight.is_finite() && c.weight > 0.0) {
                return Err(ConfigError::OutOfRange {
                    field: "components.weight",
                    value: c.weight,
                    min: f64::MIN_POSITIVE,
                    max: f64::MAX,
                });
            }
            if !(c.std.is_finite() && c.std > 0.0) {
                return Err(ConfigError::OutOfRange {
                    field: "components.std",
                    value: c.std,
                    min: f64::MIN_POSITIVE,
                    max: f64::MAX,
                });
            }
            total += c.weight;
        }
        for c in &mut components {
            c.weight /= total;
        }
        Ok(Self { dim, components })
    }

    /// The product mixture of `self` over the first coordinates and `other` over the rest
    /// (|self|·|other| components): independent blocks, e.g. a start and a goal on the donut.
    pub fn product(&self, other: &Gmm) -> Gmm {
        let mut components = Vec::with_capacity(self.components.len() * other.components.len());
        for a in &self.components {
            for b in &other.components {
                // Isotropic components only: the product keeps isotropy when stds agree, and the
                // factory below only multiplies mixtures with a common component std.
                let mut mean = a.mean.clone();
                mean.extend_from_slice(&b.mean);
                components.push(Component {
                    weight: a.weight * b.weight,
                    mean,
                    std: a.std.max(b.std),
                });
            }
        }
        Gmm {
            dim: self.dim + other.dim,
            components,
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn components(&self) -> &[Component] {
        &self.components
    }

    /// Responsibilities r_c(x) at cumulative `alpha` into `r` (len = #components).
    pub fn responsibilities(&self, x: &[f64], alpha: f64, r: &mut [f64]) {
        let sa = alpha.sqrt();
        let mut max = f64::NEG_INFINITY;
        for (c, rc) in self.components.iter().zip(r.iter_mut()) {
            let v = alpha * c.std * c.std + 1.0 - alpha;
            let d2: f64 = x
                .iter()
                .zip(&c.mean)
                .map(|(xv, m)| (xv - sa * m).powi(2))
                .sum();
            *rc = c.weight.ln() - 0.5 * self.dim as f64 * v.ln() - 0.5 * d2 / v;
            max = max.max(*rc);
        }
        let mut sum = 0.0;
        for rc in r.iter_mut() {
            *rc = (*rc - max).exp();
            sum += *rc;
        }
        for rc in r.iter_mut() {
            *rc /= sum;
        }
    }

    /// Exact score ∇ log p_ᾱ(x) into `score`.
    pub fn score(&self, x: &[f64], alpha: f64, score: &mut [f64]) {
        let mut r = vec![0.0; self.components.len()];
        self.responsibilities(x, alpha, &mut r);
        let sa = alpha.sqrt();
        score.iter_mut().for_each(|s| *s = 0.0);
        for (c, rc) in self.components.iter().zip(&r) {
            let v = alpha * c.std * c.std + 1.0 - alpha;
            for ((s, xv), m) in score.iter_mut().zip(x).zip(&c.mean) {
                *s -= rc * (xv - sa * m) / v;
            }
        }
    }

    /// Log density of clean data, log p0(x).
    pub fn log_density(&self, x: &[f64]) -> f64 {
        let mut terms = Vec::with_capacity(self.components.len());
        for c in &self.components {
            let v = c.std * c.std;
            let d2: f64 = x.iter().zip(&c.mean).map(|(a, m)| (a - m).powi(2)).sum();
            terms.push(
                c.weight.ln()
                    - 0.5 * self.dim as f64 * (2.0 * std::f64::consts::PI * v).ln()
                    - 0.5 * d2 / v,
            );
        }
        let max = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        max + terms.iter().map(|t| (t - max).exp()).sum::<f64>().ln()
    }

    /// One draw from the clean data p0.
    pub fn sample(&self, rng: &mut impl Rng) -> Vec<f64> {
        let c = self.pick(rng, |c| c.weight);
        let comp = &self.components[c];
        comp.mean
            .iter()
            .map(|m| {
                let z: f64 = StandardNormal.sample(rng);
                m + comp.std * z
            })
            .collect()
    }

    /// One exact draw from the posterior p(x0 | x) at cumulative `alpha`.
    pub fn sample_posterior(&self, x: &[f64], alpha: f64, rng: &mut impl Rng) -> Vec<f64> {
        let mut r = vec![0.0; self.components.len()];
        self.responsibilities(x, alpha, &mut r);
        let c = {
            let u: f64 = rng.random();
            let mut acc = 0.0;
            let mut pick = r.len() - 1;
            for (i, ri) in r.iter().enumerate() {
                acc += ri;
                if u < acc {
                    pick = i;
                    break;
                }
            }
            pick
        };
        let comp = &self.components[c];
        let s2 = comp.std * comp.std;
        let v = alpha * s2 + 1.0 - alpha;
        let gain = alpha.sqrt() * s2 / v;
        let q = (s2 * (1.0 - alpha) / v).sqrt();
        x.iter()
            .zip(&comp.mean)
            .map(|(xv, m)| {
                let z: f64 = StandardNormal.sample(rng);
                m + gain * (xv - alpha.sqrt() * m) + q * z
            })
            .collect()
    }

    fn pick(&self, rng: &mut impl Rng, w: impl Fn(&Component) -> f64) -> usize {
        let u: f64 = rng.random();
        let mut acc = 0.0;
        for (i, c) in self.components.iter().enumerate() {
            acc += w(c);
            if u < acc {
                return i;
            }
        }
        self.components.len() - 1
    }
}

/// The exact ε-predictor of a [`Gmm`] under a training schedule: ε*(x) = −√(1−ᾱ) ∇ log p_ᾱ(x).
#[derive(Debug, Clone)]
pub struct GmmDenoiser {
    gmm: Gmm,
    schedule: NoiseSchedule,
}

impl GmmDenoiser {
    pub fn new(gmm: Gmm, schedule: NoiseSchedule) -> Self {
        Self { gmm, schedule }
    }

    pub fn gmm(&self) -> &Gmm {
        &self.gmm
    }
}

impl Denoiser for GmmDenoiser {
    fn x_dim(&self) -> usize {
        self.gmm.dim
    }
    fn cond_dim(&self) -> usize {
        0
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        let rows = check_shapes(self, x, cond, eps)?;
        check_finite("x", x).map_err(|e| DenoiseError::Other(e.to_string()))?;
        let d = self.gmm.dim;
        let alpha = level.alpha_bar;
        let sb = (1.0 - alpha).sqrt();
        let mut xr = vec![0.0f64; d];
        let mut score = vec![0.0f64; d];
        let mut r = vec![0.0f64; self.gmm.components.len()];
        let sa = alpha.sqrt();
        for row in 0..rows {
            for (a, b) in xr.iter_mut().zip(&x[row * d..(row + 1) * d]) {
                *a = *b as f64;
            }
            // Inline of `score` reusing buffers (this is the Donut's hot loop).
            self.gmm.responsibilities(&xr, alpha, &mut r);
            score.iter_mut().for_each(|s| *s = 0.0);
            for (c, rc) in self.gmm.components.iter().zip(&r) {
                if *rc < 1e-300 {
                    continue;
                }
                let v = alpha * c.std * c.std + 1.0 - alpha;
                for ((s, xv), m) in score.iter_mut().zip(&xr).zip(&c.mean) {
                    *s -= rc * (xv - sa * m) / v;
                }
            }
            for (e, s) in eps[row * d..(row + 1) * d].iter_mut().zip(&score) {
                *e = (-sb * s) as f32;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn two_modes() -> Gmm {
        Gmm::new(vec![
            Component {
                weight: 1.0,
                mean: vec![-1.0, 0.0],
                std: 0.3,
            },
            Component {
                weight: 3.0,
                mean: vec![1.0, 0.5],
                std: 0.2,
            },
        ])
        .expect("valid")
    }

    #[test]
    fn score_matches_finite_difference_of_log_density() {
        let g = two_modes();
        let alpha = 0.4;
        let x = [0.3, -0.2];
        let mut s = [0.0; 2];
        g.score(&x, alpha, &mut s);
        // log p_ᾱ is the log density of the mixture with means √ᾱ μ and variances v_c.
        let noisy = Gmm::new(
            g.components()
                .iter()
                .map(|c| Component {
                    weight: c.weight,
                    mean: c.mean.iter().map(|m| alpha.sqrt() * m).collect(),
                    std: (alpha * c.std * c.std + 1.0 - alpha).sqrt(),
                })
                .collect(),
        )
        .expect("valid");
        for d in 0..2 {
            let h = 1e-5;
            let mut xp = x;
            let mut xm = x;
            xp[d] += h;
            xm[d] -= h;
            let fd = (noisy.log_density(&xp) - noisy.log_density(&xm)) / (2.0 * h);
            assert!((fd - s[d]).abs() < 1e-6, "dim {d}: fd {fd} vs {}", s[d]);
        }
    }

    #[test]
    fn posterior_mean_is_tweedie() {
        // E[x0 | x] = (x + (1−ᾱ) ∇log p)/√ᾱ (Tweedie); check the exact posterior sampler against it.
        let g = two_modes();
        let alpha = 0.5;
        let x = [0.2, 0.1];
        let mut s = [0.0; 2];
        g.score(&x, alpha, &mut s);
        let tweedie: Vec<f64> = (0..2)
            .map(|d| (x[d] + (1.0 - alpha) * s[d]) / alpha.sqrt())
            .collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 200_000;
        let mut mean = [0.0; 2];
        for _ in 0..n {
            let p = g.sample_posterior(&x, alpha, &mut rng);
            mean[0] += p[0] / n as f64;
            mean[1] += p[1] / n as f64;
        }
        for d in 0..2 {
            assert!(
                (mean[d] - tweedie[d]).abs() < 0.01,
                "dim {d}: {} vs {}",
                mean[d],
                tweedie[d]
            );
        }
    }
}
