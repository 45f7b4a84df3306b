//! The model-based side of the sampler: the noise-level k schedule, the final k refinement and
//! the settings that need backend support.

mod common;

use jm2d_shared::baselines::mbd_given_x;
use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::GmmDenoiser;
use jm2d_shared::potential::pairwise;
use jm2d_shared::sampler::KRefine;
use jm2d_shared::{
    ConfigError, InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseSchedule, Potential,
};

/// ℓ(x, k) = −(k − 0.3)²/0.01 on k ∈ R¹, feasible iff k ≥ 0.25 (x ∈ R² ignored): the optimum is
/// k* = 0.3 with ℓ = 0.
#[derive(Debug)]
struct Bowl;

impl Potential for Bowl {
    fn x_dim(&self) -> usize {
        2
    }
    fn k_dim(&self) -> usize {
        1
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        pairwise(self, xs, nx, ks, nk, out, |_, k| {
            let k = k[0] as f64;
            if k >= 0.25 {
                -(k - 0.3).powi(2) / 0.01
            } else {
                f64::NEG_INFINITY
            }
        })
    }
}

fn noise_level_config(steps: usize) -> Jm2dConfig {
    Jm2dConfig {
        steps,
        n_chains: 4,
        n_k: 8,
        k_levels: Some(100),
        k_beta_start: 1e-4,
        k_beta_end: 0.02,
        ..Jm2dConfig::default()
    }
}

#[test]
fn the_k_schedule_follows_the_noise_level_not_the_number_of_levels() {
    let d = GmmDenoiser::new(
        common::gaussian_prior(2, 0.2, 0.3),
        NoiseSchedule::cosine(100).expect("valid"),
    );
    let table = NoiseSchedule::linear_beta(100, 1e-4, 0.02).expect("valid");
    let mut top = Vec::new();
    for steps in [25, 50, 100] {
        let s = Jm2dSampler::new(
            InProcessBackend::new(&d, &Bowl, 4),
            noise_level_config(steps),
        )
        .expect("valid");
        let (x, k) = s.schedules();
        // Every level reads the table at the planner's timestep (T = L = 100: the same index).
        for i in 1..=steps {
            assert_eq!(
                k.alpha(i),
                table.alpha_bar(x.timestep(i)),
                "I {steps} level {i}"
            );
        }
        top.push(k.alpha(steps));
        // The per-I schedule of the default config does depend on I.
        let per_i = Jm2dSampler::new(
            InProcessBackend::new(&d, &Bowl, 4),
            Jm2dConfig {
                steps,
                ..Jm2dConfig::default()
            },
        )
        .expect("valid");
        top.push(per_i.schedules().1.alpha(steps));
    }
    assert_eq!(top[0], top[2]);
    assert_eq!(top[0], top[4]);
    assert!(
        top[1] > 10.0 * top[5],
        "per-I ᾱk_I: {} vs {}",
        top[1],
        top[5]
    );
}

#[test]
fn refinement_finds_the_closed_form_optimum_and_never_lowers_the_weight() {
    let x = [0.1f32, -0.2];
    let base = Jm2dConfig {
        steps: 10,
        n_k: 16,
        k_levels: Some(100),
        k_beta_end: 0.02,
        // The released schedule's noise is weak (ᾱk ≥ 0.37): without p0's box a bad start far
        // from the feasible half-line is never left; clipped candidates stay within reach.
        clip_k: Some(1.0),
        repair: false,
        ..Jm2dConfig::default()
    };
    let refined = Jm2dConfig {
        k_refine: Some(KRefine::default()),
        ..base.clone()
    };
    for seed in 0..8 {
        let (k0, lw0, _) = mbd_given_x(&Bowl, &x, &base, seed).expect("mbd");
        let (k1, lw1, _) = mbd_given_x(&Bowl, &x, &refined, seed).expect("mbd");
        assert!(
            lw1.is_finite(),
            "seed {seed}: refinement found no feasible k ({k0:?} {lw0} → {k1:?})"
        );
        assert!(lw1 >= lw0 || !lw0.is_finite(), "seed {seed}: {lw1} < {lw0}");
        // 10 rounds × 512 draws down to std 0.01: within 0.01 of k* (ℓ ≥ −0.01).
        assert!(
            (k1[0] - 0.3).abs() < 0.01,
            "seed {seed}: k {} (before {})",
            k1[0],
            k0[0]
        );
    }
}

