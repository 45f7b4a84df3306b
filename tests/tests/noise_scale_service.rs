//! `Jm2dConfig::noise_scale` reaches the denoiser workers: a plan through the service with scaled
//! noise equals the in-process one and differs from the textbook sampler's.

use std::time::{Duration, Instant};

use jm2d_client::PlanOrder;
use jm2d_shared::{Jm2dConfig, Plan, PlanRequest};
use jm2d_tests::{start, test_config, test_context, unique_name};

const SERVICE: &str = env!("CARGO_BIN_EXE_jm2d-test-service");
const EVALUATOR: &str = env!("CARGO_BIN_EXE_jm2d-test-evaluator");

fn config(noise_scale: f64) -> Jm2dConfig {
    Jm2dConfig {
        steps: 8,
        n_chains: 12,
        n_k: 10,
        chain_block: 5,
        noise_scale,
        ..Jm2dConfig::default()
    }
}

fn in_process(seed: u64, cfg: &Jm2dConfig) -> Plan {
    jm2d_tests::in_process_plan(seed, 2, cfg)
}

#[test]
fn scaled_noise_travels_to_the_workers() {
    let name = unique_name("noise-scale");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().expect("connects");
    let cfg = config(0.5);
    let order = PlanOrder {
        request: PlanRequest {
            seed: 7,
            particles: 2,
            cond: vec![],
        },
        config: Some(cfg.clone()),
        k_dim: 2,
        context: test_context().encode(),
        deadline_unix_ms: None,
    };
    let via = client
        .plan(order, Instant::now() + Duration::from_secs(60))
        .expect("plan");
    assert_eq!(via, in_process(7, &cfg));
    assert_ne!(
        via.x,
        in_process(7, &config(1.0)).x,
        "the scale must matter"
    );
}
