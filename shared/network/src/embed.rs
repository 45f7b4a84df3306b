//! Sinusoidal timestep embedding, bit-for-bit the formula of Diffusion Policy's `SinusoidalPosEmb`:
//! with h = dim/2 and f_i = exp(−i·ln(10000)/(h − 1)) for i = 0..h,
//! temb(τ) = [sin(τ f_0), …, sin(τ f_{h−1}), cos(τ f_0), …, cos(τ f_{h−1})].
//! Computed in f64 and rounded, so that Rust and NumPy agree to the last bit or so.

/// Writes temb(`timestep`) into `out` (len = dim, even, ≥ 4).
pub fn sinusoidal(timestep: usize, out: &mut [f32]) {
    let half = out.len() / 2;
    let step = (10_000f64).ln() / (half as f64 - 1.0);
    let t = timestep as f64;
    for i in 0..half {
        let arg = t * (-(i as f64) * step).exp();
        out[i] = arg.sin() as f32;
        out[half + i] = arg.cos() as f32;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn timestep_zero_is_sin0_cos0() {
        let mut e = [9.0f32; 8];
        super::sinusoidal(0, &mut e);
        assert_eq!(e, [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        super::sinusoidal(3, &mut e);
        // f_0 = 1, f_{h−1} = 1e-4.
        assert!((e[0] - 3f32.sin()).abs() < 1e-7);
        assert!((e[7] - (3e-4f32).cos()).abs() < 1e-7);
    }
}
