//! The methods of Table 2 on the shipped scenarios, with a KDE planner (no training needed).

use jm2d_avoiding::env::{self, MAX_DX, MAX_DY};
use jm2d_avoiding::eval::run_episode;
use jm2d_avoiding::expert::demonstrations;
use jm2d_avoiding::kde::KdeDenoiser;
use jm2d_avoiding::kde::{demo_windows, kde_denoiser};
use jm2d_avoiding::methods::{
    AvoidingPotential, DpccProjection, Method, MethodSettings, MpdGuidance, SafeDiffuserProjection,
    ViolationWeights,
};
use jm2d_avoiding::plan::{COND_COORDS, H, Inpainting, PlanCodec, X_DIM, a_idx, s_idx};
use jm2d_avoiding::scenario::{BUILTIN, Scenario};
use jm2d_shared::{Jm2dConfig, NoiseSchedule, Potential};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn planner() -> (Inpainting<KdeDenoiser>, PlanCodec, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let demos = demonstrations(2, &mut rng).expect("expert");
    let rows = demo_windows(&demos, 6);
    let (den, codec) = kde_denoiser(
        &rows,
        0.04,
        &COND_COORDS,
        NoiseSchedule::cosine(100).expect("valid"),
    )
    .expect("kde");
    (
        Inpainting::new(den, COND_COORDS.to_vec()).expect("coords"),
        codec,
        rows,
    )
}

#[test]
fn dpcc_projection_satisfies_dynamics_bounds_and_tightened_constraints() {
    let (_, codec, rows) = planner();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for name in BUILTIN {
        let sc = Scenario::builtin(name).expect("loads");
        let (mut solved, mut attempted) = (0, 0);
        for w in 0..80 {
            let r = rng.random_range(0..rows.len() / X_DIM);
            let base: Vec<f64> = rows[r * X_DIM..(r + 1) * X_DIM]
                .iter()
                .map(|v| *v as f64)
                .collect();
            let s0 = [base[0], base[1], base[2], base[3]];
            if sc
                .constraints
                .iter()
                .any(|c| c.barrier([s0[2], s0[3]]) < 0.03)
            {
                continue; // the tightened set may be empty from a state at the boundary
            }
            let noisy: Vec<f64> = base
                .iter()
                .map(|v| v + rng.random_range(-0.03..0.03))
                .collect();
            attempted += 1;
            let proj = DpccProjection::new(&sc, &codec, s0, 0.025, 10);
            let Some(z) = proj.project_raw(&noisy) else {
                continue;
            };
            solved += 1;
            for c in 0..4 {
                assert!(
                    (z[s_idx(0, c)] - s0[c]).abs() < 1e-6,
                    "s_0 kept, window {w}"
                );
            }
            for t in 0..H - 1 {
                let s = [
                    z[s_idx(t, 0)],
                    z[s_idx(t, 1)],
                    z[s_idx(t, 2)],
                    z[s_idx(t, 3)],
                ];
                // DPCC's own model: both positions integrate the action (not the lagged plant).
                let a = [z[a_idx(t, 0)], z[a_idx(t, 1)]];
                let next = [s[0] + a[0], s[1] + a[1], s[2] + a[0], s[3] + a[1]];
                for c in 0..4 {
                    assert!((z[s_idx(t + 1, c)] - next[c]).abs() < 1e-6, "dynamics");
                }
            }
            for t in 0..H {
                assert!(z[a_idx(t, 0)].abs() <= MAX_DX + 1e-6);
                assert!(z[a_idx(t, 1)] >= -1e-6 && z[a_idx(t, 1)] <= MAX_DY + 1e-6);
            }
            for t in 1..H {
                for con in &sc.constraints {
                    let h = con.barrier([z[s_idx(t, 2)], z[s_idx(t, 3)]]);
                    assert!(h >= 0.025 - 1e-5, "{name}: t {t} barrier {h}");
                }
            }
        }
        assert!(
            attempted >= 10 && solved as f64 >= 0.9 * attempted as f64,
            "{name}: {solved} of {attempted} QPs solved"
        );
    }
}

