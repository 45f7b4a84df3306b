//! Exact regression targets for the trainer ([`crate::train::EpsTarget::Kde`]): E[ε | x_τ] under
//! an isotropic Gaussian kernel density estimate of the training rows, instead of the one ε that
//! was drawn.
//!
//! Why: the denoising loss's minimiser is E[ε | x_τ]; the drawn ε is an unbiased but very noisy
//! sample of it (at high noise it is almost pure noise), so a network trained on it learns each
//! mode's weight at a decision point from few effective samples. Regressing onto the
//! expectation itself has the same minimiser for the KDE's data without the sampling variance.
//!
//! The model (normalised units): p(x₀) = (1/n) Σ_c N(x₀; μ_c, σ² I). Known (inpainted)
//! coordinates hold *clean* values, as the trainer's inputs do: the component weights are
//! r_c ∝ N(s; μ_c,known, σ²) · N(x_free; √ᾱ μ_c,free, v I), v = ᾱσ² + 1 − ᾱ, the clean estimate
//! of the free coordinates is Σ_c r_c (μ_c + g (x − √ᾱ μ_c)), g = √ᾱ σ² / v, and
//! ε = (x − √ᾱ x̂₀)/√(1 − ᾱ). Each row has its own ᾱ (a training batch mixes timesteps), so the
//! log-weights of a batch are one GEMM U Mᵀ (rows × components) plus a rank-2 bias, and the
//! weighted means one GEMM R M: the cost is 2 × rows × components × x_dim multiply-adds.

use crate::gemm::{gemm, rm, rm_mut};

use super::config::TrainError;

/// E[ε | x_τ] of a Gaussian KDE over (normalised) rows; see the module docs.
#[derive(Debug, Clone)]
pub struct KdeTeacher {
    /// Components × x_dim, row-major (normalised units).
    means: Vec<f32>,
    /// Per component: Σ over known coordinates of μ², and over free ones.
    sq_known: Vec<f32>,
    sq_free: Vec<f32>,
    known: Vec<bool>,
    dim: usize,
    std: f64,
}

