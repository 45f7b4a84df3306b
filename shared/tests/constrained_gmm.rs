//! The sampler on a GMM prior with an indicator potential recovers the truly constrained
//! distribution.
//!
//! Prior: ½ N(−0.5, 0.15²) + ½ N(0.5, 0.15²) in 1-D; V(x) = 1(x < 0.5) cuts the right mode in
//! half. The constrained distribution puts weight ¼/(½ + ¼) = 1/3 on the right mode, whose
//! truncated mean is 0.5 − 0.15·φ(0)/Φ(0) = 0.5 − 0.15·0.79788 ≈ 0.3803; the left mode keeps
//! weight 2/3 and mean ≈ −0.5 (its tail above 0.5 is negligible).

mod common;

use common::ExactPosteriorBackend;
use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::{
    InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseSchedule, Plan, PlanRequest, Potential,
};

#[derive(Debug)]
struct Below(f64);

impl Potential for Below {
    fn x_dim(&self) -> usize {
        1
    }
    fn k_dim(&self) -> usize {
        0
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        for (o, x) in out.iter_mut().zip(xs) {
            *o = if (*x as f64) < self.0 {
                0.0
            } else {
                f64::NEG_INFINITY
            };
        }
        Ok(())
    }
}

fn prior() -> Gmm {
    Gmm::new(vec![
        Component {
            weight: 1.0,
            mean: vec![-0.5],
            std: 0.15,
        },
        Component {
            weight: 1.0,
            mean: vec![0.5],
            std: 0.15,
        },
    ])
    .expect("valid")
}

struct Summary {
    feasible: f64,
    right_share: f64,
    right_mean: f64,
    left_mean: f64,
}

fn summarise(plan: &Plan) -> Summary {
    let b = plan.particles();
    let xs: Vec<f64> = plan.x.iter().map(|v| *v as f64).collect();
    let right: Vec<f64> = xs.iter().cloned().filter(|x| *x > 0.0).collect();
    let left: Vec<f64> = xs.iter().cloned().filter(|x| *x <= 0.0).collect();
    Summary {
        feasible: (0..b).filter(|i| plan.feasible(*i)).count() as f64 / b as f64,
        right_share: right.len() as f64 / b as f64,
        right_mean: right.iter().sum::<f64>() / right.len().max(1) as f64,
        left_mean: left.iter().sum::<f64>() / left.len().max(1) as f64,
    }
}

const PARTICLES: usize = 400;

fn check(s: &Summary, what: &str) {
    // 400 particles: the std of a share near 1/3 is 0.024; tolerances are ~4 std plus estimator bias.
    assert!(s.feasible > 0.97, "{what}: only {:.3} feasible", s.feasible);
    assert!(
        (s.right_share - 1.0 / 3.0).abs() < 0.1,
        "{what}: right-mode share {:.3}, expected 1/3",
        s.right_share
    );
    assert!(
        (s.right_mean - 0.3803).abs() < 0.05,
        "{what}: right-mode mean {:.4}, expected 0.3803",
        s.right_mean
    );
    assert!(
        (s.left_mean + 0.5).abs() < 0.05,
        "{what}: left-mode mean {:.4}, expected −0.5",
        s.left_mean
    );
}

#[test]
fn jm2d_with_exact_posterior_candidates_recovers_the_constrained_distribution() {
    let potential = Below(0.5);
    let backend = ExactPosteriorBackend {
        gmm: prior(),
        schedule: NoiseSchedule::cosine(100).expect("valid"),
        potential: &potential,
    };
    let config = Jm2dConfig {
        n_chains: 64,
        n_k: 1,
        clip_x: None,
        ..Jm2dConfig::default()
    };
    let plan = Jm2dSampler::new(backend, config)
        .expect("valid")
        .sample(&PlanRequest {
            seed: 3,
            particles: PARTICLES,
            cond: vec![],
        })
        .expect("sample");
    check(&summarise(&plan), "exact posterior candidates");
}

fn nested(substeps: usize) -> Summary {
    let potential = Below(0.5);
    let denoiser = GmmDenoiser::new(prior(), NoiseSchedule::cosine(100).expect("valid"));
    let config = Jm2dConfig {
        n_chains: 64,
        n_k: 1,
        clip_x: None,
        inner_substeps: substeps,
        ..Jm2dConfig::default()
    };
    let backend = InProcessBackend::new(&denoiser, &potential, config.chain_block);
    let plan = Jm2dSampler::new(backend, config)
        .expect("valid")
        .sample(&PlanRequest {
            seed: 3,
            particles: PARTICLES,
            cond: vec![],
        })
        .expect("sample");
    summarise(&plan)
}

#[test]
fn jm2d_with_fine_nested_chains_recovers_the_constrained_distribution() {
    // Inner chains on 4 levels per outer level (100 = the planner's T): close to exact candidates.
    check(&nested(4), "nested chains, 4 substeps");
}

#[test]
fn jm2d_with_the_papers_nested_chains_is_close_but_loses_boundary_particles() {
    // With chains on the outer levels (the paper), the chain from level 1 is a single
    // deterministic step: its N candidates coincide, so a particle that sits just outside the
    // boundary at level 1 cannot be pulled back. Measured: 0.920 feasible, right share 0.372.
    let s = nested(1);
    assert!(s.feasible > 0.88, "only {:.3} feasible", s.feasible);
    assert!(
        (s.right_share - 1.0 / 3.0).abs() < 0.1,
        "right share {:.3}",
        s.right_share
    );
    assert!(
        s.feasible < nested(4).feasible,
        "finer chains should not be worse"
    );
}

#[test]
fn unconstrained_planner_keeps_both_modes_equal() {
    // Sanity check of the fixture itself: without the constraint the right mode holds ½.
    let denoiser = GmmDenoiser::new(prior(), NoiseSchedule::cosine(100).expect("valid"));
    let x = jm2d_shared::baselines::sample_planner(
        &denoiser,
        jm2d_shared::baselines::PlainSettings {
            steps: 25,
            eta: 1.0,
            clip: None,
            noise_scale: 1.0,
        },
        5,
        PARTICLES,
        &[],
    )
    .expect("sample");
    let right = x.iter().filter(|v| **v > 0.0).count() as f64 / PARTICLES as f64;
    assert!((right - 0.5).abs() < 0.1, "right share {right}");
}
