//! `noise_scale` (DPCC's and the released Avoiding code's 0.5) against the closed form: for data
//! N(0, 1) the exact ε-predictor gives x̂0 = √ᾱ_i x_i and ε̂ = √(1−ᾱ_i) x_i, so every reverse step
//! is linear, x_{i−1} = a_i x_i + s σ_i z with a_i = √ᾱ_{i−1} √ᾱ_i + √(1−ᾱ_{i−1}−σ_i²) √(1−ᾱ_i),
//! and the final variance follows from v_I = s² by v_{i−1} = a_i² v_i + s² σ_i². The sampled
//! variance must match it at s = 1 (the textbook sampler, unchanged) and at s = 0.5.

use jm2d_shared::baselines::{PlainSettings, sample_planner};
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::reverse::ddim_sigma;
use jm2d_shared::{Denoiser, NoiseSchedule};

fn exact_final_variance(den: &GmmDenoiser, steps: usize, s: f64) -> f64 {
    let sched = den.train_schedule().strided(steps).expect("valid");
    let mut v = s * s;
    for i in (1..=steps).rev() {
        let (al, ap) = (sched.alpha(i), sched.alpha(i - 1));
        let sigma = ddim_sigma(al, ap, 1.0);
        let a =
            ap.sqrt() * al.sqrt() + (1.0 - ap - sigma * sigma).max(0.0).sqrt() * (1.0 - al).sqrt();
        v = a * a * v + s * s * sigma * sigma;
    }
    v
}

#[test]
fn scaled_noise_gives_the_closed_form_variance_and_one_is_the_textbook_sampler() {
    let prior = Gmm::new(vec![Component {
        weight: 1.0,
        mean: vec![0.0],
        std: 1.0,
    }])
    .expect("valid");
    let den = GmmDenoiser::new(prior, NoiseSchedule::cosine(100).expect("valid"));
    let n = 20_000;
    for s in [1.0, 0.5] {
        let x = sample_planner(
            &den,
            PlainSettings {
                steps: 20,
                eta: 1.0,
                clip: None,
                noise_scale: s,
            },
            3,
            n,
            &[],
        )
        .expect("sample");
        let mean = x.iter().map(|v| *v as f64).sum::<f64>() / n as f64;
        let var = x.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let exact = exact_final_variance(&den, 20, s);
        // The standard error of a sample variance is ≈ v √(2/n) ≈ 0.01 v here.
        assert!(
            (var - exact).abs() < 0.05 * exact && mean.abs() < 0.03,
            "s = {s}: var {var} vs exact {exact}, mean {mean}"
        );
        // (Even s = 1 ends below the data's variance 1 at 20 coarse steps: the step plugs in
        // E[x0 | x_i] instead of sampling x0 — 0.81 here.)
        if s == 0.5 {
            assert!(exact < 0.3, "s = 0.5 concentrates the samples: {exact}");
        }
    }
}
