//! Thm. 1: the Monte-Carlo joint score estimate converges to the exact joint score.
//!
//! Gaussian planner p_θ(x) = N(μ, σx² I), Gaussian prior p0(k) = N(0, I) and Gaussian coupling
//! V = exp(−|x − k − c|²/(2 s²)): per coordinate, (x0, k0) is jointly Gaussian with precision
//! P = [[1/σx² + 1/s², −1/s²], [−1/s², 1 + 1/s²]] and linear term h = [μ/σx² + c/s², −c/s²].
//! Under the forward kernels y_i = D y0 + noise with D = diag(√ᾱx, √ᾱk), the noisy joint is
//! N(D m, D Σ D + diag(1−ᾱx, 1−ᾱk)) and its score is −Cov⁻¹ (y − D m).

mod common;

use common::{ExactPosteriorBackend, GaussianCoupling, gaussian_prior};
use jm2d_shared::{Jm2dConfig, Jm2dSampler, NoiseSchedule};
use nalgebra::{Matrix2, Vector2};

const MU: f64 = 0.3;
const SX: f64 = 0.5;
const C: f64 = 0.2;
const S: f64 = 0.7;

fn exact_score(x: f64, k: f64, ax: f64, ak: f64) -> (f64, f64) {
    let p = Matrix2::new(
        1.0 / (SX * SX) + 1.0 / (S * S),
        -1.0 / (S * S),
        -1.0 / (S * S),
        1.0 + 1.0 / (S * S),
    );
    let h = Vector2::new(MU / (SX * SX) + C / (S * S), -C / (S * S));
    let sigma = p.try_inverse().expect("positive definite");
    let m = sigma * h;
    let d = Matrix2::new(ax.sqrt(), 0.0, 0.0, ak.sqrt());
    let cov = d * sigma * d + Matrix2::new(1.0 - ax, 0.0, 0.0, 1.0 - ak);
    let s = -(cov.try_inverse().expect("positive definite")) * (Vector2::new(x, k) - d * m);
    (s[0], s[1])
}

/// Mean squared error of the estimate over `reps` seeds at one noisy state, level `i`.
fn mse(n: usize, reps: u64, i: usize) -> (f64, f64) {
    let dim = 1;
    let potential = GaussianCoupling { dim, c: C, s: S };
    let schedule = NoiseSchedule::cosine(100).expect("valid");
    let backend = ExactPosteriorBackend {
        gmm: gaussian_prior(dim, MU, SX),
        schedule,
        potential: &potential,
    };
    let config = Jm2dConfig {
        n_chains: n,
        n_k: n,
        clip_x: None,
        ..Jm2dConfig::default()
    };
    let mut sampler = Jm2dSampler::new(backend, config).expect("valid config");
    let (sx_sched, sk_sched) = sampler.schedules();
    let (ax, ak) = (sx_sched.alpha(i), sk_sched.alpha(i));
    let (x, k) = (0.4f32, -0.3f32);
    let (ex, ek) = exact_score(x as f64, k as f64, ax, ak);
    let mut err = 0.0;
    for seed in 0..reps {
        let (sx, sk) = sampler
            .score_estimate(seed, i, &[x], &[k], &[])
            .expect("estimate");
        err += ((sx[0] - ex).powi(2) + (sk[0] - ek).powi(2)) / reps as f64;
    }
    (err, ex * ex + ek * ek)
}

#[test]
fn mc_joint_score_converges_to_the_exact_score() {
    for i in [5usize, 15, 25] {
        let (small, scale) = mse(16, 40, i);
        let (large, _) = mse(1024, 40, i);
        // IS error variance falls as 1/N: 64× more candidates should cut the MSE by far more than 8×.
        assert!(
            large < small / 8.0,
            "level {i}: mse(N=1024) = {large:e} vs mse(N=16) = {small:e}"
        );
        // And the large-N estimate is close in relative terms.
        assert!(
            large < 0.01 * scale.max(1e-3),
            "level {i}: mse {large:e} vs |score|² {scale:e}"
        );
    }
}
