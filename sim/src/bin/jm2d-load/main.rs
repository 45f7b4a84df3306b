//! `jm2d-load`: a load-test harness for co-located controllers. C controller *processes* each
//! request PointMaze plans open-loop at R Hz on a fixed schedule for D seconds (latency measured
//! from the scheduled send time, so a slow reply cannot hide the requests queued behind it:
//! coordinated omission corrected, as wrk2 does), with the real maze context (the RTD/RAIL safety
//! filter at a start state) and per-request deadlines. It reports hdrhistogram percentiles,
//! achieved throughput, deadline misses, errors by kind, and lost or duplicated replies; it
//! re-plans a sample of the replies in-process and compares them bitwise; it writes a table (or
//! `--json`) and PNG plots. `--kill-worker-every S` SIGKILLs a random worker while the load runs.
//!
//! Without `--connect NAME` it starts its own service (the shipped maze planner on the default
//! denoiser pool, `jm2d-sim evaluator` as the maze evaluator pool) and stops it at the end.
//! Loopback only (iceoryx2 shared memory), bounded in time by `--seconds`.
//!
//! It is a binary of the sim package, not of the client crate: the maze workload's context type
//! and evaluator (`SimContext`, `jm2d-sim evaluator`) live here, and the sim depends on the client.

mod controller;
mod plots;
mod report;
mod workload;

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::Parser;
use jm2d_client::{PoolConfig, ServiceConfig, ServiceProcess, locate_binary};
use tracing_subscriber::EnvFilter;

use controller::{Line, Outcome};
use workload::Workload;

/// Load test: C controller processes requesting PointMaze plans open-loop at R Hz each.
#[derive(Debug, Clone, Parser)]
#[command(name = "jm2d-load", version, about, long_about = None)]
pub struct Cli {
    /// Controller processes C.
    #[arg(long, default_value_t = 4)]
    pub controllers: usize,
    /// Plan requests per second of each controller, R (fixed schedule, open loop).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Duration of the load D, in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Deadline of every request, from its scheduled send time, in ms (the service gives up
    /// after it; a reply later than it counts as a deadline miss).
    #[arg(long, default_value_t = 500)]
    pub deadline_ms: u64,
    /// A request with no reply this long after its deadline counts as lost, in ms.
    #[arg(long, default_value_t = 5000)]
    pub lost_after_ms: u64,
    /// Use the running service with this instance name instead of starting one.
    #[arg(long)]
    pub connect: Option<String>,
    /// Planner model (default: the shipped models/maze.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Maze layout: a shipped name (umaze, medium, large) or a scenario file.
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Wall padding w of the safety filter.
    #[arg(long, default_value_t = 0.1)]
    pub padding: f64,
    /// Outer diffusion steps I (the paper's PointMaze setting: 10).
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Clean plan candidates per step N (paper PointMaze: 16).
    #[arg(long, default_value_t = 16)]
    pub n: usize,
    /// Model-based candidates per step N_K (paper PointMaze: 128).
    #[arg(long, default_value_t = 128)]
    pub nk: usize,
    /// Seed of the workload (start states and every plan's seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Re-plan in-process every K-th answered request of each controller and compare bitwise
    /// (0: none).
    #[arg(long, default_value_t = 10)]
    pub replan_every: usize,
    /// SIGKILL a random worker of the service every S seconds while the load runs.
    #[arg(long)]
    pub kill_worker_every: Option<f64>,
    /// SIGKILL a random controller process every S seconds while the load runs, and restart it
    /// (it resumes with the requests scheduled from 1 s after the kill on; those in flight at the
    /// kill and those scheduled in between count as abandoned, not lost).
    #[arg(long)]
    pub kill_client_every: Option<f64>,
    /// Denoiser workers of the service started here (default: one per core).
    #[arg(long)]
    pub denoisers: Option<usize>,
    /// Evaluator workers of the service started here (default: one per two cores).
    #[arg(long)]
    pub evaluators: Option<usize>,
    /// Print the report as JSON on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Directory of the PNG plots.
    #[arg(long, default_value = "out/load")]
    pub out_dir: PathBuf,
    /// (internal) Run as controller process number I.
    #[arg(long, hide = true)]
    pub controller_index: Option<usize>,
    /// (internal) Unix time of the schedule's start, in ms.
    #[arg(long, hide = true)]
    pub start_unix_ms: Option<u64>,
    /// (internal) First request of a restarted controller.
    #[arg(long, hide = true, default_value_t = 0)]
    pub resume_at: usize,
}

