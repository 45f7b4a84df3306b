//! Cor. 1: with V(x, k) = Vx(x)·Vk(k) and a uniform p(k), the joint sampler's x-part is
//! conditional generation with Vx and its k-part is model-based diffusion with Vk.
//!
//! The pair weights factorise, w_jl ∝ Vx(x̂_j) Vk(k̂_l), so x̄0 and k̄0 are exactly the
//! single-variable estimates. All three runs draw the same candidates (streams keyed by
//! (seed, step, particle, lane)), so the plans agree up to float summation order.

use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::{
    InProcessBackend, Jm2dConfig, Jm2dSampler, NoPlanner, NoiseSchedule, PlanRequest, Potential,
};

/// Vx(x) = exp(−2|x − a|²) on x ∈ R², Vk(k) = exp(−|k − b|²) on k ∈ R²,
/// with a flat p(k). `parts` selects which factors exist (the other variable has width 0).
#[derive(Debug, Clone, Copy)]
struct Factored {
    x: bool,
    k: bool,
}

fn log_vx(x: &[f32]) -> f64 {
    -2.0 * ((x[0] as f64 - 0.4).powi(2) + (x[1] as f64 + 0.2).powi(2))
}

fn log_vk(k: &[f32]) -> f64 {
    // No hard box here: with one, a step where all k̂ are infeasible falls back to uniform
    // weights in the joint run but not in conditional generation, which Cor. 1 does not cover.
    -((k[0] as f64 - 0.5).powi(2) + (k[1] as f64 - 0.1).powi(2))
}

impl Potential for Factored {
    fn x_dim(&self) -> usize {
        if self.x { 2 } else { 0 }
    }
    fn k_dim(&self) -> usize {
        if self.k { 2 } else { 0 }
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
        for j in 0..nx {
            for l in 0..nk {
                let lx = if self.x {
                    log_vx(&xs[2 * j..2 * j + 2])
                } else {
                    0.0
                };
                let lk = if self.k {
                    log_vk(&ks[2 * l..2 * l + 2])
                } else {
                    0.0
                };
                out[j * nk + l] = lx + lk;
            }
        }
        Ok(())
    }
}

fn prior() -> Gmm {
    Gmm::new(vec![
        Component {
            weight: 1.0,
            mean: vec![-0.5, 0.3],
            std: 0.2,
        },
        Component {
            weight: 2.0,
            mean: vec![0.5, -0.3],
            std: 0.15,
        },
    ])
    .expect("valid")
}

#[test]
fn factorised_potential_splits_into_conditional_generation_and_mbd() {
    let schedule = NoiseSchedule::cosine(100).expect("valid");
    let planner = GmmDenoiser::new(prior(), schedule.clone());
    let base = Jm2dConfig {
        n_chains: 16,
        n_k: 16,
        steps: 20,
        ..Jm2dConfig::default()
    };
    let req = PlanRequest {
        seed: 11,
        particles: 8,
        cond: vec![],
    };

    let joint_v = Factored { x: true, k: true };
    let joint = Jm2dSampler::new(InProcessBackend::new(&planner, &joint_v, 4), base.clone())
        .expect("valid")
        .sample(&req)
        .expect("joint");

    let cond_v = Factored { x: true, k: false };
    let cond = Jm2dSampler::new(
        InProcessBackend::new(&planner, &cond_v, 4),
        Jm2dConfig {
            n_k: 1,
            ..base.clone()
        },
    )
    .expect("valid")
    .sample(&req)
    .expect("conditional");

    let none = NoPlanner::new(schedule);
    let mbd_v = Factored { x: false, k: true };
    let mbd = Jm2dSampler::new(
        InProcessBackend::new(&none, &mbd_v, 4),
        Jm2dConfig {
            n_chains: 1,
            ..base
        },
    )
    .expect("valid")
    .sample(&req)
    .expect("mbd");

    let max_dx = joint
        .x
        .iter()
        .zip(&cond.x)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let max_dk = joint
        .k
        .iter()
        .zip(&mbd.k)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        max_dx < 1e-4,
        "x differs from conditional generation by {max_dx}"
    );
    assert!(max_dk < 1e-4, "k differs from MBD by {max_dk}");
    // And the comparison is not vacuous: the potential moved the samples.
    assert!(joint.x.iter().any(|v| v.abs() > 0.05) && joint.k.iter().any(|v| v.abs() > 0.05));
}

#[test]
fn a_coupled_potential_does_not_split() {
    // Control for the test above: when V couples x and k the x-part differs from conditional
    // generation with the x-factor alone (else the test above would pass for any potential).
    #[derive(Debug)]
    struct Coupled;
    impl Potential for Coupled {
        fn x_dim(&self) -> usize {
            2
        }
        fn k_dim(&self) -> usize {
            2
        }
        fn log_weights(
            &self,
            xs: &[f32],
            nx: usize,
            ks: &[f32],
            nk: usize,
            out: &mut [f64],
        ) -> Result<(), PotentialError> {
            for j in 0..nx {
                for l in 0..nk {
                    let d: f64 = (0..2)
                        .map(|t| (xs[2 * j + t] as f64 - ks[2 * l + t] as f64).powi(2))
                        .sum();
                    out[j * nk + l] = log_vx(&xs[2 * j..2 * j + 2]) - 4.0 * d;
                }
            }
            Ok(())
        }
    }
    let schedule = NoiseSchedule::cosine(100).expect("valid");
    let planner = GmmDenoiser::new(prior(), schedule);
    let base = Jm2dConfig {
        n_chains: 16,
        n_k: 16,
        steps: 20,
        ..Jm2dConfig::default()
    };
    let req = PlanRequest {
        seed: 11,
        particles: 8,
        cond: vec![],
    };
    let joint = Jm2dSampler::new(InProcessBackend::new(&planner, &Coupled, 4), base.clone())
        .expect("valid")
        .sample(&req)
        .expect("joint");
    let cond_v = Factored { x: true, k: false };
    let cond = Jm2dSampler::new(
        InProcessBackend::new(&planner, &cond_v, 4),
        Jm2dConfig { n_k: 1, ..base },
    )
    .expect("valid")
    .sample(&req)
    .expect("cond");
    let max_dx = joint
        .x
        .iter()
        .zip(&cond.x)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_dx > 1e-3, "coupling had no effect ({max_dx})");
}
