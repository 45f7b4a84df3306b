//! The trainer: finite-difference gradients, determinism, trainer ≡ server through a file, and
//! that it learns a closed-form ε (a Gaussian mixture's exact denoiser).

#![allow(clippy::unwrap_used)] // unwrap_err() in tests asserts the error path

mod common;

use common::values;
use jm2d_network::train::net::{Tape, backward, forward, mse};
use jm2d_network::train::{Dataset, TrainConfig, TrainError, train, train_with_report};
use jm2d_network::{Activation, Architecture, MlpDenoiser, Weights};
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::{Denoiser, NoiseLevel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn small_arch(activation: Activation) -> Architecture {
    Architecture {
        x_dim: 3,
        cond_dim: 2,
        hidden: 12,
        blocks: 2,
        time_embed_dim: 4,
        activation,
    }
}

#[test]
fn backprop_matches_central_differences() {
    gradient_check(Activation::Silu);
    gradient_check(Activation::Mish);
}

fn gradient_check(activation: Activation) {
    let a = small_arch(activation);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut w = Weights::init(&a, &mut rng);
    let rows = 5;
    let mut tape = Tape::new(&a, rows);
    tape.input_mut()
        .copy_from_slice(&values(rows * a.in_dim(), 9));
    let target = values(rows * a.x_dim, 10);
    // Coordinate 1 inpainted (excluded from the loss), coordinate 0 weighted 10 as Diffuser's
    // action weight: the gradient must carry both.
    let free = [10.0f32, 0.0, 1.0];
    let mut dy = vec![0.0f32; rows * a.x_dim];
    forward(&a, &w, &mut tape, rows);
    mse(&a, &tape, rows, &target, &free, Some(&mut dy));
    let mut grads = Weights::zeros(&a);
    backward(&a, &w, &mut tape, rows, &dy, &mut grads);

    let mut loss_at = |w: &Weights| {
        forward(&a, w, &mut tape, rows);
        mse(&a, &tape, rows, &target, &free, None)
    };
    let h = 1e-2f32;
    let mut checked = 0;
    for l in 0..w.layers.len() {
        for which in 0..2 {
            let len = if which == 0 {
                w.layers[l].weight.len()
            } else {
                w.layers[l].bias.len()
            };
            for i in (0..len).step_by(7) {
                let get = |w: &mut Weights| -> *mut f32 {
                    if which == 0 {
                        &mut w.layers[l].weight[i]
                    } else {
                        &mut w.layers[l].bias[i]
                    }
                };
                let p = get(&mut w);
                // SAFETY: `p` points into `w`, which is alive and not otherwise borrowed here.
                let orig = unsafe { *p };
                unsafe { *p = orig + h };
                let up = loss_at(&w);
                let p = get(&mut w);
                unsafe { *p = orig - h };
                let down = loss_at(&w);
                let p = get(&mut w);
                unsafe { *p = orig };
                let fd = (up - down) / (2.0 * h as f64);
                let an = if which == 0 {
                    grads.layers[l].weight[i]
                } else {
                    grads.layers[l].bias[i]
                } as f64;
                assert!(
                    (fd - an).abs() < 2e-3 + 2e-2 * fd.abs(),
                    "{activation:?} layer {l} {} [{i}]: analytic {an} vs finite difference {fd}",
                    if which == 0 { "weight" } else { "bias" }
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 40, "{checked}");
}

fn ring(n: usize, seed: u64) -> (Gmm, Dataset) {
    // 8 components: the x and y extents agree, so min-max normalisation keeps them isotropic.
    let comps = (0..8)
        .map(|k| {
            let th = k as f64 * std::f64::consts::TAU / 8.0;
            Component {
                weight: 1.0,
                mean: vec![2.0 * th.cos(), 2.0 * th.sin()],
                std: 0.15,
            }
        })
        .collect();
    let g = Gmm::new(comps).expect("valid mixture");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f32> = (0..n)
        .flat_map(|_| g.sample(&mut rng).into_iter().map(|v| v as f32))
        .collect();
    (g, Dataset::new(x, 2, Vec::new(), 0).expect("finite"))
}

fn quick(steps: usize) -> TrainConfig {
    TrainConfig {
        hidden: 64,
        blocks: 2,
        time_embed_dim: 16,
        steps,
        batch_size: 128,
        lr: 2e-3,
        warmup_steps: 50,
        eval_every: 100,
        progress: false,
        ..TrainConfig::default()
    }
}

#[test]
fn same_seed_same_model_and_other_seed_differs() {
    let (_, data) = ring(500, 1);
    let c = quick(60);
    let a = train(&c, &data).expect("trains");
    let b = train(&c, &data).expect("trains");
    assert_eq!(a.weights(), b.weights());
    let d = train(&TrainConfig { seed: 1, ..c }, &data).expect("trains");
    assert_ne!(a.weights(), d.weights());
}

#[test]
fn trainer_and_server_agree_through_a_weights_file() {
    // Conditional model with both paths: trainer tape (per-row concatenated temb) vs the served
    // faer forward (temb folded into the bias, row blocks, pooled workspaces).
    let n = 300;
    let x = values(n * 3, 1);
    let cond = values(n * 2, 2);
    let data = Dataset::new(x, 3, cond, 2).expect("finite");
    let c = TrainConfig {
        time_embed_dim: 4,
        hidden: 24,
        ..quick(30)
    };
    let m = train(&c, &data).expect("trains");
    let dir = std::env::temp_dir().join(format!("jm2d-net-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let path = dir.join("m.safetensors");
    m.save(&path, None).expect("saved");
    let served = MlpDenoiser::load(&path).expect("loads");
    assert_eq!(served.weights(), m.weights());
    assert_eq!(served.normalization(), m.normalization());

    let a = served.architecture().clone();
    let rows = 40;
    let xs = values(rows * 3, 3);
    let cs = values(rows * 2, 4);
    for t in [0usize, 41, 99] {
        let mut tape = Tape::new(&a, rows);
        let mut temb = vec![0.0f32; a.time_embed_dim];
        jm2d_network::embed::sinusoidal(t, &mut temb);
        for r in 0..rows {
            let z = &mut tape.input_mut()[r * a.in_dim()..(r + 1) * a.in_dim()];
            z[..3].copy_from_slice(&xs[r * 3..(r + 1) * 3]);
            z[3..5].copy_from_slice(&cs[r * 2..(r + 1) * 2]);
            z[5..].copy_from_slice(&temb);
        }
        forward(&a, m.weights(), &mut tape, rows);
        let mut eps = vec![0.0f32; rows * 3];
        let level = NoiseLevel {
            timestep: t,
            alpha_bar: 0.5,
        };
        served.predict_eps(level, &xs, &cs, &mut eps).expect("ok");
        for (i, (p, q)) in eps.iter().zip(&tape.output()[..rows * 3]).enumerate() {
            assert!(
                (p - q).abs() < 1e-5 * (1.0 + q.abs()),
                "t {t} [{i}] {p} vs {q}"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn learns_the_exact_gmm_denoiser() {
    let (g, data) = ring(4000, 2);
    let (m, report) = train_with_report(&quick(2500), &data).expect("trains");
    assert!(report.best_val_loss.is_some());
    // The model works in normalised units; compare against the exact ε of the *normalised*
    // mixture (an affine map of a GMM is a GMM).
    let nx = &m.normalization().x;
    let s: Vec<f64> = (0..2)
        .map(|d| 2.0 / (nx.max[d] - nx.min[d]) as f64)
        .collect();
    let comps = g
        .components()
        .iter()
        .map(|c| Component {
            weight: c.weight,
            mean: (0..2)
                .map(|d| s[d] * c.mean[d] - 1.0 - s[d] * nx.min[d] as f64)
                .collect(),
            // Isotropic only if the scales agree: the 8-fold ring has equal extents up to sampling.
            std: c.std * 0.5 * (s[0] + s[1]),
        })
        .collect();
    let exact = GmmDenoiser::new(
        Gmm::new(comps).expect("valid"),
        Denoiser::train_schedule(&m).clone(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let rows = 2000;
    let sched = Denoiser::train_schedule(&m).clone();
    for t in [90usize, 50, 30, 10] {
        let ab = sched.alpha_bar(t);
        let mut x = vec![0.0f32; rows * 2];
        let n01 = |r: &mut ChaCha8Rng| -> f64 {
            rand_distr::Distribution::sample(&rand_distr::StandardNormal, r)
        };
        for r in 0..rows {
            let x0 = exact.gmm().sample(&mut rng);
            for d in 0..2 {
                x[r * 2 + d] = (ab.sqrt() * x0[d] + (1.0 - ab).sqrt() * n01(&mut rng)) as f32;
            }
        }
        let level = NoiseLevel {
            timestep: t,
            alpha_bar: ab,
        };
        let (mut e_net, mut e_true) = (vec![0.0f32; rows * 2], vec![0.0f32; rows * 2]);
        m.predict_eps(level, &x, &[], &mut e_net).expect("ok");
        exact.predict_eps(level, &x, &[], &mut e_true).expect("ok");
        let err: f64 = e_net
            .iter()
            .zip(&e_true)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            / (rows * 2) as f64;
        let var: f64 = e_true.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / (rows * 2) as f64;
        // The network must explain most of the exact ε (a zero predictor scores err = var).
        // Near-clean levels are the hardest (ε is sharp around the thin components): measured
        // err/var ≈ 0.001–0.01 at t ≥ 30 and ≈ 0.2 at t = 10 after 2500 steps.
        let bound = if t >= 30 { 0.03 } else { 0.35 };
        assert!(
            err < bound * var,
            "t {t}: mse vs exact {err}, exact power {var}"
        );
    }
}

#[test]
fn bad_config_and_data_are_named_errors() {
    let (_, data) = ring(50, 3);
    let err = train(
        &TrainConfig {
            inpaint: vec![2],
            ..quick(5)
        },
        &data,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            TrainError::Config {
                field: "inpaint",
                ..
            }
        ),
        "{err}"
    );
    let err = train(
        &TrainConfig {
            lr: -1.0,
            ..quick(5)
        },
        &data,
    )
    .unwrap_err();
    assert!(
        matches!(err, TrainError::Config { field: "lr", .. }),
        "{err}"
    );
    let err = Dataset::new(vec![0.0; 5], 2, vec![], 0).unwrap_err();
    assert!(
        matches!(err, TrainError::Dataset { field: "x", .. }),
        "{err}"
    );
    let err = Dataset::new(vec![0.0; 4], 2, vec![0.0; 3], 2).unwrap_err();
    assert!(
        matches!(err, TrainError::Dataset { field: "cond", .. }),
        "{err}"
    );
    let toml_err = toml::from_str::<TrainConfig>("stepz = 3").unwrap_err();
    assert!(toml_err.to_string().contains("stepz"));
}

#[test]
fn inpainted_coordinates_are_clean_inputs_and_not_learned() {
    // x = (a, b) with b = a. With b inpainted the net sees the clean b = a, so the ε of
    // coordinate a is a deterministic function of its input, and b is not in the loss; without
    // inpainting a is not known and the loss stays higher.
    let n = 1000;
    let a = values(n, 8);
    let x: Vec<f32> = a.iter().flat_map(|v| [*v, *v]).collect();
    let data = Dataset::new(x, 2, Vec::new(), 0).expect("finite");
    let run = |inpaint: Vec<usize>| {
        train_with_report(
            &TrainConfig {
                inpaint,
                ..quick(800)
            },
            &data,
        )
        .expect("trains")
        .1
        .final_train_loss
    };
    let (with, without) = (run(vec![1]), run(vec![]));
    assert!(with < 0.5 * without, "inpainted {with} vs plain {without}");
}

#[test]
fn early_stopping_keeps_the_best_validation_loss() {
    // With a vanishing learning rate the validation loss only jitters, so patience 2 must end
    // the run long before `steps`, and the reported best is the minimum of the history.
    let (_, data) = ring(400, 4);
    let c = TrainConfig {
        lr: 1e-9,
        min_lr: 0.0,
        warmup_steps: 0,
        eval_every: 1,
        patience: 2,
        val_fraction: 0.25,
        ..quick(400)
    };
    let (_, r) = train_with_report(&c, &data).expect("trains");
    assert!(r.stopped_early, "{r:?}");
    assert!(r.steps_run < 400, "{}", r.steps_run);
    let min = r
        .val_history
        .iter()
        .map(|(_, v)| *v)
        .fold(f64::INFINITY, f64::min);
    assert_eq!(r.best_val_loss, Some(min));
    assert_eq!(r.val_history.len(), r.steps_run);
}

#[test]
fn loss_weights_scale_their_coordinates_and_are_validated() {
    use jm2d_network::train::{LossWeight, weighted_mse};
    // Two rows of x_dim 3: errors (1, 2, 3) and (−1, 0, 2); weights 10 / 0 (inpainted) / 1.
    let y = [1.0f32, 2.0, 3.0, -1.0, 0.0, 2.0];
    let t = [0.0f32; 6];
    let mut dy = [0.0f32; 6];
    let l = weighted_mse(&y, &t, &[10.0, 0.0, 1.0], Some(&mut dy));
    // (10·1 + 9 + 10·1 + 4) / (2 rows × 2 weighted coordinates)
    assert!((l - 33.0 / 4.0).abs() < 1e-12, "{l}");
    // dL/dŷ = 2 w (ŷ − y) / 4
    assert_eq!(dy, [5.0, 0.0, 1.5, -5.0, 0.0, 1.0]);

    let with = |w: Vec<LossWeight>, inpaint: Vec<usize>| TrainConfig {
        loss_weights: w,
        inpaint,
        ..TrainConfig::default()
    };
    let lw = |coords: Vec<usize>, weight: f64| LossWeight { coords, weight };
    for (c, field) in [
        (with(vec![lw(vec![3], 10.0)], vec![]), "loss_weights.coords"),
        (
            with(vec![lw(vec![1], 10.0)], vec![1]),
            "loss_weights.coords",
        ),
        (
            with(vec![lw(vec![0], 2.0), lw(vec![0], 3.0)], vec![]),
            "loss_weights.coords",
        ),
        (with(vec![lw(vec![0], 0.0)], vec![]), "loss_weights.weight"),
        (
            with(vec![lw(vec![0], f64::NAN)], vec![]),
            "loss_weights.weight",
        ),
    ] {
        let err = c.validate(3).unwrap_err();
        assert!(
            matches!(err, TrainError::Config { field: f, .. } if f == field),
            "{err}"
        );
    }
    with(vec![lw(vec![0, 2], 10.0)], vec![1])
        .validate(3)
        .expect("valid");
    // TOML spelling, and an empty list stays out of the serialised config (checkpoints of runs
    // without weights keep their key).
    let c: TrainConfig =
        toml::from_str("[[loss_weights]]\ncoords = [4, 5]\nweight = 10.0\n").unwrap();
    assert_eq!(c.loss_weights, vec![lw(vec![4, 5], 10.0)]);
    let plain = serde_json::to_string(&TrainConfig::default()).unwrap();
    assert!(!plain.contains("loss_weights"), "{plain}");
}

#[test]
fn a_unit_loss_weight_trains_the_same_model_as_none() {
    let (_, data) = ring(200, 4);
    let plain = train_with_report(&quick(50), &data).expect("trains").1;
    let unit = train_with_report(
        &TrainConfig {
            loss_weights: vec![jm2d_network::train::LossWeight {
                coords: vec![0, 1],
                weight: 1.0,
            }],
            ..quick(50)
        },
        &data,
    )
    .expect("trains")
    .1;
    assert_eq!(plain.final_train_loss, unit.final_train_loss);
    let heavy = train_with_report(
        &TrainConfig {
            loss_weights: vec![jm2d_network::train::LossWeight {
                coords: vec![0],
                weight: 10.0,
            }],
            ..quick(50)
        },
        &data,
    )
    .expect("trains")
    .1;
    assert_ne!(plain.final_train_loss, heavy.final_train_loss);
}
