//! Cross-process tests: they start the real service binary (which spawns the real denoiser
//! workers) and the tests' own evaluator binary, and compare with the in-process engine.

use std::process::Command;
use std::time::{Duration, Instant};

use jm2d_client::ipc::SpinPoll;
use jm2d_client::{Client, ClientError, PlanOrder};
use jm2d_shared::{Jm2dConfig, Plan, PlanRequest};
use jm2d_tests::{alive, services_of, start, test_config, test_context, unique_name};

const SERVICE: &str = env!("CARGO_BIN_EXE_jm2d-test-service");
const EVALUATOR: &str = env!("CARGO_BIN_EXE_jm2d-test-evaluator");

fn small_config(chain_block: usize) -> Jm2dConfig {
    Jm2dConfig {
        steps: 8,
        n_chains: 12,
        n_k: 10,
        chain_block,
        ..Jm2dConfig::default()
    }
}

fn order(seed: u64, particles: usize, cfg: &Jm2dConfig) -> PlanOrder {
    PlanOrder {
        request: PlanRequest {
            seed,
            particles,
            cond: vec![],
        },
        config: Some(cfg.clone()),
        k_dim: 2,
        context: test_context().encode(),
        deadline_unix_ms: None,
    }
}

fn in_process(seed: u64, particles: usize, cfg: &Jm2dConfig) -> Plan {
    jm2d_tests::in_process_plan(seed, particles, cfg)
}

/// A plan that takes long enough (hundreds of ms with 8+ particles) to act on it mid-way.
fn slow_config() -> Jm2dConfig {
    Jm2dConfig {
        steps: 25,
        n_chains: 256,
        n_k: 64,
        chain_block: 8,
        ..Jm2dConfig::default()
    }
}

fn deadline() -> Instant {
    Instant::now() + Duration::from_secs(60)
}

#[test]
fn service_returns_the_in_process_plan_for_any_pools_and_block_size() {
    // Blocks of 5, 3 and 30 rows span particles (N = 12): one job batches several particles.
    for (d, e, block) in [(1, 1, 16), (2, 1, 5), (1, 2, 3), (2, 2, 1), (2, 1, 30)] {
        let name = unique_name(&format!("same-{d}-{e}-{block}"));
        let service = start(SERVICE, &test_config(&name, EVALUATOR, d, e));
        let mut client = service.connect().unwrap();
        for seed in [3u64, 11] {
            let cfg = small_config(block);
            let via = client.plan(order(seed, 3, &cfg), deadline()).unwrap();
            // The in-process reference with a different block size: blocking must not matter.
            let reference = in_process(seed, 3, &small_config(4));
            assert_eq!(via, reference, "D={d} E={e} block={block} seed={seed}");
            assert!(
                via.log_weight.iter().any(|w| w.is_finite()),
                "test scenario should have feasible plans"
            );
        }
    }
}

#[test]
fn several_requests_in_flight_are_answered_and_each_matches() {
    // 1: every request runs on the dispatcher thread, one after the other; 3: one there and
    // two on sampler threads at once, the fourth queued.
    for in_flight in [1, 3] {
        let name = unique_name(&format!("inflight{in_flight}"));
        let mut cfg = test_config(&name, EVALUATOR, 2, 2);
        cfg.max_in_flight = in_flight;
        let service = start(SERVICE, &cfg);
        let mut client = service.connect().unwrap();
        let sc = small_config(4);
        let tickets: Vec<_> = (0..4u64)
            .map(|seed| {
                (
                    seed,
                    client
                        .submit(order(seed, 2, &sc), Some(deadline()))
                        .unwrap(),
                )
            })
            .collect();
        // Non-blocking poll of a fresh request: not ready yet, or ready; never an error.
        let _ = client.poll(tickets[0].1).unwrap();
        for (seed, t) in tickets {
            let plan = client.wait(t).unwrap();
            assert_eq!(
                plan,
                in_process(seed, 2, &sc),
                "in flight {in_flight}, seed {seed}"
            );
        }
        let status = client.status(Duration::from_secs(5)).unwrap();
        assert_eq!(status.workers.len(), 4);
        assert!(status.in_flight.is_empty());
        assert!(status.plans_answered >= 4);
    }
}

