//! One JM2D plan on a GMM prior at the paper's real-robot setting (I = 25, N = N_K = 128),
//! on 1 and 2 rayon threads. Run: `cargo bench -p jm2d-shared --bench plan`.
//! The ratio of the two medians is the parallel speed-up of the in-process backend.

use criterion::{Criterion, criterion_group, criterion_main};
use jm2d_shared::error::PotentialError;
use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::{
    InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseSchedule, PlanRequest, Potential,
};

/// A cheap coupling potential (x ∈ R⁸, k ∈ R²): feasible when the first two plan coordinates
/// stay within 0.3 of k, with a quadratic preference; so the benchmark measures the engine.
#[derive(Debug)]
struct Coupling;

impl Potential for Coupling {
    fn x_dim(&self) -> usize {
        8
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
                let d0 = xs[8 * j] as f64 - ks[2 * l] as f64;
                let d1 = xs[8 * j + 1] as f64 - ks[2 * l + 1] as f64;
                let d2 = d0 * d0 + d1 * d1;
                out[j * nk + l] = if d2 < 0.09 { -d2 } else { f64::NEG_INFINITY };
            }
        }
        Ok(())
    }
}

fn bench(c: &mut Criterion) {
    let gmm = Gmm::new(
        (0..8)
            .map(|m| Component {
                weight: 1.0,
                mean: (0..8).map(|d| if d == m { 0.5 } else { -0.1 }).collect(),
                std: 0.1,
            })
            .collect(),
    )
    .expect("valid mixture");
    let denoiser = GmmDenoiser::new(gmm, NoiseSchedule::cosine(100).expect("valid"));
    let config = Jm2dConfig {
        steps: 25,
        n_chains: 128,
        n_k: 128,
        chain_block: 16,
        ..Jm2dConfig::default()
    };
    let mut group = c.benchmark_group("jm2d_plan_I25_N128_NK128");
    group.sample_size(10);
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        group.bench_function(format!("threads_{threads}"), |b| {
            b.iter(|| {
                pool.install(|| {
                    let backend = InProcessBackend::new(&denoiser, &Coupling, config.chain_block);
                    Jm2dSampler::new(backend, config.clone())
                        .expect("valid")
                        .sample(&PlanRequest {
                            seed: 1,
                            particles: 1,
                            cond: vec![],
                        })
                        .expect("plan")
                })
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
