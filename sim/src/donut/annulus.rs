//! The exact noisy score of the annulus data of the released Donut tasks.
//!
//! Data: r ~ U[r_min, r_max], θ ~ U[0, 2π), x_0 = r (cos θ, sin θ) (uniform in radius, so denser
//! inside). Under the forward kernel N(√ᾱ x_0, (1 − ᾱ) I) with s = √ᾱ, v = 1 − ᾱ and ρ = |y|, the
//! angle integrates in closed form (a von Mises integral):
//!   p(y | r) = (2πv)⁻¹ exp(−(ρ² + s²r²)/(2v)) I₀(z),  z = s r ρ / v,
//!   E[x_0 | y, r] = r · A(z) · y/ρ,  A = I₁/I₀,
//! and only the radius is left, a smooth 1-D integral over [r_min, r_max] that the midpoint rule
//! takes with nodes spaced ≤ ¼ of the posterior's radial width √v/s (at least 16 nodes): a dense
//! mixture of uniform rings, near exact. Then E[x_0 | y] = (Σ_m w_m r_m A(z_m)) y/ρ with
//! w ∝ p(y | r_m), and ε* = (y − s E[x_0 | y])/√v.

use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

/// ln(e^{−z} I₀(z)) and I₁(z)/I₀(z) for z ≥ 0 (Abramowitz & Stegun 9.8.1–9.8.4; |relative
/// error| < 2·10⁻⁷ in I₀ and I₁).
pub fn log_i0e_and_ratio(z: f64) -> (f64, f64) {
    if z < 3.75 {
        let t = (z / 3.75) * (z / 3.75);
        let i0 = 1.0
            + t * (3.515_622_9
                + t * (3.089_942_4
                    + t * (1.206_749_2 + t * (0.265_973_2 + t * (0.036_076_8 + t * 0.004_581_3)))));
        let i1 = z
            * (0.5
                + t * (0.878_905_94
                    + t * (0.514_988_69
                        + t * (0.150_849_34
                            + t * (0.026_587_33 + t * (0.003_015_32 + t * 0.000_324_11))))));
        (i0.ln() - z, i1 / i0)
    } else {
        let u = 3.75 / z;
        let p0 = 0.398_942_28
            + u * (0.013_285_92
                + u * (0.002_253_19
                    + u * (-0.001_575_65
                        + u * (0.009_162_81
                            + u * (-0.020_577_06
                                + u * (0.026_355_37 + u * (-0.016_476_33 + u * 0.003_923_77)))))));
        let p1 = 0.398_942_28
            + u * (-0.039_880_24
                + u * (-0.003_620_18
                    + u * (0.001_638_01
                        + u * (-0.010_315_55
                            + u * (0.022_829_67
                                + u * (-0.028_953_12 + u * (0.017_876_54 - u * 0.004_200_59)))))));
        (p0.ln() - 0.5 * z.ln(), p1 / p0)
    }
}

/// The annulus denoiser: ε*(y) of the data r ~ U[r_min, r_max], θ ~ U[0, 2π) under `schedule`.
#[derive(Debug, Clone)]
pub struct AnnulusDenoiser {
    r_min: f64,
    r_max: f64,
    schedule: NoiseSchedule,
}

impl AnnulusDenoiser {
    /// Radii 0 ≤ r_min < r_max (validated by the scenario file that holds them).
    pub fn new(r_min: f64, r_max: f64, schedule: NoiseSchedule) -> Self {
        Self {
            r_min,
            r_max,
            schedule,
        }
    }

    /// Midpoint nodes for posterior radial width `width` = √v/s.
    fn nodes(&self, width: f64) -> usize {
        let span = self.r_max - self.r_min;
        ((4.0 * span / width).ceil() as usize).clamp(16, 4096)
    }

    /// E[x_0 | y] at cumulative `alpha` (y: 2 values).
    pub fn posterior_mean(&self, y: [f64; 2], alpha: f64) -> [f64; 2] {
        let (s, v) = (alpha.sqrt(), 1.0 - alpha);
        let rho = y[0].hypot(y[1]);
        if rho == 0.0 || v <= 0.0 {
            return if v <= 0.0 { y } else { [0.0, 0.0] };
        }
        let m = self.nodes(v.sqrt() / s);
        let h = (self.r_max - self.r_min) / m as f64;
        // Two passes (max, then weights) keep the log-sum-exp stable at tiny v.
        let mut max = f64::NEG_INFINITY;
        let log_lik = |r: f64| {
            let z = s * r * rho / v;
            let (l0, a) = log_i0e_and_ratio(z);
            (-(rho - s * r).powi(2) / (2.0 * v) + l0, a)
        };
        for q in 0..m {
            max = max.max(log_lik(self.r_min + (q as f64 + 0.5) * h).0);
        }
        let (mut sum, mut acc) = (0.0, 0.0);
        for q in 0..m {
            let r = self.r_min + (q as f64 + 0.5) * h;
            let (l, a) = log_lik(r);
            let w = (l - max).exp();
            sum += w;
            acc += w * r * a;
        }
        let radial = acc / sum;
        [radial * y[0] / rho, radial * y[1] / rho]
    }
}