#[test]
fn a_killed_worker_is_restarted_and_the_request_still_answered() {
    let name = unique_name("kill");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().unwrap();
    // Large enough that the plan runs for a while on one denoiser.
    let cfg = Jm2dConfig {
        steps: 25,
        n_chains: 128,
        n_k: 32,
        chain_block: 8,
        ..Jm2dConfig::default()
    };
    let reference = in_process(5, 4, &cfg);
    for pool in ["denoiser", "evaluator"] {
        // A "busy" status can be followed by the worker finishing its (short) job before the
        // SIGKILL lands, and then nothing is in flight to re-dispatch: repeat the kill (each one
        // must still give the right plan and one restart) until one lands mid-job.
        let mut redispatched = false;
        for _attempt in 0..5 {
            let before = client.status(Duration::from_secs(5)).unwrap();
            let victim = before.workers.iter().find(|w| w.pool == pool).unwrap();
            let pid = victim.pid.unwrap();
            let t = client.submit(order(5, 4, &cfg), Some(deadline())).unwrap();
            // Kill the worker while it is running one of this request's jobs.
            let start = Instant::now();
            loop {
                let s = client.status(Duration::from_secs(5)).unwrap();
                let w = s.workers.iter().find(|w| w.pool == pool).unwrap();
                if w.state == "busy" {
                    break;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(20),
                    "{pool} never busy"
                );
            }
            let killed = Command::new("kill")
                .args(["-9", &pid.to_string()])
                .status()
                .unwrap();
            assert!(killed.success());
            let plan = client.wait(t).unwrap();
            assert_eq!(plan, reference, "after killing the {pool}");
            let start = Instant::now();
            let w = loop {
                let s = client.status(Duration::from_secs(5)).unwrap();
                let w = s.workers.into_iter().find(|w| w.pool == pool).unwrap();
                if w.restarts > victim.restarts && w.state == "idle" {
                    break w;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(20),
                    "{pool} not restarted: {w:?}"
                );
                std::thread::sleep(Duration::from_millis(20));
            };
            assert_eq!(w.restarts, victim.restarts + 1, "{pool} restarted once");
            assert_ne!(w.pid, Some(pid));
            assert!(!alive(pid));
            let s = client.status(Duration::from_secs(5)).unwrap();
            if s.jobs_redispatched > before.jobs_redispatched {
                redispatched = true;
                break;
            }
        }
        assert!(redispatched, "the killed {pool}'s job was re-dispatched");
    }
    // And the service keeps answering.
    let again = client.plan(order(5, 4, &cfg), deadline()).unwrap();
    assert_eq!(again, reference);
}

fn rejected(r: Result<Plan, ClientError>) -> String {
    match r {
        Err(ClientError::Rejected { reason }) => reason,
        other => panic!("expected a rejection, got {other:?}"),
    }
}

#[test]
fn bad_requests_are_rejected_with_a_reason_naming_the_field() {
    let name = unique_name("reject");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().unwrap();
    let good = small_config(4);

    let zero = Jm2dConfig {
        n_chains: 0,
        ..good.clone()
    };
    let r = rejected(client.plan(order(1, 1, &zero), deadline()));
    assert!(r.contains("n_chains"), "{r}");

    let mut o = order(1, 1, &good);
    o.request.cond = vec![1.0];
    let r = rejected(client.plan(o, deadline()));
    assert!(r.contains("cond"), "{r}");

    let mut o = order(1, 1, &good);
    o.k_dim = 3;
    let r = rejected(client.plan(o, deadline()));
    assert!(r.contains("k_dim"), "{r}");

    let r = rejected(client.plan(order(1, 100_000, &good), deadline()));
    assert!(r.contains("particles"), "{r}");

    let mut o = order(1, 1, &good);
    o.context = vec![1, 2, 3];
    let r = rejected(client.plan(o, deadline()));
    assert!(r.contains("context"), "{r}");

    let big_block = Jm2dConfig {
        chain_block: 1 << 20,
        ..good.clone()
    };
    let r = rejected(client.plan(order(1, 1, &big_block), deadline()));
    assert!(r.contains("chain_block"), "{r}");

    // A deadline already passed is reported as such, not as a plan.
    let past = Instant::now();
    match client.plan(order(1, 1, &good), past) {
        Err(ClientError::DeadlinePassed) => {}
        other => panic!("expected DeadlinePassed, got {other:?}"),
    }
    // The service is still fine afterwards.
    let plan = client.plan(order(1, 1, &good), deadline()).unwrap();
    assert_eq!(plan, in_process(1, 1, &good));
}

