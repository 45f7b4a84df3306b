//! Fault tests: controllers SIGKILLed mid-request, workers that never start. They start the real
//! service binary, the tests' evaluator and the tests' client binary (the process that is killed).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use jm2d_client::StatusReport;
use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest};
use jm2d_tests::{
    TestPotential, heavy_order, start, test_config, test_context, test_model, unique_name,
};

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
fn victim(name: &str, requests: u64, seed: u64, particles: usize) -> Child {
    let mut child = Command::new(CLIENT)
        .args([
            name,
            &requests.to_string(),
            &seed.to_string(),
            &particles.to_string(),
        ])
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
        sigkill(victim(&name, 2, 100 + 10 * round, 4));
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

fn jobs_done(s: &StatusReport) -> u64 {
    s.workers.iter().map(|w| w.jobs_done).sum()
}

/// Waits until the service reports `n` cancelled requests and none in flight or queued, and
/// checks that at most one more job per worker (those running at the cancellation) completes.
fn assert_stops_within_one_job(client: &mut Client, n: u64, what: &str) {
    let t0 = Instant::now();
    let s = loop {
        let s = client.status(Duration::from_secs(5)).expect("status");
        if s.requests_cancelled >= n && s.in_flight.is_empty() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "{what}: not cancelled within 3 s: {} cancelled, {} in flight, {} + {} jobs queued",
            s.requests_cancelled,
            s.in_flight.len(),
            s.queued_chain_jobs,
            s.queued_pair_jobs
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(s.requests_cancelled, n, "{what}");
    assert_eq!((s.queued_chain_jobs, s.queued_pair_jobs), (0, 0), "{what}");
    let at_cancel = jobs_done(&s);
    std::thread::sleep(Duration::from_millis(500));
    let later = client.status(Duration::from_secs(5)).expect("status");
    assert!(
        jobs_done(&later) <= at_cancel + s.workers.len() as u64,
        "{what}: {} jobs done after the cancellation",
        jobs_done(&later) - at_cancel
    );
}

#[test]
fn requests_of_dead_or_cancelling_clients_stop_within_one_job() {
    let name = unique_name("cancel");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().expect("connect");
    // 128 particles: about 10 s of work if nobody stops it.
    let v = victim(&name, 1, 7, 128);
    std::thread::sleep(Duration::from_millis(200));
    sigkill(v);
    assert_stops_within_one_job(&mut client, 1, "SIGKILLed client");

    // A client that cancels its own request.
    let t = client
        .submit(heavy_order(8, 128), Some(deadline()))
        .expect("submit");
    std::thread::sleep(Duration::from_millis(200));
    client.cancel(t).expect("cancel");
    assert_stops_within_one_job(&mut client, 2, "cancelled request");

    // The service is idle again and answers.
    let sc = small_config();
    let plan = client.plan(order(1, &sc), deadline()).expect("plan");
    assert_eq!(plan, in_process(1, &sc));
}
