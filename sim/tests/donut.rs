//! The Donut scenarios: potentials against closed forms, and every method on the same scenario.

use jm2d_shared::gmm::GmmDenoiser;
use jm2d_shared::{Jm2dConfig, NoiseSchedule, Potential};
use jm2d_sim::donut::geometry::Disc;
use jm2d_sim::donut::joint::{self, JointMethod, PathPotential};
use jm2d_sim::donut::scenario::DonutScenario;
use jm2d_sim::donut::{constrained, constrained_prior, joint_prior};

#[test]
fn path_potential_closed_forms() {
    let p = PathPotential {
        obstacles: vec![Disc {
            center: [0.0, 0.0],
            radius: 0.2,
        }],
        lambda: 2.0,
    };
    // Detour over the obstacle: s = (−0.5, 0), v = (0, 0.5), g = (0.5, 0): length 2·√0.5.
    let lw = p.log_weight([-0.5, 0.0, 0.5, 0.0], [0.0, 0.5]);
    assert!((lw - 2.0 * 0.5f64.sqrt() / 2.0).abs() < 1e-12, "{lw}");
    // Straight through the obstacle, start inside it, via point outside the prior's box: infeasible.
    assert_eq!(
        p.log_weight([-0.5, 0.0, 0.5, 0.0], [0.0, 0.0]),
        f64::NEG_INFINITY
    );
    assert_eq!(
        p.log_weight([0.1, 0.0, 0.5, 0.5], [0.5, 0.9]),
        f64::NEG_INFINITY
    );
    assert_eq!(
        p.log_weight([-0.5, 0.0, 0.5, 0.0], [0.0, 1.1]),
        f64::NEG_INFINITY
    );
    // The batched interface agrees with the scalar one, row-major nx × nk.
    let xs = [-0.5f32, 0.0, 0.5, 0.0, 0.1, 0.0, 0.5, 0.5];
    let ks = [0.0f32, 0.5, 0.0, 0.0];
    let mut out = [0.0; 4];
    p.log_weights(&xs, 2, &ks, 2, &mut out).expect("shapes");
    assert!(out[0].is_finite() && out[1] == f64::NEG_INFINITY && out[2] == f64::NEG_INFINITY);
}

fn small_config() -> Jm2dConfig {
    Jm2dConfig {
        steps: 15,
        n_chains: 16,
        n_k: 16,
        ..Jm2dConfig::default()
    }
}

#[test]
fn every_joint_method_runs_on_the_shipped_scenario_and_jm2d_is_most_compatible() {
    let scenario = DonutScenario::default_scenario();
    let d = GmmDenoiser::new(joint_prior(), NoiseSchedule::cosine(100).expect("valid"));
    let mut compat = Vec::new();
    for m in JointMethod::ALL {
        let r = joint::run(m, &d, &scenario.joint, &small_config(), 1, 32, 7).expect("run");
        assert_eq!(r.plan.particles(), 32);
        assert_eq!(r.plan.x.len(), 32 * 4);
        assert_eq!(r.plan.k.len(), 32 * 2);
        // The reported feasibility is the potential's verdict on the returned pair.
        for b in 0..32 {
            let x = [0, 1, 2, 3].map(|i| r.plan.x_row(b)[i] as f64);
            let k = [r.plan.k_row(b)[0] as f64, r.plan.k_row(b)[1] as f64];
            assert_eq!(
                scenario.joint.log_weight(x, k).is_finite(),
                r.plan.feasible(b)
            );
        }
        compat.push(r.compatible);
    }
    // Deterministic (fixed seed); measured at this size (cargo test -p jm2d-sim --test donut):
    // sequential 0.219, gibbs 0.188, jm2d 0.406.
    assert!(
        compat[2] > compat[0],
        "jm2d {} vs sequential {}",
        compat[2],
        compat[0]
    );
}

#[test]
fn projection_is_always_feasible_and_jm2d_stays_on_the_ring() {
    let scenario = DonutScenario::default_scenario();
    let d = GmmDenoiser::new(
        constrained_prior(),
        NoiseSchedule::cosine(100).expect("valid"),
    );
    let f = &scenario.constrained.feasible;
    let reference = constrained::reference_samples(f, 200, 1);
    assert_eq!(reference.len(), 200);
    let cfg = Jm2dConfig {
        n_k: 1,
        ..small_config()
    };
    let proj = constrained::run_projection(&d, f, &reference, &cfg, 32, 3).expect("projection");
    assert_eq!(proj.ca, 1.0);
    let jm2d = constrained::run_jm2d(&d, f, &reference, &cfg, 32, 3).expect("jm2d");
    assert!(jm2d.ood < 0.1, "JM2D samples left the ring: {}", jm2d.ood);
    assert!(jm2d.ca > 0.3, "CA {}", jm2d.ca);
}
