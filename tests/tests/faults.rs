//! Fault tests: controllers SIGKILLed mid-request, workers that never start. They start the real
//! service binary, the tests' evaluator and the tests' client binary (the process that is killed).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use jm2d_client::{Client, PlanOrder};
use jm2d_client::{ClientError, ServiceConfig, ServiceProcess, SpawnError, StatusReport};
use jm2d_shared::{Jm2dConfig, Plan, PlanRequest};
use jm2d_tests::{alive, heavy_order, services_of, start, test_config, test_context, unique_name};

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
    jm2d_tests::in_process_plan(seed, 2, cfg)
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

/// The service binary on `cfg`, started without waiting for its workers ([`ServiceProcess`]
/// waits for them, and gives up on a failed pool), and a client connected to it.
struct RawService {
    child: Child,
    config: PathBuf,
}

impl RawService {
    fn start(cfg: &ServiceConfig) -> (Self, Client) {
        let config = std::env::temp_dir().join(format!("jm2d-test-{}.toml", cfg.service_name));
        std::fs::write(&config, cfg.to_toml().expect("config toml")).expect("write config");
        let child = Command::new(SERVICE)
            .args(["serve", "--config"])
            .arg(&config)
            .env("JM2D_LOG", "warn,iceoryx2_bb_loggers=error")
            .stdin(Stdio::null())
            // A leaked worker process must not hold the test's own stdout open.
            .stdout(Stdio::null())
            .spawn()
            .expect("start the service");
        let me = Self { child, config };
        let t0 = Instant::now();
        let client = loop {
            match Client::connect(&cfg.service_name) {
                Ok(c) => break c,
                Err(e) => assert!(t0.elapsed() < Duration::from_secs(20), "connect: {e}"),
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        (me, client)
    }

    fn stop(mut self, mut client: Client) {
        client
            .request_shutdown(Duration::from_secs(5))
            .expect("shutdown request");
        drop(client);
        let t0 = Instant::now();
        while !matches!(self.child.try_wait(), Ok(Some(_))) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "service did not exit"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for RawService {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.config);
    }
}

#[test]
fn a_worker_that_never_starts_fails_requests_fast_naming_its_command_and_stderr() {
    let name = unique_name("never-starts");
    let mut cfg = test_config(&name, EVALUATOR, 1, 1);
    cfg.denoiser.command = vec![
        "sh".into(),
        "-c".into(),
        "echo 'no such model: /nonexistent.safetensors' >&2; exit 3".into(),
    ];
    cfg.max_start_failures = 3;
    let t0 = Instant::now();
    let (service, mut client) = RawService::start(&cfg);
    let sc = small_config();
    let expect_failed = |r: Result<Plan, ClientError>| match r {
        Err(ClientError::Failed { reason }) => {
            assert!(
                reason.contains("no such model: /nonexistent.safetensors")
                    && reason.contains("sh -c")
                    && reason.contains("denoiser"),
                "{reason}"
            );
        }
        other => panic!("expected a failed plan, got {other:?}"),
    };
    // Waits for the give-up (3 starts with 100 + 200 ms backoff), not for the deadline.
    expect_failed(client.plan(order(1, &sc), Instant::now() + Duration::from_secs(20)));
    assert!(
        t0.elapsed() < Duration::from_secs(8),
        "failed after {:?}",
        t0.elapsed()
    );
    // From then on at once.
    let t1 = Instant::now();
    expect_failed(client.plan(order(2, &sc), Instant::now() + Duration::from_secs(20)));
    assert!(t1.elapsed() < Duration::from_secs(1), "{:?}", t1.elapsed());
    let s = client.status(Duration::from_secs(5)).expect("status");
    assert_eq!(s.failures.len(), 1, "{:?}", s.failures);
    let den = s
        .workers
        .iter()
        .find(|w| w.pool == "denoiser")
        .expect("denoiser");
    assert_eq!(den.state, "failed");
    assert_eq!(den.restarts, 3, "no restarts after the give-up");
    service.stop(client);

    // Starting it from a controller reports the failure instead of a start-up timeout.
    let t2 = Instant::now();
    let cfg = ServiceConfig {
        service_name: unique_name("never-starts-spawn"),
        ..cfg
    };
    match ServiceProcess::spawn(std::path::Path::new(SERVICE), &cfg, Duration::from_secs(20)) {
        Err(SpawnError::WorkerFailed(m)) => assert!(m.contains("no such model"), "{m}"),
        other => panic!("expected WorkerFailed, got {other:?}"),
    }
    assert!(t2.elapsed() < Duration::from_secs(8), "{:?}", t2.elapsed());
}

/// Processes alive now whose command line contains `marker`.
fn processes_with(marker: &str) -> Vec<String> {
    let mut found = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return found;
    };
    for e in dir.flatten() {
        let p = e.path();
        let Ok(cmd) = std::fs::read(p.join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        let zombie = std::fs::read_to_string(p.join("stat")).is_ok_and(|s| s.contains(") Z "));
        if cmd.contains(marker) && !zombie {
            found.push(format!("{}: {cmd}", p.display()));
        }
    }
    found
}

#[test]
fn a_start_timeout_kills_the_workers_whole_process_group() {
    let name = unique_name("start-timeout");
    // A fraction no other process uses; `; :` keeps the shell as the sleep's parent (dash would
    // exec a lone command).
    let marker = format!("1000.{}", std::process::id());
    let mut cfg = test_config(&name, EVALUATOR, 1, 1);
    cfg.evaluator.command = vec!["sh".into(), "-c".into(), format!("sleep {marker}; :")];
    cfg.worker_start_timeout_ms = 300;
    cfg.max_start_failures = 2;
    let (service, mut client) = RawService::start(&cfg);
    let t0 = Instant::now();
    loop {
        let s = client.status(Duration::from_secs(5)).expect("status");
        if !s.failures.is_empty() {
            assert!(s.failures[0].contains("evaluator"), "{:?}", s.failures);
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "never gave up");
        std::thread::sleep(Duration::from_millis(50));
    }
    // Both timed-out starts were killed with their group: no sleep is left, even before the
    // service stops.
    assert_eq!(processes_with(&marker), Vec::<String>::new());
    service.stop(client);
    assert_eq!(processes_with(&marker), Vec::<String>::new());
}

#[test]
fn a_service_tied_to_its_parent_exits_with_it_and_leaves_nothing() {
    let name = unique_name("tied");
    let mut parent = Command::new(CLIENT)
        .args(["--spawn-service", &name, SERVICE, EVALUATOR])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the parent");
    let mut line = String::new();
    BufReader::new(parent.stdout.take().expect("piped stdout"))
        .read_line(&mut line)
        .expect("read the parent");
    assert_eq!(line.trim(), "ready");
    let mut client = Client::connect(&name).expect("connect");
    let s = client.status(Duration::from_secs(5)).expect("status");
    drop(client);
    let mut pids: Vec<u32> = s.workers.iter().filter_map(|w| w.pid).collect();
    pids.push(s.pid);
    assert_eq!(pids.len(), 3);
    // SIGKILL: no Drop of the parent's ServiceProcess runs.
    sigkill(parent);
    let t0 = Instant::now();
    while pids.iter().any(|p| alive(*p)) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "still alive 10 s after the parent died: {:?}",
            pids.iter().filter(|p| alive(**p)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(services_of(&name), Vec::<String>::new());
    let prefix = format!("jm2d-service-{name}");
    let left: Vec<_> = std::fs::read_dir(std::env::temp_dir())
        .expect("temp dir")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn a_client_stopped_and_continued_while_it_waits_still_gets_its_plans() {
    // Linux ends a socket wait that has a receive timeout with EINTR after SIGSTOP + SIGCONT,
    // even without a signal handler (signal(7)); the client took that for a failure ("wait for
    // plan-done: InterruptSignal": a 600 s soak lost a controller to it).
    let name = unique_name("stop-cont");
    let service = start(SERVICE, &test_config(&name, EVALUATOR, 1, 1));
    let mut child = Command::new(CLIENT)
        .args([&name, "3", "500", "4", "strict"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the test client");
    let mut out = BufReader::new(child.stdout.take().expect("piped stdout"));
    let mut line = String::new();
    out.read_line(&mut line).expect("read the test client");
    assert_eq!(line.trim(), "submitted");
    let pid = child.id().to_string();
    for _ in 0..10 {
        std::thread::sleep(Duration::from_millis(30));
        let _ = Command::new("kill").args(["-STOP", &pid]).status();
        std::thread::sleep(Duration::from_millis(10));
        let _ = Command::new("kill").args(["-CONT", &pid]).status();
    }
    let t0 = Instant::now();
    let status = loop {
        if let Ok(Some(s)) = child.try_wait() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("the stopped and continued client did not finish in 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut rest = String::new();
    let _ = std::io::Read::read_to_string(&mut out, &mut rest);
    assert!(status.success(), "the client failed: {status}");
    assert_eq!(rest.trim(), "done");
    drop(service);
}