#[test]
fn safediffuser_moves_violating_points_out_and_keeps_safe_ones() {
    let (_, codec, _) = planner();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for name in BUILTIN {
        let sc = Scenario::builtin(name).expect("loads");
        let proj = SafeDiffuserProjection {
            scenario: &sc,
            codec: &codec,
            sweeps: 50,
        };
        let (mut total, mut fixed) = (0, 0);
        for _ in 0..500 {
            let p = [rng.random_range(0.2..0.8), rng.random_range(-0.3..0.4)];
            let q = proj.project_point(p);
            if !sc.violated(p) {
                assert_eq!(p, q, "a safe point is left where it is");
                continue;
            }
            total += 1;
            fixed += usize::from(!sc.violated(q));
        }
        // Where the linearisations at p do not interact, the result is safe; in Cluttered's 16 cm
        // corridor a point pushed in from outside can land in a disc whose tangent at the far-away
        // p did not bind, and a point inside a disc and outside the corridor meets two nearly
        // opposing half-planes that the cyclic projection does not settle within its sweeps
        // (the per-state method's known weakness; measured 356 of 405 fixed).
        let need = if name == "cluttered" { 0.8 } else { 0.95 };
        assert!(
            total > 0 && fixed as f64 >= need * total as f64,
            "{name}: {fixed}/{total}"
        );
    }
}

#[test]
fn mpd_gradient_matches_finite_differences() {
    let (_, codec, _) = planner();
    let sc = Scenario::builtin("both").expect("loads");
    let g = MpdGuidance {
        scenario: &sc,
        codec: &codec,
        max_level: 5,
        step: 0.1,
        iters: 1,
        margin: 0.01,
    };
    let cost = |c: [f64; 2]| -> f64 {
        sc.constraints
            .iter()
            .map(|con| (0.01 - con.barrier(c)).max(0.0).powi(2))
            .sum()
    };
    for c in [[0.52, -0.08], [0.35, 0.2], [0.66, 0.3], [0.5, 0.3]] {
        let gr = g.grad(c);
        let e = 1e-6;
        let fx = (cost([c[0] + e, c[1]]) - cost([c[0] - e, c[1]])) / (2.0 * e);
        let fy = (cost([c[0], c[1] + e]) - cost([c[0], c[1] - e])) / (2.0 * e);
        assert!(
            (gr[0] - fx).abs() < 1e-4 && (gr[1] - fy).abs() < 1e-4,
            "{c:?}"
        );
    }
}

#[test]
fn jm2d_potential_is_zero_on_a_clear_demo_and_penalises_a_violating_state() {
    let (_, codec, rows) = planner();
    let sc = Scenario::builtin("top_left").expect("loads");
    let pot = AvoidingPotential {
        scenario: &sc,
        codec: &codec,
        weights: ViolationWeights::default(),
    };
    // The first demonstration window starts at the start state, far from Top Left's constraints.
    let mut raw: Vec<f64> = rows[..X_DIM].iter().map(|v| *v as f64).collect();
    let mut x = vec![0.0f32; X_DIM];
    codec.normalize(&raw, &mut x);
    let mut out = [0.0f64; 2];
    pot.log_weights(&x, 1, &[], 2, &mut out).expect("ok");
    assert!(out[0].abs() < 1e-9 && out[0] == out[1], "{out:?}");
    // Put s_3 at the centre of Top Left's circle: depth r + padding = 0.09 m.
    raw[s_idx(3, 2)] = 0.4;
    raw[s_idx(3, 3)] = 0.08;
    codec.normalize(&raw, &mut x);
    pot.log_weights(&x, 1, &[], 1, &mut out[..1]).expect("ok");
    let expect = -1000.0 * 0.09 / 0.05;
    assert!((out[0] - expect).abs() < 1.0, "{} vs {expect}", out[0]);
}

#[test]
fn every_method_runs_closed_loop_on_every_scenario() {
    let (den, codec, _) = planner();
    let settings = MethodSettings {
        jm2d: Jm2dConfig {
            steps: 6,
            n_chains: 4,
            n_k: 1,
            ..MethodSettings::default().jm2d
        },
        ..MethodSettings::default()
    };
    for name in BUILTIN {
        let sc = Scenario::builtin(name).expect("loads");
        for m in Method::ALL {
            let r = run_episode(&den, &codec, &sc, m, &settings, 4, 17).expect("runs");
            assert!(r.steps > 0 && r.steps <= env::MAX_STEPS);
            assert_eq!(r.path.len(), r.steps + 1);
            assert!(r.plans >= r.steps.div_ceil(4));
        }
    }
}

#[test]
fn kde_planner_alone_reaches_the_goal_unconstrained() {
    let (den, codec, _) = planner();
    let settings = MethodSettings {
        jm2d: Jm2dConfig {
            steps: 10,
            ..MethodSettings::default().jm2d
        },
        ..MethodSettings::default()
    };
    let sc = Scenario::unconstrained();
    let ok = (0..4)
        .filter(|s| {
            run_episode(&den, &codec, &sc, Method::Planner, &settings, 4, *s)
                .expect("runs")
                .safe_success
        })
        .count();
    assert!(ok >= 2, "only {ok}/4 episodes succeeded");
}