#[test]
fn a_deadline_passing_mid_plan_is_reported_and_the_service_carries_on() {
    let name = unique_name("deadline");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().unwrap();
    let slow = slow_config();
    let t0 = Instant::now();
    match client.plan(
        order(9, 8, &slow),
        Instant::now() + Duration::from_millis(30),
    ) {
        Err(ClientError::DeadlinePassed) => {}
        other => panic!("expected DeadlinePassed, got {other:?}"),
    }
    assert!(
        t0.elapsed() < Duration::from_secs(2),
        "gave up late: {:?}",
        t0.elapsed()
    );
    // The abandoned request stops at its next step; then the service is idle and answers again.
    let start = Instant::now();
    while !client
        .status(Duration::from_secs(5))
        .unwrap()
        .in_flight
        .is_empty()
    {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "abandoned request never ended"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let good = small_config(4);
    let plan = client
        .plan(
            PlanOrder::new(
                PlanRequest {
                    seed: 1,
                    particles: 1,
                    cond: vec![],
                },
                2,
                test_context().encode(),
            )
            .with_config(good.clone()),
            deadline(),
        )
        .unwrap();
    assert_eq!(plan, in_process(1, 1, &good));
}

#[test]
fn no_service_is_a_typed_error() {
    match Client::connect(&unique_name("nobody-home")) {
        Err(ClientError::NoService { name }) => assert!(name.contains("nobody-home")),
        other => panic!("expected NoService, got {other:?}"),
    }
}

#[test]
fn sigterm_stops_workers_and_leaves_no_shared_memory() {
    let name = unique_name("sigterm");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 2, 1));
    let mut client = service.connect().unwrap();
    let cfg = small_config(4);
    client.plan(order(2, 1, &cfg), deadline()).unwrap();
    let status = client.status(Duration::from_secs(5)).unwrap();
    let pids: Vec<u32> = status.workers.iter().filter_map(|w| w.pid).collect();
    assert_eq!(pids.len(), 3);
    assert!(!services_of(&name).is_empty());
    drop(client);
    let pid = service.pid().unwrap();
    let term = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let exit = service.shutdown(Duration::from_secs(10)).unwrap();
    assert!(exit.success(), "service exit status {exit}");
    for p in pids {
        assert!(!alive(p), "worker {p} still alive");
    }
    assert_eq!(services_of(&name), Vec::<String>::new());
    assert!(matches!(
        Client::connect(&name),
        Err(ClientError::NoService { .. })
    ));
}

#[test]
fn sigterm_during_a_plan_answers_it_and_stops_promptly() {
    // The plan runs on the dispatcher thread itself (the first request in flight), which keeps
    // polling while its jobs are out: the signal must still stop it at the next job boundary.
    let name = unique_name("sigterm-busy");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut client = service.connect().unwrap();
    let slow = slow_config();
    let ticket = client
        .submit(order(9, 64, &slow), Some(deadline()))
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let busy = client.status(Duration::from_secs(5)).unwrap();
    assert_eq!(busy.in_flight.len(), 1, "the slow plan should still run");
    let pid = service.pid().unwrap();
    let t0 = Instant::now();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
    match client.wait(ticket) {
        Err(ClientError::Failed { reason }) if reason.contains("shutting down") => {}
        Err(ClientError::ServiceGone) => {}
        other => panic!("expected a shutting-down answer, got {other:?}"),
    }
    let exit = service.shutdown(Duration::from_secs(10)).unwrap();
    assert!(exit.success(), "service exit status {exit}");
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "stopped late: {:?}",
        t0.elapsed()
    );
    // The client's ports keep the services it uses alive until it goes.
    drop(client);
    assert_eq!(services_of(&name), Vec::<String>::new(), "left behind");
}

#[test]
fn shutdown_request_on_drop_leaves_no_shared_memory() {
    let name = unique_name("drop");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    assert!(!services_of(&name).is_empty());
    drop(service);
    assert_eq!(services_of(&name), Vec::<String>::new());
}

#[test]
fn a_crashed_service_is_cleaned_up_and_its_name_can_be_reused() {
    let name = unique_name("crash");
    let cfg = test_config(&name, EVALUATOR, 1, 1);
    let first = start(SERVICE, &cfg);
    let mut client = first.connect().unwrap();
    let pids: Vec<u32> = client
        .status(Duration::from_secs(5))
        .unwrap()
        .workers
        .iter()
        .filter_map(|w| w.pid)
        .collect();
    drop(client);
    let pid = first.pid().unwrap();
    // SIGKILL: no clean-up code runs in the sampler.
    let killed = Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    // Orphaned workers notice that their supervisor is gone and exit by themselves.
    let start_t = Instant::now();
    while pids.iter().any(|p| alive(*p)) {
        assert!(
            start_t.elapsed() < Duration::from_secs(10),
            "orphaned workers still alive"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(first);
    // A new service of the same name starts (dead nodes and their services are removed) and works.
    let second = start(SERVICE, &cfg);
    let mut client = second.connect().unwrap();
    let good = small_config(4);
    let plan = client.plan(order(4, 1, &good), deadline()).unwrap();
    assert_eq!(plan, in_process(4, 1, &good));
    drop(client);
    drop(second);
    assert_eq!(services_of(&name), Vec::<String>::new());
}

#[test]
fn the_status_reports_where_the_plans_time_went() {
    let name = unique_name("stages");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 2, 1));
    let mut client = service.connect().unwrap();
    let before = client.status(Duration::from_secs(5)).unwrap().stages;
    assert_eq!(before.plans, 0);
    let cfg = small_config(8);
    for seed in 0..3u64 {
        client.plan(order(seed, 2, &cfg), deadline()).unwrap();
    }
    let s = client.status(Duration::from_secs(5)).unwrap().stages;
    assert_eq!(s.plans, 3, "{s:?}");
    assert!(
        s.denoise_us > 0 && s.evaluate_us > 0 && s.total_us > 0,
        "{s:?}"
    );
    // The workers report their own time on the jobs: some, and CPU time within wall time
    // (1 ms per plan for the two clocks' granularity).
    assert!(s.denoise_busy_us > 0 && s.evaluate_busy_us > 0, "{s:?}");
    assert!(s.denoise_cpu_us <= s.denoise_busy_us + 3_000, "{s:?}");
    assert!(s.evaluate_cpu_us <= s.evaluate_busy_us + 3_000, "{s:?}");
    // The five stages partition the sampling time (µs rounding per stage and plan aside).
    let sum = s.queue_wait_us + s.denoise_us + s.evaluate_us + s.reduce_us + s.ipc_wait_us;
    assert!(
        sum.abs_diff(s.total_us) <= 5 * 3 * 5 + 5,
        "stages {sum} µs vs total {} µs: {s:?}",
        s.total_us
    );
}

