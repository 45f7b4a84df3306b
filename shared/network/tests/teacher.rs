//! The KDE teacher against the exact Gaussian-mixture denoiser (jm2d_shared::gmm, an independent
//! implementation), and the trainer regressing onto it.

use jm2d_network::train::teacher::KdeTeacher;
use jm2d_network::train::{Dataset, EpsTarget, RunOptions, TrainConfig, TrainError, train_planner};
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_rows(n: usize, d: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// ε of the exact denoiser of `gmm` at ᾱ for one row.
fn gmm_eps(gmm: Gmm, alpha_bar: f64, x: &[f32]) -> Vec<f32> {
    let den = GmmDenoiser::new(gmm, NoiseSchedule::cosine(20).expect("schedule"));
    let mut eps = vec![0.0f32; x.len()];
    den.predict_eps(
        NoiseLevel {
            timestep: 0,
            alpha_bar,
        },
        x,
        &[],
        &mut eps,
    )
    .expect("gmm eps");
    eps
}

#[test]
fn kde_teacher_is_the_exact_mixture_denoiser_at_every_rows_own_level() {
    let (n, d, std) = (9, 4, 0.3);
    let means = random_rows(n, d, 1);
    let teacher = KdeTeacher::new(&means, d, 1, std, &[]).expect("teacher");
    // One batch mixing levels from nearly clean to nearly pure noise.
    let alpha_bar = [0.999, 0.9, 0.5, 0.1, 0.01];
    let x = random_rows(alpha_bar.len(), d, 2);
    let mut eps = vec![0.0f32; x.len()];
    teacher.eps(&alpha_bar, &x, &mut eps, 2);
    let gmm = || {
        Gmm::new(
            means
                .chunks_exact(d)
                .map(|m| Component {
                    weight: 1.0,
                    mean: m.iter().map(|v| *v as f64).collect(),
                    std,
                })
                .collect(),
        )
        .expect("gmm")
    };
    for (r, ab) in alpha_bar.iter().enumerate() {
        let want = gmm_eps(gmm(), *ab, &x[r * d..(r + 1) * d]);
        for k in 0..d {
            let got = eps[r * d + k];
            assert!(
                (got - want[k]).abs() < 2e-3 * (1.0 + want[k].abs()),
                "row {r} (ᾱ {ab}) coordinate {k}: teacher {got}, exact {}",
                want[k]
            );
        }
    }
}

#[test]
fn known_coordinates_reweight_the_components_as_bayes_says() {
    // Known coordinate 0 (clean), free 1..3: the free part's exact denoiser is the mixture of the
    // free means with weights ∝ N(s; μ_known, σ²).
    let (n, d, std) = (6, 3, 0.25);
    let means = random_rows(n, d, 3);
    let stride = 2;
    let teacher = KdeTeacher::new(&means, d, stride, std, &[0]).expect("teacher");
    assert_eq!(teacher.components(), 3);
    let alpha_bar = [0.95, 0.4];
    let mut x = random_rows(alpha_bar.len(), d, 4);
    x[0] = means[0] + 0.1; // a state near the first component's
    let mut eps = vec![f32::NAN; x.len()];
    teacher.eps(&alpha_bar, &x, &mut eps, 1);
    for (r, ab) in alpha_bar.iter().enumerate() {
        let s = x[r * d] as f64;
        let gmm = Gmm::new(
            means
                .chunks_exact(d)
                .step_by(stride)
                .map(|m| Component {
                    weight: (-(s - m[0] as f64).powi(2) / (2.0 * std * std)).exp(),
                    mean: m[1..].iter().map(|v| *v as f64).collect(),
                    std,
                })
                .collect(),
        )
        .expect("gmm");
        let want = gmm_eps(gmm, *ab, &x[r * d + 1..(r + 1) * d]);
        assert_eq!(eps[r * d], 0.0, "a known coordinate's target is 0");
        for k in 1..d {
            let got = eps[r * d + k];
            assert!(
                (got - want[k - 1]).abs() < 2e-3 * (1.0 + want[k - 1].abs()),
                "row {r} coordinate {k}: teacher {got}, exact {}",
                want[k - 1]
            );
        }
    }
}

#[test]
fn bad_teacher_settings_name_their_field() {
    let rows = random_rows(4, 2, 5);
    for (stride, std, field) in [(0, 0.1, "target.stride"), (1, 0.0, "target.std")] {
        match KdeTeacher::new(&rows, 2, stride, std, &[]) {
            Err(TrainError::Config { field: f, .. }) => assert_eq!(f, field),
            other => panic!("expected a config error on {field}, got {other:?}"),
        }
    }
    let mut c = TrainConfig {
        target: EpsTarget::Kde {
            std: 0.04,
            stride: 1,
        },
        inpaint: vec![0],
        inpaint_noise: 0.1,
        ..TrainConfig::default()
    };
    match c.validate(2) {
        Err(TrainError::Config { field, .. }) => assert_eq!(field, "inpaint_noise"),
        other => panic!("expected inpaint_noise to be refused, got {other:?}"),
    }
    c.inpaint_noise = 0.0;
    c.target = EpsTarget::Kde {
        std: 2.0,
        stride: 1,
    };
    assert!(matches!(
        c.validate(2),
        Err(TrainError::Config {
            field: "target.std",
            ..
        })
    ));
    let text = "steps = 5\n[target]\nkind = \"kde\"\nstd = 0.04\nstride = 2\n";
    let parsed: TrainConfig = toml::from_str(text).expect("a KDE target in TOML");
    assert_eq!(
        parsed.target,
        EpsTarget::Kde {
            std: 0.04,
            stride: 2
        }
    );
    assert!(
        toml::from_str::<TrainConfig>(
            "[target]\nkind = \"kde\"\nstd = 0.1\nstride = 1\nwidth = 3\n"
        )
        .is_err()
    );
}

#[test]
fn the_trainer_regresses_onto_the_teacher() {
    // Two points: with the drawn ε the loss has a floor (at high noise x_τ cannot tell which
    // point made it); the teacher's E[ε | x_τ] is a smooth function the net can fit far below it.
    let x: Vec<f32> = (0..400)
        .flat_map(|i| {
            if i % 2 == 0 {
                [0.6f32, -0.6]
            } else {
                [-0.6, 0.6]
            }
        })
        .collect();
    let data = Dataset::new(x, 2, Vec::new(), 0).expect("data");
    let config = |target| TrainConfig {
        hidden: 64,
        blocks: 2,
        time_embed_dim: 16,
        steps: 1500,
        batch_size: 128,
        lr: 2e-3,
        warmup_steps: 50,
        val_fraction: 0.0,
        normalize: false,
        progress: false,
        target,
        ..TrainConfig::default()
    };
    let loss = |target| {
        train_planner(&config(target), &data, RunOptions::default())
            .expect("training")
            .1
            .final_train_loss
    };
    let sampled = loss(EpsTarget::Sampled);
    let distilled = loss(EpsTarget::Kde {
        std: 0.05,
        stride: 1,
    });
    eprintln!("final train loss: teacher {distilled:.5}, drawn noise {sampled:.5}");
    assert!(
        distilled < 0.25 * sampled,
        "training loss against the teacher {distilled} vs against the drawn noise {sampled}"
    );
}
