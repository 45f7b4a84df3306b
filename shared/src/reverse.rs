//! One reverse diffusion step in DDIM form (paper Eq. 2) and the Tweedie clean estimate.
//!
//! With ε-prediction ε̂ and cumulative ᾱ_i → ᾱ_{i−1}:
//!   x̂0 = (x_i − √(1−ᾱ_i) ε̂)/√ᾱ_i,
//!   x_{i−1} = √ᾱ_{i−1} x̂0 + √(1 − ᾱ_{i−1} − σ_i²) ε̂ + σ_i z,
//!   σ_i = η √((1−ᾱ_{i−1})/(1−ᾱ_i)) √(1 − ᾱ_i/ᾱ_{i−1}).
//! η = 1 is DDPM (stochastic), η = 0 deterministic DDIM. (The score is s = −ε̂/√(1−ᾱ).)

/// σ_i of a DDIM step from cumulative `alpha` (ᾱ_i) to `alpha_prev` (ᾱ_{i−1}) with `eta`.
pub fn ddim_sigma(alpha: f64, alpha_prev: f64, eta: f64) -> f64 {
    if alpha >= 1.0 {
        return 0.0;
    }
    let v = (1.0 - alpha_prev) / (1.0 - alpha) * (1.0 - alpha / alpha_prev);
    eta * v.max(0.0).sqrt()
}

/// Tweedie estimate x̂0 = (x − √(1−ᾱ) ε̂)/√ᾱ, optionally clipped to [−c, c], written into `x0`.
pub fn tweedie(x: &[f32], eps: &[f32], alpha: f64, clip: Option<f32>, x0: &mut [f32]) {
    let sa = alpha.sqrt();
    let sb = (1.0 - alpha).max(0.0).sqrt();
    for ((o, xv), e) in x0.iter_mut().zip(x).zip(eps) {
        let v = ((*xv as f64 - sb * *e as f64) / sa) as f32;
        *o = match clip {
            Some(c) => v.clamp(-c, c),
            None => v,
        };
    }
}

/// ε implied by a (possibly clipped) clean estimate: ε̂ = (x − √ᾱ x̂0)/√(1−ᾱ).
pub fn eps_from_x0(x: &[f32], x0: &[f32], alpha: f64, eps: &mut [f32]) {
    let sa = alpha.sqrt();
    let sb = (1.0 - alpha).max(f64::MIN_POSITIVE).sqrt();
    for ((e, xv), c) in eps.iter_mut().zip(x).zip(x0) {
        *e = ((*xv as f64 - sa * *c as f64) / sb) as f32;
    }
}

/// In place: x ← √ᾱ_prev x̂0 + √(1−ᾱ_prev−σ²) ε̂ + σ z, for one row.
pub fn ddim_update(x: &mut [f32], x0: &[f32], eps: &[f32], alpha_prev: f64, sigma: f64, z: &[f32]) {
    let a = alpha_prev.sqrt();
    let b = (1.0 - alpha_prev - sigma * sigma).max(0.0).sqrt();
    for (((xv, c), e), zv) in x.iter_mut().zip(x0).zip(eps).zip(z) {
        *xv = (a * *c as f64 + b * *e as f64 + sigma * *zv as f64) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_one_is_ddpm_posterior_variance() {
        // DDPM posterior variance β̃ = (1−ᾱ_{t−1})/(1−ᾱ_t) β_t with β_t = 1 − ᾱ_t/ᾱ_{t−1}.
        let (a, ap) = (0.5, 0.8);
        let s = ddim_sigma(a, ap, 1.0);
        let beta = 1.0 - a / ap;
        assert!((s * s - (1.0 - ap) / (1.0 - a) * beta).abs() < 1e-12);
        assert_eq!(ddim_sigma(a, ap, 0.0), 0.0);
    }

    #[test]
    fn tweedie_inverts_forward_noise() {
        let x0 = [0.3f32, -0.7];
        let eps = [1.2f32, 0.4];
        let alpha = 0.36f64;
        let x: Vec<f32> = x0
            .iter()
            .zip(&eps)
            .map(|(c, e)| (alpha.sqrt() * *c as f64 + (1.0 - alpha).sqrt() * *e as f64) as f32)
            .collect();
        let mut rec = [0.0f32; 2];
        tweedie(&x, &eps, alpha, None, &mut rec);
        assert!((rec[0] - x0[0]).abs() < 1e-6 && (rec[1] - x0[1]).abs() < 1e-6);
    }
}
