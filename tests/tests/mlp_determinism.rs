//! Whether the in-process engine with the shipped maze network gives the same plan for the same
//! seed every time (the service comparison relies on it). Needs `models/maze.safetensors`; run
//! with `cargo test --release -p jm2d-tests --test mlp_determinism -- --ignored`.

use jm2d_service::demo::{DemoContext, DemoPotential};
use jm2d_service::model::load_denoiser;
use jm2d_shared::{InProcessBackend, Jm2dConfig, Jm2dSampler, PlanRequest};

#[test]
#[ignore = "needs the shipped maze model; slow-ish"]
fn mlp_in_process_plans_repeat_bitwise() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/maze.safetensors");
    let denoiser = load_denoiser(&path).expect("maze model");
    let potential = DemoPotential {
        ctx: DemoContext {
            x_dim: denoiser.x_dim(),
            k_dim: 2,
            target: 0.2,
            lambda: 4.0,
            k_max: 2.5,
            x_limit: 1.0,
        },
    };
    let cfg = Jm2dConfig {
        steps: 10,
        n_chains: 16,
        n_k: 16,
        chain_block: 16,
        ..Jm2dConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("pool");
    let backend = InProcessBackend::new(&*denoiser, &potential, cfg.chain_block);
    let mut s = Jm2dSampler::new(backend, cfg).expect("config");
    let req = |seed| PlanRequest {
        seed,
        particles: 1,
        cond: vec![0.0; denoiser.cond_dim()],
    };
    let mut mismatches = 0;
    for seed in 0..6u64 {
        let first = pool.install(|| s.sample(&req(seed))).expect("plan");
        for _ in 0..10 {
            // Interleave another seed so per-thread state (if any) differs between repeats.
            let _ = pool.install(|| s.sample(&req(seed + 100))).expect("plan");
            let again = pool.install(|| s.sample(&req(seed))).expect("plan");
            mismatches += (again != first) as usize;
        }
    }
    assert_eq!(
        mismatches, 0,
        "in-process plans with the maze network did not repeat"
    );
}