impl KdeTeacher {
    /// A teacher over every `stride`-th row of `rows` (n × `dim`, normalised), kernel std `std`
    /// (normalised units), coordinates `known` conditioned clean.
    pub fn new(
        rows: &[f32],
        dim: usize,
        stride: usize,
        std: f64,
        known: &[usize],
    ) -> Result<Self, TrainError> {
        let bad = |field: &'static str, value: String, reason: &str| TrainError::Config {
            field,
            value,
            reason: reason.to_string(),
        };
        if dim == 0 || rows.is_empty() || !rows.len().is_multiple_of(dim) {
            return Err(bad(
                "target.rows",
                rows.len().to_string(),
                &format!("must be a non-empty multiple of x_dim = {dim}"),
            ));
        }
        if stride == 0 {
            return Err(bad("target.stride", "0".into(), "must be at least 1"));
        }
        if !(std.is_finite() && std > 0.0) {
            return Err(bad("target.std", std.to_string(), "must be > 0"));
        }
        let mut mask = vec![false; dim];
        for &k in known {
            if k >= dim {
                return Err(bad(
                    "inpaint",
                    k.to_string(),
                    &format!("coordinate must be < x_dim = {dim}"),
                ));
            }
            mask[k] = true;
        }
        let means: Vec<f32> = rows
            .chunks_exact(dim)
            .step_by(stride)
            .flatten()
            .copied()
            .collect();
        let (mut sq_known, mut sq_free) = (Vec::new(), Vec::new());
        for mu in means.chunks_exact(dim) {
            let (mut k, mut f) = (0.0f64, 0.0f64);
            for (d, v) in mu.iter().enumerate() {
                let v2 = (*v as f64).powi(2);
                if mask[d] { k += v2 } else { f += v2 }
            }
            sq_known.push(k as f32);
            sq_free.push(f as f32);
        }
        Ok(Self {
            means,
            sq_known,
            sq_free,
            known: mask,
            dim,
            std,
        })
    }

    /// Components in the mixture.
    pub fn components(&self) -> usize {
        self.sq_known.len()
    }

    /// Multiply-adds of one row's target (the two GEMMs).
    pub fn flops_per_row(&self) -> f64 {
        2.0 * (self.components() * self.dim) as f64
    }

    /// ε targets (rows × x_dim) for inputs `x` (rows × x_dim, known coordinates clean) whose row
    /// r was noised to `alpha_bar[r]`, split over `threads` row shards. The known coordinates'
    /// targets are written 0 (they carry no loss). Panics when `x` or `eps` is not
    /// `alpha_bar.len()` × x_dim (the trainer sizes them; a mismatch is a bug, not input).
    pub fn eps(&self, alpha_bar: &[f64], x: &[f32], eps: &mut [f32], threads: usize) {
        let d = self.dim;
        let rows = alpha_bar.len();
        assert_eq!(x.len(), rows * d, "x must be rows × x_dim");
        assert_eq!(eps.len(), rows * d, "eps must be rows × x_dim");
        let shards = threads.clamp(1, rows.max(1));
        let per = rows.div_ceil(shards);
        if shards == 1 {
            self.eps_block(alpha_bar, x, eps);
            return;
        }
        std::thread::scope(|s| {
            for ((ab, xs), es) in alpha_bar
                .chunks(per)
                .zip(x.chunks(per * d))
                .zip(eps.chunks_mut(per * d))
            {
                s.spawn(move || self.eps_block(ab, xs, es));
            }
        });
    }

    fn eps_block(&self, alpha_bar: &[f64], x: &[f32], eps: &mut [f32]) {
        let (d, n, rows) = (self.dim, self.components(), alpha_bar.len());
        let s2 = self.std * self.std;
        // U: the coefficients of μ_c in each row's log-weight (rows × dim).
        let mut u = vec![0.0f32; rows * d];
        let mut beta = vec![0.0f32; rows];
        for (r, &a) in alpha_bar.iter().enumerate() {
            let v = a * s2 + 1.0 - a;
            beta[r] = (a / v) as f32;
            for k in 0..d {
                let xk = x[r * d + k] as f64;
                u[r * d + k] = if self.known[k] {
                    xk / s2
                } else {
                    a.sqrt() * xk / v
                } as f32;
            }
        }
        let mut logits = vec![0.0f32; rows * n];
        gemm(
            rm_mut(&mut logits, rows, n),
            false,
            rm(&u, rows, d),
            rm(&self.means, n, d).transpose(),
        );
        let inv_s2 = (1.0 / s2) as f32;
        for (r, row) in logits.chunks_exact_mut(n).enumerate() {
            let mut top = f32::NEG_INFINITY;
            for (c, l) in row.iter_mut().enumerate() {
                *l -= 0.5 * (inv_s2 * self.sq_known[c] + beta[r] * self.sq_free[c]);
                top = top.max(*l);
            }
            let mut total = 0.0f64;
            for l in row.iter_mut() {
                // Below e^-40 relative to the best a component cannot move an f32 mean.
                let w = if *l - top > -40.0 {
                    (*l - top).exp()
                } else {
                    0.0
                };
                *l = w;
                total += w as f64;
            }
            let inv = (1.0 / total) as f32;
            row.iter_mut().for_each(|w| *w *= inv);
        }
        // Σ_c r_c μ_c (rows × dim).
        let mut mean = vec![0.0f32; rows * d];
        gemm(
            rm_mut(&mut mean, rows, d),
            false,
            rm(&logits, rows, n),
            rm(&self.means, n, d),
        );
        for (r, &a) in alpha_bar.iter().enumerate() {
            let (sa, v) = (a.sqrt(), a * s2 + 1.0 - a);
            let g = sa * s2 / v;
            let s1m = (1.0 - a).sqrt();
            for k in 0..d {
                let i = r * d + k;
                eps[i] = if self.known[k] {
                    0.0
                } else {
                    let xk = x[i] as f64;
                    let x0 = (1.0 - g * sa) * mean[i] as f64 + g * xk;
                    ((xk - sa * x0) / s1m) as f32
                };
            }
        }
    }
}
