//! A U-Net planner served by the real denoiser workers gives the plan the in-process engine gives
//! with the same model file, for several pool sizes and chain blocks.

use std::time::{Duration, Instant};

use jm2d_client::PlanOrder;
use jm2d_network::unet::{Layout, UnetArchitecture, UnetDenoiser};
use jm2d_network::{Normalization, load_denoiser};
use jm2d_shared::{InProcessBackend, Jm2dConfig, Jm2dSampler, NoiseSchedule, PlanRequest};
use jm2d_tests::{TestPotential, start, test_config, test_context, unique_name};
use rand::SeedableRng;

const SERVICE: &str = env!("CARGO_BIN_EXE_jm2d-test-service");
const EVALUATOR: &str = env!("CARGO_BIN_EXE_jm2d-test-evaluator");

/// A small random U-Net over plans of 2 steps × 1 value (the test potential's x_dim 2).
fn write_unet(name: &str) -> std::path::PathBuf {
    let arch = UnetArchitecture {
        horizon: 2,
        transition_dim: 1,
        cond_dim: 0,
        down_dims: vec![4, 8],
        kernel_size: 3,
        n_groups: 2,
        time_embed_dim: 8,
        film_scale: true,
        cond_fourier: None,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let params = Layout::new(&arch).init(&mut rng);
    let m = UnetDenoiser::new(
        arch,
        params,
        Normalization::identity(2, 0),
        NoiseSchedule::cosine(100).expect("T"),
    )
    .expect("model");
    let path = std::env::temp_dir().join(format!("jm2d-test-unet-{name}.safetensors"));
    m.save(&path, None).expect("save");
    path
}

#[test]
fn a_unet_planner_through_the_service_matches_in_process() {
    for (d, e, block) in [(1, 1, 6), (2, 1, 4)] {
        let name = unique_name(&format!("unet-{d}-{e}-{block}"));
        let model = write_unet(&name);
        let mut cfg = test_config(&name, EVALUATOR, d, e);
        cfg.denoiser.command = vec![
            "{exe}".into(),
            "denoiser-worker".into(),
            "--model".into(),
            model.display().to_string(),
        ];
        let service = start(SERVICE, &cfg);
        let mut client = service.connect().expect("connect");
        let sampler = Jm2dConfig {
            steps: 6,
            n_chains: 8,
            n_k: 6,
            chain_block: block,
            ..Jm2dConfig::default()
        };
        let denoiser = load_denoiser(&model).expect("load");
        let potential = TestPotential {
            ctx: test_context(),
        };
        for seed in [5u64, 9] {
            let request = PlanRequest {
                seed,
                particles: 2,
                cond: vec![],
            };
            let order = PlanOrder {
                request: request.clone(),
                config: Some(sampler.clone()),
                k_dim: 2,
                context: test_context().encode(),
                deadline_unix_ms: None,
            };
            let via = client
                .plan(order, Instant::now() + Duration::from_secs(60))
                .expect("plan through the service");
            let backend = InProcessBackend::new(&denoiser, &potential, 3);
            let mut s = Jm2dSampler::new(backend, sampler.clone()).expect("config");
            let reference = s.sample(&request).expect("in-process plan");
            assert_eq!(via, reference, "D={d} E={e} block={block} seed={seed}");
        }
        let _ = std::fs::remove_file(&model);
    }
}
