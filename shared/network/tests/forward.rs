//! The serving forward pass against an independent f64 reference, across row blocks and threads.

#![allow(clippy::unwrap_used)] // unwrap_err() in tests asserts the error path

mod common;

use common::{arch, random_model, reference_eps, values};
use jm2d_network::model::BLOCK_ROWS;
use jm2d_network::{Activation, Architecture};
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel};

fn level(t: usize) -> NoiseLevel {
    NoiseLevel {
        timestep: t,
        alpha_bar: 0.5,
    }
}

#[test]
fn forward_matches_f64_reference_across_blocks() {
    for activation in [Activation::Silu, Activation::Mish] {
        let a = Architecture {
            activation,
            ..arch(6, 3, 48, 2)
        };
        forward_matches(&a);
    }
}

fn forward_matches(a: &Architecture) {
    let m = random_model(a, 11);
    for &rows in &[1usize, 7, BLOCK_ROWS + 13] {
        let x = values(rows * 6, rows as u64);
        let c = values(rows * 3, 100 + rows as u64);
        let mut eps = vec![0.0f32; rows * 6];
        for &t in &[0usize, 37, 99] {
            m.predict_eps(level(t), &x, &c, &mut eps)
                .expect("shapes ok");
            for r in 0..rows {
                let want = reference_eps(&m, t, &x[r * 6..(r + 1) * 6], &c[r * 3..(r + 1) * 3]);
                for d in 0..6 {
                    let got = eps[r * 6 + d] as f64;
                    assert!(
                        (got - want[d]).abs() < 1e-4 * (1.0 + want[d].abs()),
                        "rows {rows} t {t} row {r} dim {d}: {got} vs {}",
                        want[d]
                    );
                }
            }
        }
    }
}

#[test]
fn unconditional_model_and_concurrent_calls_agree() {
    let a = arch(2, 0, 32, 3);
    let m = random_model(&a, 3);
    let rows = 600;
    let x = values(rows * 2, 5);
    let mut seq = vec![0.0f32; rows * 2];
    m.predict_eps(level(50), &x, &[], &mut seq).expect("ok");
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|k| {
                let (m, x) = (&m, &x);
                s.spawn(move || {
                    let mut out = vec![0.0f32; rows * 2];
                    for _ in 0..5 + k {
                        m.predict_eps(level(50), x, &[], &mut out).expect("ok");
                    }
                    out
                })
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().expect("no panic"), seq);
        }
    });
    // Row independence: a row's output does not depend on its block companions.
    let mut one = vec![0.0f32; 2];
    m.predict_eps(level(50), &x[2 * 300..2 * 301], &[], &mut one)
        .expect("ok");
    assert_eq!(&one[..], &seq[600..602]);
}

#[test]
fn wrong_widths_and_timesteps_are_errors() {
    let m = random_model(&arch(4, 2, 16, 1), 1);
    let mut eps = vec![0.0f32; 8];
    let err = m
        .predict_eps(level(0), &[0.0; 8], &[0.0; 3], &mut eps)
        .unwrap_err();
    assert_eq!(
        err,
        DenoiseError::Shape {
            field: "cond",
            expected: 4,
            got: 3
        }
    );
    let err = m
        .predict_eps(level(100), &[0.0; 8], &[0.0; 4], &mut eps)
        .unwrap_err();
    assert_eq!(
        err,
        DenoiseError::Timestep {
            timestep: 100,
            train_steps: 100
        }
    );
}

#[test]
fn normalisation_helpers_round_trip_and_check_widths() {
    let m = random_model(&arch(4, 2, 16, 1), 1);
    let raw = vec![-2.0, 3.0, 0.5, 1.0];
    let mut v = raw.clone();
    m.normalize_x(&mut v).expect("one row");
    for (a, b) in v.iter().zip([-1.0, 1.0, 0.0, 0.2]) {
        assert!((a - b).abs() < 1e-6, "{v:?}");
    }
    m.denormalize_x(&mut v).expect("one row");
    for (a, b) in v.iter().zip(&raw) {
        assert!((a - b).abs() < 1e-6);
    }
    assert!(m.normalize_cond(&mut [0.0; 3]).is_err());
}

#[test]
fn every_block_size_gives_a_row_bitwise_the_same_result() {
    // The serving weights are transposed for speed; faer multiplies a single row by another
    // kernel, which the forward routes around. Seen failing for n = 1 without it.
    for (xd, cd, hd) in [(2usize, 0usize, 32usize), (64, 10, 256)] {
        let m = random_model(&arch(xd, cd, hd, 3), 3);
        let rows = 300;
        let x = values(rows * xd, 5);
        let c = values(rows * cd, 6);
        let mut all = vec![0.0f32; rows * xd];
        m.predict_eps(level(50), &x, &c, &mut all).unwrap();
        for n in [1usize, 2, 3, 16, 17, 64, 257] {
            let mut part = vec![0.0f32; n * xd];
            m.predict_eps(level(50), &x[..n * xd], &c[..n * cd], &mut part)
                .unwrap();
            assert!(part[..] == all[..n * xd], "x_dim {xd}: {n} rows differ");
        }
    }
}