impl Denoiser for AnnulusDenoiser {
    fn x_dim(&self) -> usize {
        2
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
        check_shapes(self, x, cond, eps)?;
        let a = level.alpha_bar;
        let (s, sd) = (a.sqrt(), (1.0 - a).max(f64::MIN_POSITIVE).sqrt());
        for (y, e) in x.chunks_exact(2).zip(eps.chunks_exact_mut(2)) {
            let y = [y[0] as f64, y[1] as f64];
            let m = self.posterior_mean(y, a);
            e[0] = ((y[0] - s * m[0]) / sd) as f32;
            e[1] = ((y[1] - s * m[1]) / sd) as f32;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// e^{−z} I_n(z) = (1/π) ∫_0^π e^{z(cos θ − 1)} cos(nθ) dθ by the trapezoid rule, which is
    /// spectrally accurate for this periodic integrand.
    fn bessel_scaled(n: i32, z: f64) -> f64 {
        let m = 200_000;
        let h = std::f64::consts::PI / m as f64;
        let f = |t: f64| (z * (t.cos() - 1.0)).exp() * (n as f64 * t).cos();
        let mut acc = 0.5 * (f(0.0) + f(std::f64::consts::PI));
        for q in 1..m {
            acc += f(q as f64 * h);
        }
        acc * h / std::f64::consts::PI
    }

    #[test]
    fn bessel_approximations_match_the_integral_form() {
        for z in [1e-3, 0.4, 2.0, 3.7, 3.8, 12.0, 150.0, 2000.0] {
            let (l0, a) = log_i0e_and_ratio(z);
            let (i0, i1) = (bessel_scaled(0, z), bessel_scaled(1, z));
            assert!((l0 - i0.ln()).abs() < 1e-6, "z {z}: {l0} vs {}", i0.ln());
            assert!((a - i1 / i0).abs() < 1e-6, "z {z}: {a} vs {}", i1 / i0);
        }
        assert_eq!(log_i0e_and_ratio(0.0), (0.0, 0.0));
    }

    /// E[x_0 | y] by brute force: a fine polar grid over the annulus, weights p0 · N(y; s x, v).
    fn brute_force_mean(y: [f64; 2], alpha: f64, a: f64, b: f64) -> [f64; 2] {
        let (s, v) = (alpha.sqrt(), 1.0 - alpha);
        let (nr, nt) = (1500, 3000);
        let (mut w_sum, mut mx, mut my) = (0.0, 0.0, 0.0);
        let mut logs = Vec::with_capacity(nr * nt);
        for i in 0..nr {
            let r = a + (i as f64 + 0.5) * (b - a) / nr as f64;
            for j in 0..nt {
                let t = 2.0 * std::f64::consts::PI * (j as f64 + 0.5) / nt as f64;
                let (px, py) = (r * t.cos(), r * t.sin());
                // p0 in the plane is ∝ 1/r, and the polar cell area is ∝ r: equal cell masses.
                let d2 = (y[0] - s * px).powi(2) + (y[1] - s * py).powi(2);
                logs.push((-d2 / (2.0 * v), px, py));
            }
        }
        let max = logs.iter().map(|l| l.0).fold(f64::NEG_INFINITY, f64::max);
        for (l, px, py) in logs {
            let w = (l - max).exp();
            w_sum += w;
            mx += w * px;
            my += w * py;
        }
        [mx / w_sum, my / w_sum]
    }

    #[test]
    fn posterior_mean_matches_brute_force_quadrature() {
        let d = AnnulusDenoiser::new(0.6, 1.0, NoiseSchedule::cosine(100).expect("valid"));
        for (y, alpha) in [
            ([0.3, 0.2], 0.3),
            ([0.75, -0.1], 0.9),
            ([0.0, 0.58], 0.995),
            ([-0.97, 0.05], 0.999),
        ] {
            let m = d.posterior_mean(y, alpha);
            let r = brute_force_mean(y, alpha, 0.6, 1.0);
            let err = (m[0] - r[0]).hypot(m[1] - r[1]);
            assert!(err < 2e-3, "y {y:?} ᾱ {alpha}: {m:?} vs {r:?}");
        }
    }

    #[test]
    fn predict_eps_is_the_tweedie_inverse_of_the_posterior_mean() {
        let sched = NoiseSchedule::cosine(100).expect("valid");
        let d = AnnulusDenoiser::new(0.6, 1.0, sched);
        let level = NoiseLevel {
            timestep: 40,
            alpha_bar: 0.5,
        };
        let x = [0.4f32, -0.3, 0.0, 0.0];
        let mut e = [0.0f32; 4];
        d.predict_eps(level, &x, &[], &mut e).expect("shapes");
        let m = d.posterior_mean([0.4, -0.3], 0.5);
        let x0 = (0.4 - 0.5f64.sqrt() * e[0] as f64) / 0.5f64.sqrt();
        assert!((x0 - m[0]).abs() < 1e-5);
        // At the origin the posterior mean is 0 by symmetry.
        assert_eq!(e[2], 0.0);
        assert!(d.predict_eps(level, &x[..3], &[], &mut e[..3]).is_err());
    }
}
