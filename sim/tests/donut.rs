//! The Donut scenarios: potentials against closed forms, and every method on the shipped tasks.

use jm2d_shared::sampler::KRefine;
use jm2d_shared::{Jm2dConfig, NoiseSchedule, Potential};
use jm2d_sim::donut::constrained::{self, ConstrainedTask};
use jm2d_sim::donut::geometry::Disc;
use jm2d_sim::donut::joint::{self, JointMethod, JointPotential, JointSettings, KMap, Objective};
use jm2d_sim::donut::pair::PairDenoiser;
use jm2d_sim::donut::scenario::{ConstrainedScenario, JointScenario};

#[test]
fn joint_potential_closed_forms() {
    let p = JointPotential {
        obstacles: vec![Disc {
            center: [0.0, 0.0],
            radius: 0.2,
        }],
        lambda: 2.0,
        k_map: KMap::Identity,
        objective: Objective::PathLength,
    };
    // Detour over the obstacle: p1 = (−0.5, 0), q = (0, 0.5), p2 = (0.5, 0): length 2·√0.5.
    let lw = p.log_weight([-0.5, 0.0, 0.5, 0.0], [0.0, 0.5]);
    assert!((lw - 2.0 * 0.5f64.sqrt() / 2.0).abs() < 1e-12, "{lw}");
    // Straight through the obstacle, an end point inside it, k outside p0's box: infeasible.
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
    // The released task's map and objective: k = (r, θ) = (1, 0.25) is q = (0, 0.6); the
    // triangle (q, p1, p2) with p1 = (−0.8, 0.6), p2 = (0.8, 0.6) has perimeter 0.8 + 0.8 + 1.6.
    let released = JointPotential {
        obstacles: vec![],
        lambda: 0.1,
        k_map: KMap::Polar { radius: 0.6 },
        objective: Objective::Perimeter,
    };
    let q = released.k_map.point([-1.0, 0.25]);
    assert!(q[0].abs() < 1e-12 && (q[1] - 0.6).abs() < 1e-12, "{q:?}");
    let lw = released.log_weight([-0.8, 0.6, 0.8, 0.6], [1.0, 0.25]);
    assert!((lw - 3.2 / 0.1).abs() < 1e-9, "{lw}");
    // The batched interface agrees with the scalar one, row-major nx × nk.
    let xs = [-0.5f32, 0.0, 0.5, 0.0, 0.1, 0.0, 0.5, 0.5];
    let ks = [0.0f32, 0.5, 0.0, 0.0];
    let mut out = [0.0; 4];
    p.log_weights(&xs, 2, &ks, 2, &mut out).expect("shapes");
    assert!(out[0].is_finite() && out[1] == f64::NEG_INFINITY && out[2] == f64::NEG_INFINITY);
}

fn small_settings() -> JointSettings {
    let jm2d = Jm2dConfig {
        // Ten outer levels, the nested chains on the planner's full 100-level grid.
        steps: 10,
        inner_substeps: 10,
        n_chains: 32,
        n_k: 32,
        k_levels: Some(100),
        k_beta_end: 0.02,
        clip_k: Some(1.0),
        k_per_x: true,
        k_refine: Some(KRefine {
            iterations: 10,
            samples: 128,
            level_stride: 5,
        }),
        ..Jm2dConfig::default()
    };
    JointSettings {
        gibbs: Jm2dConfig {
            k_per_x: false,
            ..jm2d.clone()
        },
        jm2d,
        gibbs_n_k: 512,
    }
}

#[test]
fn every_joint_method_runs_on_the_released_task_and_jm2d_is_most_compatible() {
    let scenario = JointScenario::default_scenario();
    let d = PairDenoiser::new(
        scenario
            .data
            .denoiser(NoiseSchedule::cosine(100).expect("valid")),
    )
    .expect("unconditional");
    let data = scenario.data.clone();
    let ood = move |p: [f64; 2]| data.is_ood(p);
    let mut compat = Vec::new();
    for m in JointMethod::ALL {
        let r = joint::run(m, &d, &scenario.joint, &small_settings(), 32, 7, &ood).expect("run");
        assert_eq!(r.plan.particles(), 32);
        assert_eq!(r.plan.x.len(), 32 * 4);
        assert_eq!(r.plan.k.len(), 32 * 2);
        // The reported feasibility is the potential's verdict on the returned pair, and k stays
        // in p0's box (candidates are clipped).
        for b in 0..32 {
            let x = [0, 1, 2, 3].map(|i| r.plan.x_row(b)[i] as f64);
            let k = [r.plan.k_row(b)[0] as f64, r.plan.k_row(b)[1] as f64];
            assert_eq!(
                scenario.joint.log_weight(x, k).is_finite(),
                r.plan.feasible(b)
            );
            assert!(k[0].abs() <= 1.0 && k[1].abs() <= 1.0, "{k:?}");
        }
        // The planner alone walks only the 10 outer levels (a coarse DDPM: a few points land
        // off the annulus); JM2D's and Gibbs' x come from the full-grid chains.
        let ood_limit = if m == JointMethod::Sequential {
            0.15
        } else {
            0.05
        };
        assert!(r.ood <= ood_limit, "{}: OOD {}", m.name(), r.ood);
        compat.push(r.compatible);
    }
    // Deterministic (fixed seed); printed with `-- --nocapture`: measured 0 / 0.125 / 0.375.
    eprintln!(
        "compatible: sequential {} gibbs {} jm2d {}",
        compat[0], compat[1], compat[2]
    );
    assert!(
        compat[2] > compat[1] && compat[2] > compat[0],
        "sequential {} gibbs {} jm2d {}",
        compat[0],
        compat[1],
        compat[2]
    );
}

#[test]
fn projection_is_always_valid_and_leaves_the_donut_while_jm2d_stays_on_it() {
    let scenario = ConstrainedScenario::default_scenario();
    let d = scenario
        .data
        .denoiser(NoiseSchedule::cosine(100).expect("valid"));
    let reference = constrained::reference_samples(&scenario.data, &scenario.feasible, 200, 1);
    assert_eq!(reference.len(), 200);
    let task = ConstrainedTask {
        data: &scenario.data,
        feasible: &scenario.feasible,
        reference: &reference,
    };
    let cfg = Jm2dConfig {
        steps: 15,
        n_chains: 32,
        n_k: 1,
        ..Jm2dConfig::default()
    };
    let proj = constrained::run_projection(&d, task, &cfg, 32, 3).expect("projection");
    assert_eq!(proj.ca, 1.0);
    // Points left of x = −0.2 are projected onto the wall's far side, x ≤ −1.2: off the donut.
    assert!(proj.ood > 0.2, "projection OOD {}", proj.ood);
    let jm2d = constrained::run_jm2d(&d, task, &cfg, 32, 3).expect("jm2d");
    assert!(jm2d.ood < 0.05, "JM2D samples left the donut: {}", jm2d.ood);
    assert!(jm2d.ca > 0.3, "CA {}", jm2d.ca);
}