fn init_tracing() {
    let filter = EnvFilter::try_from_env("JM2D_LOG")
        .unwrap_or_else(|_| EnvFilter::new("warn,iceoryx2_bb_loggers=error"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

pub fn unix_ms_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_millis() as u64
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing();
    anyhow::ensure!(cli.controllers >= 1, "`--controllers` must be at least 1");
    anyhow::ensure!(
        cli.rate_hz > 0.0 && cli.rate_hz.is_finite(),
        "`--rate-hz` must be positive"
    );
    anyhow::ensure!(
        cli.seconds > 0.0 && cli.seconds <= 3600.0,
        "`--seconds` must be in (0, 3600]"
    );
    if let Some(s) = cli.kill_worker_every {
        anyhow::ensure!(s >= 0.5, "`--kill-worker-every` must be at least 0.5 s");
    }
    if let Some(s) = cli.kill_client_every {
        anyhow::ensure!(s >= 1.0, "`--kill-client-every` must be at least 1 s");
    }
    let model = match &cli.model {
        Some(p) => p.clone(),
        None => jm2d_network::models::default_path("maze")
            .context("the shipped models/maze.safetensors was not found; pass --model")?,
    };
    let workload = Workload::new(&cli, &model)?;
    if let Some(index) = cli.controller_index {
        let name = cli
            .connect
            .clone()
            .context("a controller process needs --connect")?;
        let start = cli
            .start_unix_ms
            .context("a controller process needs --start-unix-ms")?;
        return controller::run(&cli, &workload, &name, index, start, cli.resume_at);
    }
    run_parent(&cli, &workload, &model)
}

/// One controller process and the thread collecting its stdout.
struct Running {
    child: std::process::Child,
    reader: std::thread::JoinHandle<Vec<String>>,
    /// Its first request.
    resume_at: usize,
}

fn spawn_controller(
    cli: &Cli,
    model: &std::path::Path,
    name: &str,
    c: usize,
    start_ms: u64,
    resume_at: usize,
) -> anyhow::Result<Running> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(&exe);
    cmd.args(controller_args(cli, model, name, c, start_ms))
        .arg("--resume-at")
        .arg(resume_at.to_string())
        .env(
            jm2d_client::ipc::domain::ROOT_ENV,
            &jm2d_client::ipc::domain().root,
        )
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    // Controllers are disposable: SIGKILL when this process dies (even by SIGKILL), so an
    // interrupted run leaves no controller sending into a dead service.
    jm2d_client::die_with_parent(&mut cmd, libc::SIGKILL);
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting controller {c}"))?;
    let out = child.stdout.take().context("controller stdout")?;
    let reader = std::thread::spawn(move || -> Vec<String> {
        BufReader::new(out).lines().map_while(Result::ok).collect()
    });
    Ok(Running {
        child,
        reader,
        resume_at,
    })
}

fn run_parent(cli: &Cli, workload: &Workload, model: &std::path::Path) -> anyhow::Result<()> {
    // SIGINT/SIGTERM end the run early but cleanly: controllers killed, the service stopped,
    // the private IPC root removed (the service and controllers also die with this process
    // if it is SIGKILLed: parent-death signals).
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    // A service of our own runs in a private iceoryx2 domain, so that what it leaves behind
    // can be checked at the end.
    let own_root = match &cli.connect {
        Some(_) => None,
        None => {
            let root = std::env::temp_dir().join(format!("jm2d-load-{}", std::process::id()));
            jm2d_client::ipc::init_domain(&root)?;
            Some(root)
        }
    };
    let (service, name) = match &cli.connect {
        Some(n) => (None, n.clone()),
        None => {
            let s = start_service(cli, workload, model)?;
            let n = s.name().to_string();
            (Some(s), n)
        }
    };
    let service_pid = service.as_ref().and_then(|s| s.pid());
    // Every controller starts on the same clock; give them time to connect.
    let start_ms = unix_ms_now() + 1500;
    let start = Instant::now() + Duration::from_millis(1500);
    let until = start + Duration::from_secs_f64(cli.seconds);
    let mut running: Vec<Option<Running>> = Vec::with_capacity(cli.controllers);
    for c in 0..cli.controllers {
        running.push(Some(spawn_controller(cli, model, &name, c, start_ms, 0)?));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let killer = cli.kill_worker_every.map(|every| {
        let (name, stop, seed) = (name.clone(), stop.clone(), cli.seed);
        std::thread::spawn(move || report::kill_loop(&name, every, start, until, seed, &stop))
    });
    // Records per controller index, over all its incarnations, and the request ranges of the
    // incarnations that were killed.
    let mut lines: Vec<Vec<Line>> = vec![Vec::new(); cli.controllers];
    let mut killed: Vec<report::ClientKill> = Vec::new();
    let mut controller_failures = 0u64;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(cli.seed ^ 0xc11e);
    let period = 1.0 / cli.rate_hz;
    let mut next_kill = cli
        .kill_client_every
        .map(|e| start + Duration::from_secs_f64(e));
    let collect = |r: Running, was_killed: bool| -> anyhow::Result<Vec<Line>> {
        let raw = r
            .reader
            .join()
            .map_err(|_| anyhow::anyhow!("controller reader panicked"))?;
        let mut out = Vec::with_capacity(raw.len());
        for l in &raw {
            match serde_json::from_str::<Line>(l) {
                Ok(x) => out.push(x),
                // A SIGKILL may cut the line being written.
                Err(_) if was_killed => {}
                Err(e) => anyhow::bail!("controller output `{l}`: {e}"),
            }
        }
        Ok(out)
    };
    loop {
        if interrupted.load(Ordering::Relaxed) {
            for slot in running.iter_mut() {
                if let Some(mut r) = slot.take() {
                    let _ = r.child.kill();
                    let _ = r.child.wait();
                }
            }
            stop.store(true, Ordering::Relaxed);
            if let Some(h) = killer {
                let _ = h.join();
            }
            drop(service);
            if let Some(root) = &own_root {
                let l = report::leak_check(root, &name, service_pid, &[]);
                eprintln!(
                    "interrupted: controllers killed, service stopped ({} processes, {} shm objects left)",
                    l.processes.len(),
                    l.shm_files.len()
                );
            }
            anyhow::bail!("interrupted by a signal before the schedule ended; no report");
        }
        let now = Instant::now();
        if let (Some(at), Some(every)) = (next_kill, cli.kill_client_every)
            && now >= at
        {
            next_kill = Some(at + Duration::from_secs_f64(every));
            let c = rand::Rng::random_range(&mut rng, 0..cli.controllers);
            // Kill only while the schedule has at least 2 s left (the restart has work to do).
            if now + Duration::from_secs(2) < until
                && let Some(mut r) = running[c].take()
            {
                let pid = r.child.id();
                r.child
                    .kill()
                    .with_context(|| format!("SIGKILL controller {c}"))?;
                r.child.wait()?;
                let first = r.resume_at;
                lines[c].extend(collect(r, true)?);
                // The restart resumes with the requests scheduled from 1 s after the kill on.
                let phase = period * c as f64 / cli.controllers as f64;
                let t = (now + Duration::from_secs(1)).saturating_duration_since(start);
                let resume = ((t.as_secs_f64() - phase) / period).ceil().max(0.0) as usize;
                let resume = resume.max(first);
                killed.push(report::ClientKill {
                    at_s: now.saturating_duration_since(start).as_secs_f64(),
                    controller: c,
                    pid,
                    requests: first..resume,
                });
                running[c] = Some(spawn_controller(cli, model, &name, c, start_ms, resume)?);
            }
            continue;
        }
        let mut all_done = true;
        for (c, slot) in running.iter_mut().enumerate() {
            let Some(r) = slot else { continue };
            match r.child.try_wait()? {
                Some(status) => {
                    // A failed controller is reported (its requests without a record count as
                    // lost), not fatal to the run.
                    if !status.success() {
                        eprintln!("controller {c} failed: {status}");
                        controller_failures += 1;
                    }
                    if let Some(r) = slot.take() {
                        lines[c].extend(collect(r, !status.success())?);
                    }
                }
                None => all_done = false,
            }
        }
        if all_done {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    stop.store(true, Ordering::Relaxed);
    let kills = match killer {
        Some(h) => Some(
            h.join()
                .map_err(|_| anyhow::anyhow!("kill thread panicked"))??,
        ),
        None => None,
    };
    let worker_pids: Vec<u32> = kills
        .iter()
        .flat_map(|k| k.kills.iter().map(|x| x.pid))
        .collect();
    // What the service counted: cancelled requests are the killed controllers' in-flight ones.
    let service_counts = jm2d_client::Client::connect(&name)
        .and_then(|mut c| c.status(Duration::from_secs(5)))
        .map(|s| (s.plans_answered, s.requests_cancelled, s.jobs_redispatched))
        .ok();
    drop(service);
    let leaks = own_root
        .as_deref()
        .map(|root| report::leak_check(root, &name, service_pid, &worker_pids));
    let mut rep = report::aggregate(cli, start_ms, &lines, kills.as_ref(), &killed)?;
    rep.leaks = leaks;
    rep.service_counts = service_counts;
    rep.controller_failures = controller_failures;
    rep.mismatched = replan_sample(cli, workload, &lines, &mut rep)?;
    std::fs::create_dir_all(&cli.out_dir)
        .with_context(|| format!("creating {}", cli.out_dir.display()))?;
    let over_time = cli.out_dir.join("latency_over_time.png");
    let dist = cli.out_dir.join("latency_percentiles.png");
    plots::latency_over_time(&over_time, &lines)?;
    plots::percentiles(&dist, &rep.histogram)?;
    rep.plots = vec![over_time.display().to_string(), dist.display().to_string()];
    if cli.json {
        println!("{}", serde_json::to_string_pretty(&rep.json())?);
    } else {
        rep.print_table();
    }
    Ok(())
}

/// The command line of controller `c`: the workload flags plus the internal ones.
fn controller_args(
    cli: &Cli,
    model: &std::path::Path,
    name: &str,
    c: usize,
    start_ms: u64,
) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "--controller-index".into(),
        c.to_string(),
        "--start-unix-ms".into(),
        start_ms.to_string(),
        "--connect".into(),
        name.into(),
        "--model".into(),
        model.display().to_string(),
    ];
    let kv = [
        ("--controllers", cli.controllers.to_string()),
        ("--rate-hz", cli.rate_hz.to_string()),
        ("--seconds", cli.seconds.to_string()),
        ("--deadline-ms", cli.deadline_ms.to_string()),
        ("--lost-after-ms", cli.lost_after_ms.to_string()),
        ("--maze", cli.maze.clone()),
        ("--padding", cli.padding.to_string()),
        ("--steps", cli.steps.to_string()),
        ("--n", cli.n.to_string()),
        ("--nk", cli.nk.to_string()),
        ("--seed", cli.seed.to_string()),
        ("--replan-every", cli.replan_every.to_string()),
    ];
    for (k, v) in kv {
        a.push(k.into());
        a.push(v);
    }
    a
}

fn start_service(
    cli: &Cli,
    workload: &Workload,
    model: &std::path::Path,
) -> anyhow::Result<ServiceProcess> {
    let service = locate_binary("jm2d-service").context(
        "cannot find the `jm2d-service` binary; build it with `cargo build --release --bins`",
    )?;
    let sim = locate_binary("jm2d-sim")
        .context("cannot find the `jm2d-sim` binary (the maze evaluator); build it with `cargo build --release --bins`")?;
    let defaults = ServiceConfig::default();
    let abs = |p: &std::path::Path| {
        std::fs::canonicalize(p)
            .unwrap_or_else(|_| p.to_path_buf())
            .display()
            .to_string()
    };
    let config = ServiceConfig {
        service_name: format!("load-{}", std::process::id()),
        max_clients: defaults.max_clients.max(cli.controllers + 4),
        sampler: workload.config.clone(),
        denoiser: PoolConfig {
            workers: cli.denoisers.unwrap_or(defaults.denoiser.workers),
            command: vec![
                abs(&service),
                "denoiser-worker".into(),
                "--model".into(),
                abs(model),
            ],
        },
        evaluator: PoolConfig {
            workers: cli.evaluators.unwrap_or(defaults.evaluator.workers),
            command: vec![abs(&sim), "evaluator".into()],
        },
        ..defaults
    };
    let log = std::env::var("JM2D_LOG").unwrap_or_else(|_| "error".into());
    // Called from the main thread (the parent-death signal follows the spawning thread).
    let s = ServiceProcess::spawn_tied_to_parent(
        &service,
        &config,
        Duration::from_secs(60),
        &[("JM2D_LOG", &log)],
    )?;
    eprintln!(
        "service `{}` up: {} denoiser(s), {} evaluator(s)",
        s.name(),
        config.denoiser.workers,
        config.evaluator.workers
    );
    Ok(s)
}

/// Re-plans every sampled reply in-process and counts those not bitwise identical.
fn replan_sample(
    cli: &Cli,
    workload: &Workload,
    lines: &[Vec<Line>],
    rep: &mut report::Report,
) -> anyhow::Result<u64> {
    if cli.replan_every == 0 {
        return Ok(0);
    }
    let mut mismatched = 0;
    for (c, ls) in lines.iter().enumerate() {
        // The 1st, (K+1)-th, (2K+1)-th … answered request of each controller.
        let mut skip = 0usize;
        for l in ls {
            let (Outcome::Plan, Some(hash)) = (l.outcome, l.hash) else {
                continue;
            };
            if skip > 0 {
                skip -= 1;
                continue;
            }
            skip = cli.replan_every - 1;
            let again = workload.plan_in_process(c, l.k)?;
            rep.replanned += 1;
            if controller::plan_hash(&again)? != hash {
                mismatched += 1;
                eprintln!(
                    "controller {c} request {}: the service's plan differs from in-process",
                    l.k
                );
            }
        }
    }
    Ok(mismatched)
}