#[test]
fn settings_a_backend_cannot_honour_are_refused_by_name() {
    let gmm = common::gaussian_prior(2, 0.2, 0.3);
    let schedule = NoiseSchedule::cosine(100).expect("valid");
    // A backend that does not implement own k candidates per plan candidate.
    let backend = common::ExactPosteriorBackend {
        gmm,
        schedule,
        potential: &Bowl,
    };
    let e = Jm2dSampler::new(
        backend,
        Jm2dConfig {
            k_per_x: true,
            ..noise_level_config(10)
        },
    )
    .err();
    assert!(
        matches!(
            e,
            Some(ConfigError::Unsupported {
                field: "k_per_x",
                ..
            })
        ),
        "{e:?}"
    );
    // A refinement deeper than the k table.
    let d = GmmDenoiser::new(
        common::gaussian_prior(2, 0.2, 0.3),
        NoiseSchedule::cosine(100).expect("valid"),
    );
    let e = Jm2dSampler::new(
        InProcessBackend::new(&d, &Bowl, 4),
        Jm2dConfig {
            k_refine: Some(KRefine {
                iterations: 10,
                samples: 8,
                level_stride: 20,
            }),
            ..noise_level_config(10)
        },
    )
    .err();
    assert!(
        matches!(e, Some(ConfigError::OutOfRange { field: "k_refine.level_stride", max, .. }) if max == 11.0),
        "{e:?}"
    );
}

/// A potential that records the range of every k it is asked about, then defers to `inner`.
#[derive(Debug)]
struct RecordingK<P> {
    inner: P,
    seen: std::sync::Mutex<(f32, f32)>,
}

impl<P> RecordingK<P> {
    fn new(inner: P) -> Self {
        Self {
            inner,
            seen: std::sync::Mutex::new((f32::INFINITY, f32::NEG_INFINITY)),
        }
    }
}

impl<P: Potential> Potential for RecordingK<P> {
    fn x_dim(&self) -> usize {
        self.inner.x_dim()
    }
    fn k_dim(&self) -> usize {
        self.inner.k_dim()
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        if let Ok(mut s) = self.seen.lock() {
            for k in ks {
                s.0 = s.0.min(*k);
                s.1 = s.1.max(*k);
            }
        }
        self.inner.log_weights(xs, nx, ks, nk, out)
    }
}

#[test]
fn a_per_dimension_k_box_bounds_every_candidate_and_the_result() {
    // Bowl's optimum k* = 0.3 lies below the box [0.5, 0.9]: the best admissible k is its face 0.5.
    let x = [0.1f32, -0.2];
    let config = Jm2dConfig {
        steps: 10,
        n_k: 16,
        k_levels: Some(100),
        k_beta_end: 0.02,
        clip_k_box: Some(vec![[0.5, 0.9]]),
        k_refine: Some(KRefine::default()),
        repair: false,
        ..Jm2dConfig::default()
    };
    for seed in 0..4 {
        let p = RecordingK::new(Bowl);
        let (k, lw, _) = mbd_given_x(&p, &x, &config, seed).expect("mbd");
        let (lo, hi) = *p.seen.lock().expect("lock");
        assert!(
            lo >= 0.5 && hi <= 0.9,
            "seed {seed}: candidates in [{lo}, {hi}]"
        );
        assert!(lw.is_finite(), "seed {seed}: {k:?}");
        // Clipping puts candidates on the face, so the refinement finds it exactly.
        assert!((k[0] - 0.5).abs() < 1e-6, "seed {seed}: k {}", k[0]);
    }
    // Without the box the same sampler leaves it (towards k* = 0.3).
    let free = Jm2dConfig {
        clip_k_box: None,
        ..config.clone()
    };
    let (k, _, _) = mbd_given_x(&Bowl, &x, &free, 0).expect("mbd");
    assert!(k[0] < 0.45, "{}", k[0]);
    // One pair per k dimension, finite with lo < hi.
    let d = GmmDenoiser::new(
        common::gaussian_prior(2, 0.2, 0.3),
        NoiseSchedule::cosine(100).expect("valid"),
    );
    for bad in [
        vec![[0.0, 1.0], [0.0, 1.0]],
        vec![[1.0, 0.0]],
        vec![[f32::NAN, 1.0]],
    ] {
        let e = Jm2dSampler::new(
            InProcessBackend::new(&d, &Bowl, 4),
            Jm2dConfig {
                clip_k_box: Some(bad.clone()),
                ..noise_level_config(10)
            },
        )
        .err();
        let named = matches!(
            &e,
            Some(ConfigError::DimensionMismatch { field: f, .. } | ConfigError::Unsupported { field: f, .. }) if *f == "clip_k_box"
        );
        assert!(named, "{bad:?}: {e:?}");
    }
}