#[test]
fn the_ipc_sweep_measures_every_payload_size_through_an_echo_worker() {
    let sizes = [64usize, 4 << 20];
    // With the default poll window and with blocking waits only: both paths must deliver.
    for spin in [SpinPoll::default(), SpinPoll::from_micros(0)] {
        let exe = std::path::Path::new(SERVICE);
        let rows = jm2d_service::ipc_bench::sweep(exe, &sizes, 30, spin).unwrap();
        assert_eq!(rows.len(), 2);
        for (r, bytes) in rows.iter().zip(sizes) {
            assert_eq!(r.payload_bytes, bytes);
            assert_eq!(r.round_trips, 30);
            assert!(r.p50_us > 0.0 && r.p99_us >= r.p50_us, "{r:?}");
        }
        // Writing 4 MiB costs more than writing 64 B (the fill is measured apart from the trip).
        assert!(rows[1].fill_p50_us > rows[0].fill_p50_us, "{rows:?}");
    }
}

#[test]
fn status_into_a_closed_pipe_exits_cleanly() {
    let name = unique_name("status-pipe");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    // The reading end is closed before the command writes (like `status | head -0`).
    let mut child = Command::new(SERVICE)
        .args(["status", "--name", &name])
        .env("JM2D_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && !stderr.contains("panicked"),
        "{}: {stderr}",
        out.status
    );
    drop(service);
}

#[test]
fn a_second_service_of_the_same_name_is_refused_by_name() {
    let name = unique_name("twice");
    let cfg = test_config(&name, EVALUATOR, 1, 1);
    let service = start(SERVICE, &cfg);
    let mut child = Command::new(SERVICE)
        .args(["serve", "--config", "-"])
        .env("JM2D_LOG", "error")
        .stdin(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(cfg.to_toml().unwrap().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(&format!("a service named `{name}` is already running")),
        "{stderr}"
    );
    // The first one still answers.
    let mut client = service.connect().unwrap();
    let cfg = small_config(4);
    assert_eq!(
        client.plan(order(2, 1, &cfg), deadline()).unwrap(),
        in_process(2, 1, &cfg)
    );
}

#[test]
fn the_bench_compares_both_paths_in_alternation_and_reports_every_field() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/maze.safetensors");
    let out = Command::new(SERVICE)
        .args(["bench", "--json", "--only", "small", "--plans", "3"])
        .args(["--ipc-rounds", "5", "--model", model])
        .env("JM2D_LOG", "error")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1, "{v}");
    let r = &rows[0];
    assert_eq!(r["setting"], "small");
    // 3 measured + 3 warm-up plans through both paths, all bitwise identical.
    assert_eq!(
        (r["compared"].as_u64(), r["identical"].as_u64()),
        (Some(6), Some(6))
    );
    let threads = r["inproc_best_threads"].as_u64().unwrap();
    assert!(threads >= 1 && r["inproc"].as_array().unwrap().len() as u64 >= threads);
    let ratio = r["ratio_p50"].as_f64().unwrap();
    let share = r["gemm_share"].as_f64().unwrap();
    assert!(ratio > 0.0 && share > 0.0 && share < 5.0, "{r}");
    assert!(r["stages"]["total_ms"].as_f64().unwrap() > 0.0, "{r}");
    let ipc = v["ipc"].as_array().unwrap();
    assert_eq!(ipc.len(), 6, "{v}");
    assert!(ipc.iter().all(|row| row["p50_us"].as_f64().unwrap() > 0.0));
    assert_eq!(v["poll_spin_us"].as_u64(), Some(2000));
}
