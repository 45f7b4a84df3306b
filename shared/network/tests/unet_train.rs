//! Training the U-Net: resume is bit-identical to an uninterrupted run, the trainer's forward is
//! the served forward, closed-loop selection returns the best-scoring snapshot, and it learns.

use jm2d_network::PlannerNet;
use jm2d_network::train::nets::{TrainNet, UnetNet};
use jm2d_network::train::{
    Dataset, NetKind, RunOptions, Selector, TrainConfig, TrainError, UnetShape, train_planner,
    unet_architecture,
};
use jm2d_shared::{Denoiser, NoiseLevel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;

/// Two modes of 8-step, 2-channel plans: a ramp up or a ramp down, with small noise.
fn two_mode_data(n: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut x = Vec::with_capacity(n * 16);
    for i in 0..n {
        let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
        for t in 0..8 {
            let v = sign * (t as f32 / 7.0);
            x.push(v + rng.random_range(-0.02..0.02));
            x.push(-v + rng.random_range(-0.02..0.02));
        }
    }
    Dataset::new(x, 16, Vec::new(), 0).expect("valid data")
}

fn config(steps: usize) -> TrainConfig {
    TrainConfig {
        arch: NetKind::Unet,
        unet: UnetShape {
            horizon: 8,
            down_dims: vec![8, 16],
            kernel_size: 3,
            n_groups: 4,
            film_scale: true,
            cond_fourier: None,
        },
        time_embed_dim: 8,
        steps,
        batch_size: 32,
        lr: 2e-3,
        warmup_steps: 10,
        eval_every: 25,
        val_fraction: 0.1,
        progress: false,
        ..TrainConfig::default()
    }
}

fn params(m: &PlannerNet) -> Vec<f32> {
    match m {
        PlannerNet::Unet(u) => u.params().to_vec(),
        PlannerNet::Mlp(_) => panic!("expected a U-Net"),
    }
}

#[test]
fn resumed_run_is_bit_identical_to_an_uninterrupted_one() {
    let data = two_mode_data(200);
    let c = config(60);
    let (straight, r0) = train_planner(&c, &data, RunOptions::default()).expect("trains");
    let dir = std::env::temp_dir().join(format!("jm2d-resume-{}", std::process::id()));
    let ckpt = dir.join("run.ckpt");
    let _ = std::fs::remove_file(&ckpt);
    let opts = |stop| RunOptions {
        checkpoint: Some(ckpt.clone()),
        checkpoint_every: 7,
        resume: true,
        stop_after: stop,
        ..RunOptions::default()
    };
    let (_, paused) = train_planner(&c, &data, opts(Some(33))).expect("first session");
    assert_eq!(paused.paused_at, Some(33));
    assert_eq!(paused.steps_run, 33);
    let (resumed, r1) = train_planner(&c, &data, opts(None)).expect("second session");
    assert_eq!(r1.resumed_from, Some(33));
    assert_eq!(r1.steps_run, 60);
    assert_eq!(r1.val_history, r0.val_history, "same validation losses");
    assert_eq!(params(&resumed), params(&straight), "bit-identical weights");
    // A checkpoint of another configuration is refused, naming the file.
    let other = TrainConfig { lr: 1e-3, ..c };
    match train_planner(&other, &data, opts(None)) {
        Err(TrainError::Checkpoint { path, reason }) => {
            assert_eq!(path, ckpt);
            assert!(
                reason.contains("different training configuration"),
                "{reason}"
            );
        }
        other => panic!(
            "expected a checkpoint error, got {:?}",
            other.map(|(_, r)| r)
        ),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn trainer_forward_is_the_served_forward() {
    let data = two_mode_data(64);
    let c = config(20);
    let (model, _) = train_planner(&c, &data, RunOptions::default()).expect("trains");
    let arch = unet_architecture(&c, &data).expect("arch");
    let net = UnetNet::new(arch);
    let p = jm2d_network::train::nets::FlatParams {
        data: params(&model),
        tensors: std::sync::Arc::new(
            net.layout
                .tensors
                .iter()
                .map(|t| (t.kind.len(), t.kind.decays()))
                .collect(),
        ),
    };
    let rows = 5;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let x: Vec<f32> = (0..rows * 16)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut tape = net.tape(rows);
    let trained = net.forward(&p, &mut tape, rows, &x, &[], &[42; 5]).to_vec();
    let mut served = vec![0.0f32; x.len()];
    let level = NoiseLevel {
        timestep: 42,
        alpha_bar: 0.5,
    };
    model
        .predict_eps(level, &x, &[], &mut served)
        .expect("forward");
    for (a, b) in trained.iter().zip(&served) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
    }
}

#[test]
fn selector_returns_the_best_scoring_snapshot_and_the_net_learns() {
    let data = two_mode_data(400);
    let c = config(300);
    let seen: RefCell<Vec<Vec<f32>>> = RefCell::new(Vec::new());
    // Scores rise then fall: the second check (step 200) must win.
    let scores = [0.2, 0.9, 0.4];
    let selector = Selector {
        every: 100,
        score: Box::new(|m: &PlannerNet| {
            let mut s = seen.borrow_mut();
            s.push(params(m));
            scores[s.len() - 1]
        }),
    };
    let opts = RunOptions {
        selector: Some(selector),
        ..RunOptions::default()
    };
    let (model, report) = train_planner(&c, &data, opts).expect("trains");
    assert_eq!(
        report.selection_history,
        vec![(100, 0.2), (200, 0.9), (300, 0.4)]
    );
    assert_eq!(report.best_score, Some(0.9));
    assert_eq!(
        params(&model),
        seen.borrow()[1],
        "the step-200 EMA is returned"
    );
    // It learns: the EMA validation loss falls well below the untrained one (≈ 1).
    let first = report.val_history[0].1;
    let best = report.best_val_loss.expect("validation ran");
    assert!(best < 0.5 * first.max(0.5), "val loss {first} → {best}");
}

#[test]
fn fine_tuning_starts_from_another_runs_weights_and_inpaint_noise_acts() {
    let data = two_mode_data(200);
    let dir = std::env::temp_dir().join(format!("jm2d-finetune-{}", std::process::id()));
    let ckpt = dir.join("base.ckpt");
    let _ = std::fs::remove_file(&ckpt);
    // A short EMA, so that 200 steps leave EMA weights well away from the initialisation.
    let base = TrainConfig {
        ema_decay: 0.9,
        ..config(200)
    };
    let (base_model, r0) = train_planner(
        &base,
        &data,
        RunOptions {
            checkpoint: Some(ckpt.clone()),
            resume: true,
            ..RunOptions::default()
        },
    )
    .expect("base run");
    let base_val = r0.val_history.last().expect("evaluated").1;
    // Other settings (a learning rate too small to move the weights): the first validation loss
    // is the base run's EMA's, far below a fresh start's.
    let tune = TrainConfig {
        steps: 1,
        eval_every: 1,
        lr: 1e-12,
        min_lr: 0.0,
        warmup_steps: 0,
        ..base.clone()
    };
    let (_, tuned) = train_planner(
        &tune,
        &data,
        RunOptions {
            init_from: Some(ckpt.clone()),
            ..RunOptions::default()
        },
    )
    .expect("fine-tune");
    let (_, fresh) = train_planner(&tune, &data, RunOptions::default()).expect("fresh");
    let (t, f) = (tuned.val_history[0].1, fresh.val_history[0].1);
    // The same from the base run's model file (its weights seed both the weights and the EMA).
    let model_file = dir.join("base.safetensors");
    base_model.save(&model_file, None).expect("saves");
    let (_, from_model) = train_planner(
        &tune,
        &data,
        RunOptions {
            init_from: Some(model_file.clone()),
            ..RunOptions::default()
        },
    )
    .expect("fine-tune from the model file");
    let m = from_model.val_history[0].1;
    assert!(f > 2.0 * m, "fresh {f} vs from the model file {m}");
    assert!(
        (t - base_val).abs() <= 0.02 * base_val,
        "{t} vs base {base_val}"
    );
    assert!(f > 2.0 * t, "fresh {f} vs tuned {t}");
    // Another architecture cannot start from these weights.
    let wider = TrainConfig {
        unet: UnetShape {
            down_dims: vec![8, 32],
            ..base.unet.clone()
        },
        ..tune.clone()
    };
    match train_planner(
        &wider,
        &data,
        RunOptions {
            init_from: Some(ckpt.clone()),
            ..RunOptions::default()
        },
    ) {
        Err(TrainError::Checkpoint { reason, .. }) => {
            assert!(reason.contains("do not fit"), "{reason}")
        }
        other => panic!(
            "expected a checkpoint error, got {:?}",
            other.map(|(_, r)| r)
        ),
    }
    let _ = std::fs::remove_dir_all(&dir);

    // Noise on the inpainted coordinates changes what is learned; without inpainting it is refused.
    let inpainted = TrainConfig {
        steps: 20,
        inpaint: vec![0, 1],
        ..base.clone()
    };
    let (clean, _) = train_planner(&inpainted, &data, RunOptions::default()).expect("clean");
    let noisy_cfg = TrainConfig {
        inpaint_noise: 0.1,
        ..inpainted.clone()
    };
    let (noisy, _) = train_planner(&noisy_cfg, &data, RunOptions::default()).expect("noisy");
    assert_ne!(params(&clean), params(&noisy));
    let refused = TrainConfig {
        inpaint_noise: 0.1,
        ..base
    };
    match train_planner(&refused, &data, RunOptions::default()) {
        Err(TrainError::Config { field, .. }) => assert_eq!(field, "inpaint_noise"),
        other => panic!("expected a config error, got {:?}", other.map(|(_, r)| r)),
    }
}

#[test]
fn a_step_split_over_threads_is_the_one_thread_step_up_to_rounding() {
    let data = two_mode_data(200);
    let c = config(40);
    let with = |threads| RunOptions {
        threads,
        ..RunOptions::default()
    };
    let (one, r1) = train_planner(&c, &data, with(1)).expect("one thread");
    let (two, r2) = train_planner(&c, &data, with(2)).expect("two threads");
    let (three, _) = train_planner(&c, &data, with(3)).expect("three threads");
    let (two_again, _) = train_planner(&c, &data, with(2)).expect("two threads again");
    // Same thread count, same run: bit for bit.
    assert_eq!(params(&two), params(&two_again));
    // Across counts only the gradient sums' rounding differs: the runs stay together.
    assert_eq!(r1.val_history.len(), r2.val_history.len());
    for ((s1, v1), (s2, v2)) in r1.val_history.iter().zip(&r2.val_history) {
        assert_eq!(s1, s2);
        assert!(
            (v1 - v2).abs() <= 1e-3 * v1.abs().max(1e-3),
            "step {s1}: {v1} vs {v2}"
        );
    }
    for other in [&two, &three] {
        let max = params(&one)
            .iter()
            .zip(params(other))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // Measured: 3.6e-7 after 40 steps (a 2× gradient error, undone by Adam only in part, gives 2e-3).
        assert!(max < 1e-5, "largest weight difference {max}");
        assert!(
            max > 0.0 || c.batch_size == 1,
            "threads had no effect at all"
        );
    }
}
