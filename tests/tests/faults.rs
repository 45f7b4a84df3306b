//! Fault tests: controllers SIGKILLed mid-request, workers that never start. They start the real
//! service binary, the tests' evaluator and the tests' client binary (the process that is killed).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest};
use jm2d_tests::{TestPotential, start, test_config, test_context, test_model, unique_name};

const SERVICE: &str = env!("CARGO_BIN_EXE_jm2d-test-service");
const EVALUATOR: &str = env!("CARGO_BIN_EXE_jm2d-test-evaluator");
const CLIENT: &str = env!("CARGO_BIN_EXE_jm2d-test-client");

fn small_config() -> Jm2dConfig {
    Jm2dConfig {
        steps: 8,
        n_chains: 12,
        n_k: 10,
        chain_block: 4,
        ..Jm2dConfig::default()
    }
}

fn order(seed: u64, cfg: &Jm2dConfig) -> PlanOrder {
    PlanOrder::new(
        PlanRequest {
            seed,
            particles: 2,
            cond: vec![],
        },
        2,
        test_context().encode(),
    )
    .with_config(cfg.clone())
}

fn in_process(seed: u64, cfg: &Jm2dConfig) -> Plan {
    let denoiser = test_model().denoiser().expect("test model");
    let potential = TestPotential {
        ctx: test_context(),
    };
    let backend = InProcessBackend::new(&denoiser, &potential, cfg.chain_block);
    let mut s = Jm2dSampler::new(backend, cfg.clone()).expect("test config");
    s.sample(&PlanRequest {
        seed,
        particles: 2,
        cond: vec![],
    })
    .expect("in-process plan")
}

fn deadline() -> Instant {
    Instant::now() + Duration::from_secs(60)
}

/// Starts a victim client that submits `requests` heavy orders and returns once they are sent.
fn victim(name: &str, requests: u64, seed: u64) -> Child {
    let mut child = Command::new(CLIENT)
        .args([name, &requests.to_string(), &seed.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the test client");
    let out = child.stdout.take().expect("piped stdout");
    let mut line = String::new();
    BufReader::new(out)
        .read_line(&mut line)
        .expect("read the test client");
    assert_eq!(line.trim(), "submitted", "the test client failed");
    child
}

fn sigkill(mut c: Child) {
    c.kill().expect("SIGKILL the test client");
    let _ = c.wait();
}

#[test]
fn plans_of_sigkilled_clients_never_reach_another_client() {
    let name = unique_name("killed-clients");
    let mut cfg = test_config(&name, EVALUATOR, 1, 1);
    cfg.max_in_flight = 2;
    let service = start(SERVICE, &cfg);
    let sc = small_config();
    let reference: Vec<Plan> = (0..3).map(|s| in_process(s, &sc)).collect();
    // A client that runs through all the kills.
    let mut steady = service.connect().expect("connect");
    for round in 0..4u64 {
        // The victim's two heavy requests occupy both sampler threads when it dies.
        sigkill(victim(&name, 2, 100 + 10 * round));
        // A new client takes the dead one's connection (its request ids start again at 0).
        let mut fresh = Client::connect(&name).expect("connect after the kill");
        for (seed, want) in reference.iter().enumerate() {
            let got = fresh
                .plan(order(seed as u64, &sc), deadline())
                .unwrap_or_else(|e| panic!("round {round} seed {seed}: {e}"));
            assert_eq!(&got, want, "round {round}: new client, seed {seed}");
            let got = steady
                .plan(order(seed as u64, &sc), deadline())
                .unwrap_or_else(|e| panic!("round {round} seed {seed}: {e}"));
            assert_eq!(&got, want, "round {round}: steady client, seed {seed}");
        }
        assert!(fresh.outstanding() == 0 && steady.outstanding() == 0);
        eprintln!(
            "round {round}: new client dropped {} mismatched replies, resent {} requests",
            fresh.mismatched_replies(),
            fresh.resent_requests()
        );
    }
}
