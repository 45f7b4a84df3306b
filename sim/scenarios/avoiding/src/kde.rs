//! A planner without training: the exact denoiser of a Gaussian kernel density estimate of the
//! demonstration windows (in normalised units). Used by tests, and as a reference planner when no
//! trained model is at hand: it is the Bayes-optimal denoiser for its (smoothed) data.

use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::error::DenoiseError;
use jm2d_shared::{ConfigError, Denoiser, NoiseLevel, NoiseSchedule};

use crate::expert::Demo;
use crate::plan::{PlanCodec, X_DIM, windows};

/// Raw windows (n × 48) of `demos`, every `stride`-th one.
pub fn demo_windows(demos: &[Demo], stride: usize) -> Vec<f32> {
    let mut all = Vec::new();
    for d in demos {
        windows(d, &mut all);
    }
    all.chunks_exact(X_DIM)
        .step_by(stride.max(1))
        .flatten()
        .copied()
        .collect()
}

/// Per-dimension (min, max) of raw rows.
pub fn min_max(rows: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::INFINITY; X_DIM];
    let mut hi = vec![f32::NEG_INFINITY; X_DIM];
    for r in rows.chunks_exact(X_DIM) {
        for (d, v) in r.iter().enumerate() {
            lo[d] = lo[d].min(*v);
            hi[d] = hi[d].max(*v);
        }
    }
    (lo, hi)
}

/// The exact denoiser of an isotropic Gaussian KDE p(x0) = (1/n) Σ_c N(x0; μ_c, σ² I) (normalised
/// units), for inputs whose `known` coordinates hold *clean* values (as [`crate::plan::Inpainting`]
/// supplies them): the component weights are r_c ∝ N(s; μ_c,known, σ²) ·
/// N(x_free; √ᾱ μ_c,free, (ᾱσ² + 1 − ᾱ) I), the clean estimate of the free coordinates is
/// Σ_c r_c (μ_c + √ᾱ σ² (x − √ᾱ μ_c)/(ᾱσ² + 1 − ᾱ)), and ε = (x − √ᾱ x̂0)/√(1 − ᾱ). On the known
/// coordinates ε is left for the wrapper to set.
#[derive(Debug, Clone)]
pub struct KdeDenoiser {
    means: Vec<f32>,
    dim: usize,
    std: f64,
    known: Vec<bool>,
    schedule: NoiseSchedule,
}

impl KdeDenoiser {
    pub fn new(
        means: Vec<f32>,
        dim: usize,
        std: f64,
        known: &[usize],
        schedule: NoiseSchedule,
    ) -> Result<Self, ConfigError> {
        if dim == 0 || means.is_empty() || !means.len().is_multiple_of(dim) {
            return Err(ConfigError::DimensionMismatch {
                field: "means",
                expected: dim,
                got: means.len(),
            });
        }
        if !(std.is_finite() && std > 0.0) {
            return Err(ConfigError::OutOfRange {
                field: "std",
                value: std,
                min: f64::MIN_POSITIVE,
                max: f64::MAX,
            });
        }
        let mut mask = vec![false; dim];
        for k in known {
            if *k >= dim {
                return Err(ConfigError::DimensionMismatch {
                    field: "known",
                    expected: dim,
                    got: *k,
                });
            }
            mask[*k] = true;
        }
        Ok(Self {
            means,
            dim,
            std,
            known: mask,
            schedule,
        })
    }
}

impl Denoiser for KdeDenoiser {
    fn x_dim(&self) -> usize {
        self.dim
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
        let d = self.dim;
        let a = level.alpha_bar;
        let (sa, s2) = (a.sqrt(), self.std * self.std);
        let var_free = a * s2 + 1.0 - a;
        let gain = sa * s2 / var_free;
        let n = self.means.len() / d;
        let mut logw = vec![0.0f64; n];
        let mut x0 = vec![0.0f64; d];
        for r in 0..rows {
            let xr = &x[r * d..(r + 1) * d];
            for (c, lw) in logw.iter_mut().enumerate() {
                let mu = &self.means[c * d..(c + 1) * d];
                let mut acc = 0.0;
                for k in 0..d {
                    acc += if self.known[k] {
                        (xr[k] as f64 - mu[k] as f64).powi(2) / s2
                    } else {
                        (xr[k] as f64 - sa * mu[k] as f64).powi(2) / var_free
                    };
                }
                *lw = -0.5 * acc;
            }
            let m = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut total = 0.0;
            x0.iter_mut().for_each(|v| *v = 0.0);
            for (c, lw) in logw.iter().enumerate() {
                let w = (lw - m).exp();
                if w < 1e-12 {
                    continue;
                }
                total += w;
                let mu = &self.means[c * d..(c + 1) * d];
                for k in 0..d {
                    x0[k] += w * (mu[k] as f64 + gain * (xr[k] as f64 - sa * mu[k] as f64));
                }
            }
            let sb = (1.0 - a).max(f64::MIN_POSITIVE).sqrt();
            for k in 0..d {
                eps[r * d + k] = ((xr[k] as f64 - sa * x0[k] / total) / sb) as f32;
            }
        }
        Ok(())
    }
}

/// The KDE denoiser (bandwidth `std` in normalised units) of raw `rows`, with its codec; the
/// coordinates `known` are treated as clean (inpainted) values.
pub fn kde_denoiser(
    rows: &[f32],
    std: f64,
    known: &[usize],
    schedule: NoiseSchedule,
) -> Result<(KdeDenoiser, PlanCodec), ConfigError> {
    let (lo, hi) = min_max(rows);
    let codec = PlanCodec::from_min_max(&lo, &hi);
    let mut means = vec![0.0f32; rows.len()];
    for (r, out) in rows.chunks_exact(X_DIM).zip(means.chunks_exact_mut(X_DIM)) {
        let raw: Vec<f64> = r.iter().map(|v| *v as f64).collect();
        codec.normalize(&raw, out);
    }
    Ok((KdeDenoiser::new(means, X_DIM, std, known, schedule)?, codec))
}
