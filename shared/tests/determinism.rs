//! The same plan for 1 or 2 threads and any chain block size (counter-based streams).

use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::{
    InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseSchedule, Plan, PlanRequest, Potential,
};

#[derive(Debug)]
struct HalfPlane;

impl Potential for HalfPlane {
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
        for j in 0..nx {
            for l in 0..nk {
                let (x, k) = (&xs[2 * j..2 * j + 2], ks[l] as f64);
                let g = x[0] as f64 + x[1] as f64 - k;
                out[j * nk + l] = if g <= 0.2 {
                    -(k - 0.3).powi(2)
                } else {
                    f64::NEG_INFINITY
                };
            }
        }
        Ok(())
    }
}

fn run(threads: usize, block: usize) -> Plan {
    run_seed(threads, block, 42)
}

fn run_seed(threads: usize, block: usize, seed: u64) -> Plan {
    run_with(threads, block, seed, |_| {})
}

fn run_with(threads: usize, block: usize, seed: u64, edit: impl Fn(&mut Jm2dConfig)) -> Plan {
    let gmm = Gmm::new(vec![
        Component {
            weight: 1.0,
            mean: vec![-0.4, 0.4],
            std: 0.1,
        },
        Component {
            weight: 1.0,
            mean: vec![0.4, 0.4],
            std: 0.1,
        },
    ])
    .expect("valid");
    let denoiser = GmmDenoiser::new(gmm, NoiseSchedule::cosine(100).expect("valid"));
    let mut config = Jm2dConfig {
        n_chains: 12,
        n_k: 10,
        steps: 10,
        chain_block: block,
        ..Jm2dConfig::default()
    };
    edit(&mut config);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        Jm2dSampler::new(InProcessBackend::new(&denoiser, &HalfPlane, block), config)
            .expect("valid")
            .sample(&PlanRequest {
                seed,
                particles: 6,
                cond: vec![],
            })
            .expect("sample")
    })
}

#[test]
fn plans_are_bitwise_equal_across_threads_and_block_sizes() {
    let reference = run(1, 12);
    // Blocks of 5, 7 and 40 rows span particles (N = 12): one forward batches several particles.
    for (threads, block) in [(2, 12), (1, 5), (2, 1), (2, 7), (2, 40), (1, 72)] {
        let other = run(threads, block);
        assert_eq!(
            reference.x, other.x,
            "x differs at threads={threads} block={block}"
        );
        assert_eq!(
            reference.k, other.k,
            "k differs at threads={threads} block={block}"
        );
        assert_eq!(reference.log_weight, other.log_weight);
    }
}

#[test]
fn different_seeds_give_different_plans() {
    assert_ne!(run_seed(1, 12, 42).x, run_seed(1, 12, 43).x);
}

/// The released Donut settings: own k candidates per plan candidate, a noise-level k schedule,
/// clipped candidates and the final refinement.
fn released(c: &mut Jm2dConfig) {
    c.k_per_x = true;
    c.k_levels = Some(100);
    c.k_beta_end = 0.02;
    c.clip_k = Some(1.0);
    c.k_refine = Some(jm2d_shared::sampler::KRefine {
        iterations: 4,
        samples: 32,
        level_stride: 5,
    });
}

#[test]
fn own_k_candidates_and_refinement_are_deterministic_too() {
    let reference = run_with(1, 12, 42, released);
    for (threads, block) in [(2, 12), (1, 5), (2, 1), (2, 7)] {
        let other = run_with(threads, block, 42, released);
        assert_eq!(reference.x, other.x, "threads={threads} block={block}");
        assert_eq!(reference.k, other.k, "threads={threads} block={block}");
        assert_eq!(reference.log_weight, other.log_weight);
    }
    // Own candidates change the run (N·N_K distinct k̂0 instead of N_K).
    let shared = run_with(1, 12, 42, |c| {
        released(c);
        c.k_per_x = false;
    });
    assert_ne!(reference.k, shared.k);
}

#[test]
fn own_k_candidates_of_a_single_plan_candidate_are_the_shared_ones() {
    let one = |per_x: bool| {
        run_with(1, 4, 9, move |c| {
            c.n_chains = 1;
            c.k_per_x = per_x;
        })
    };
    let (a, b) = (one(true), one(false));
    assert_eq!(a.x, b.x);
    assert_eq!(a.k, b.k);
}
