//! `jm2d-service bench`: plan latency in-process (`Jm2dSampler<InProcessBackend>` on rayon pools
//! of 1 … T threads, the best one reported) against through the service (default pools: one
//! denoiser per core, one evaluator per two cores, unless `--denoisers`/`--evaluators` say
//! otherwise), measured side by side in one run on the same requests — alternating plan by plan, so
//! that noise from the host hits both paths alike —, plans compared bitwise.
//! The potential is the built-in demo potential; the model an exact GMM denoiser over R^x_dim or
//! `--model` (e.g. the shipped maze planner).
//!
//! Each row also carries the in-process plan's share of the same-run GEMM throughput
//! (`gemm_share`: planner rows × FLOPs per row / plan time, over the rate of a 128 × 256 × 256
//! f32 GEMM — the maze MLP's hidden-layer shape at batch 128 — run on the same number of threads
//! in 15 ms bursts between the measured plans), the service's stage breakdown of a plan, and the report an IPC sweep (one
//! job round trip per payload size, [`crate::ipc_bench`]).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use hdrhistogram::Histogram;
use jm2d_client::proto::StageTotals;
use jm2d_client::{PlanOrder, ServiceConfig, ServiceProcess, encode_context};
use jm2d_network::gemm::{gemm, rm, rm_mut};
use jm2d_shared::denoiser::Metered;
use jm2d_shared::gmm::Component;
use jm2d_shared::schedule::ScheduleKind;
use jm2d_shared::{Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest};
use serde::Serialize;

use crate::demo::{DEMO_CONTEXT_VERSION, DemoContext, DemoPotential};
use crate::ipc_bench::{IpcRow, SWEEP_BYTES, sweep};
use crate::model::{GmmModelFile, load_denoiser};

/// Options of `jm2d-service bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Print the result as JSON (`{"rows": [...], "ipc": [...]}`) on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Plans measured per setting in the alternating phase (best in-process thread count vs the
    /// service, after 3 warm-up plans); every thread count's calibration block runs a third of
    /// them (at least 3).
    #[arg(long, default_value_t = 30)]
    pub plans: usize,
    /// Denoiser worker processes D (default: one per core).
    #[arg(long)]
    pub denoisers: Option<usize>,
    /// Evaluator worker processes E (default: one per two cores, at least one).
    #[arg(long)]
    pub evaluators: Option<usize>,
    /// In-process thread counts tried: 1 ..= this (default: the available parallelism).
    #[arg(long)]
    pub max_threads: Option<usize>,
    /// Width of a plan row x (GMM model only).
    #[arg(long, default_value_t = 64)]
    pub x_dim: usize,
    /// Largest rows per job / forward batch (`chain_block`) in both paths (default: the
    /// sampler's default).
    #[arg(long)]
    pub chain_block: Option<usize>,
    /// Only run the setting with this name ("paper", "pointmaze" or "small").
    #[arg(long)]
    pub only: Option<String>,
    /// Denoiser model file (e.g. `models/maze.safetensors`); default: an exact GMM over
    /// R^`x-dim`. The condition is all zeros (latency does not depend on its value).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Round trips per payload size of the IPC sweep (0: skip the sweep).
    #[arg(long, default_value_t = 500)]
    pub ipc_rounds: usize,
    /// The service's `poll_spin_us` (µs polled before a blocking wait, 0: none) for the service
    /// path and the IPC sweep.
    #[arg(long, default_value_t = jm2d_client::ipc::SpinPoll::DEFAULT_US)]
    pub poll_spin_us: u64,
}

/// One plan thread count of the in-process path.
#[derive(Debug, Clone, Serialize)]
pub struct ThreadsRow {
    pub threads: usize,
    pub ms_p50: f64,
    pub ms_p99: f64,
}

/// A plan's stage breakdown through the service, ms per plan (the stages add up to `total_ms`).
#[derive(Debug, Clone, Serialize)]
pub struct StagesRow {
    pub queue_wait_ms: f64,
    pub denoise_ms: f64,
    pub evaluate_ms: f64,
    pub reduce_ms: f64,
    pub ipc_wait_ms: f64,
    pub total_ms: f64,
    /// Not stages: the denoiser workers' own wall time on the plan's chain jobs (summed over
    /// jobs), and of it their threads' CPU time; the gap is time a worker lost its core.
    pub denoise_busy_ms: f64,
    pub denoise_cpu_ms: f64,
    /// The same for the evaluator workers' pair jobs.
    pub evaluate_busy_ms: f64,
    pub evaluate_cpu_ms: f64,
}

impl StagesRow {
    fn per_plan(after: &StageTotals, before: &StageTotals) -> Option<Self> {
        let plans = after.plans.checked_sub(before.plans).filter(|p| *p > 0)? as f64;
        let ms = |a: u64, b: u64| a.saturating_sub(b) as f64 / 1e3 / plans;
        Some(Self {
            queue_wait_ms: ms(after.queue_wait_us, before.queue_wait_us),
            denoise_ms: ms(after.denoise_us, before.denoise_us),
            evaluate_ms: ms(after.evaluate_us, before.evaluate_us),
            reduce_ms: ms(after.reduce_us, before.reduce_us),
            ipc_wait_ms: ms(after.ipc_wait_us, before.ipc_wait_us),
            total_ms: ms(after.total_us, before.total_us),
            denoise_busy_ms: ms(after.denoise_busy_us, before.denoise_busy_us),
            denoise_cpu_ms: ms(after.denoise_cpu_us, before.denoise_cpu_us),
            evaluate_busy_ms: ms(after.evaluate_busy_us, before.evaluate_busy_us),
            evaluate_cpu_ms: ms(after.evaluate_cpu_us, before.evaluate_cpu_us),
        })
    }
}

/// One row of the result table.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub setting: String,
    pub steps: usize,
    pub n_chains: usize,
    pub n_k: usize,
    pub chain_block: usize,
    /// p50 of the best in-process thread count, measured alternating with the service.
    pub inproc_ms_p50: f64,
    pub inproc_ms_p99: f64,
    /// The thread count with the lowest calibration p50.
    pub inproc_best_threads: usize,
    /// Every thread count's calibration block (run before the alternating phase).
    pub inproc: Vec<ThreadsRow>,
    pub denoisers: usize,
    pub evaluators: usize,
    pub service_ms_p50: f64,
    pub service_ms_p99: f64,
    /// service p50 / best in-process p50.
    pub ratio_p50: f64,
    /// Plans bitwise identical to in-process (of `compared`).
    pub identical: usize,
    pub compared: usize,
    /// Planner rows (ε-network evaluations) of one plan.
    pub planner_rows: u64,
    /// FLOPs of one plan's forwards (null for a model whose cost is not known, e.g. a GMM).
    pub plan_gflop: Option<f64>,
    /// Same-run GEMM rate on `inproc_best_threads` threads.
    pub gemm_gflops: f64,
    /// Best in-process plan's FLOP rate / `gemm_gflops`.
    pub gemm_share: Option<f64>,
    pub stages: Option<StagesRow>,
    /// Median one-thread rate of each CPU over the measuring rounds (GFLOP/s, index = CPU), from
    /// a short pinned burst per CPU and round of a plan-shaped GEMM (16 rows, 2 MiB of weights).
    pub cpu_gflops: Vec<f64>,
    /// Fastest / slowest of `cpu_gflops`: above ~1.05 the vCPUs ran at different speeds, and a
    /// service / in-process ratio within that spread is not resolved by this run.
    pub cpu_spread: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub rows: Vec<BenchRow>,
    pub ipc: Vec<IpcRow>,
    /// The poll window of the service path and the IPC sweep (µs; 0 = blocking waits only).
    pub poll_spin_us: u64,
}

/// Length of one GEMM burst of a measuring round.
const GEMM_BURST: Duration = Duration::from_millis(15);

/// An m × k × n f32 GEMM (`Par::Seq`, weights n × k transposed, as the planners' forwards) run
/// back to back on this thread for at least `min` after one warm-up call: (calls, seconds).
fn timed_gemm((m, k, n): (usize, usize, usize), min: Duration) -> (u64, f64) {
    let a: Vec<f32> = (0..m * k)
        .map(|i| ((i % 89) as f32 - 44.0) * 1e-2)
        .collect();
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i % 97) as f32 - 48.0) * 1e-3)
        .collect();
    let mut y = vec![0.0f32; m * n];
    let mut run = || {
        gemm(
            rm_mut(&mut y, m, n),
            false,
            rm(&a, m, k),
            rm(&w, n, k).transpose(),
        )
    };
    run();
    let start = Instant::now();
    let mut c = 0u64;
    while start.elapsed() < min {
        run();
        c += 1;
    }
    (c, start.elapsed().as_secs_f64())
}

/// The same-run GEMM reference: 128 × 256 × 256.
const BURST_SHAPE: (usize, usize, usize) = (128, 256, 256);

/// [`BURST_SHAPE`] run on every thread of `pool` at once for at least `min`: (FLOP done,
/// seconds taken), summed over the threads (FLOP) and averaged (seconds). The pool is the
/// in-process plan's own (its threads already spread over the cores: a fresh pool's threads can
/// share one core for the first milliseconds).
fn gemm_burst(pool: &rayon::ThreadPool, min: Duration) -> (f64, f64) {
    let calls: Vec<(u64, f64)> = pool.broadcast(|_| timed_gemm(BURST_SHAPE, min));
    let (m, k, n) = BURST_SHAPE;
    let flop = 2.0 * (m * k * n) as f64;
    let total: f64 = calls.iter().map(|(c, _)| *c as f64 * flop).sum();
    let secs = calls.iter().map(|(_, s)| *s).sum::<f64>() / calls.len().max(1) as f64;
    (total, secs)
}

/// Length of one pinned GEMM burst per CPU of a measuring round.
const CPU_BURST: Duration = Duration::from_millis(5);

/// Plan-shaped, not peak-shaped: 16 rows against 2 MiB of weights, which stream from the shared
/// L3 on every call as a small-batch forward's do (L3 pressure from the host's other tenants can
/// differ per vCPU, and a cache-resident GEMM would not see it).
const PROBE_SHAPE: (usize, usize, usize) = (16, 512, 1024);

/// [`PROBE_SHAPE`] on this thread pinned to CPU `cpu` for at least `min`: GFLOP/s, or `None` if
/// the thread cannot be pinned. The thread's affinity is restored after.
///
/// Why: on a shared VM the vCPUs' speeds differ and drift (another tenant on the host core), and
/// the in-process plan and the denoiser worker may sit on different vCPUs for a whole run; the
/// spread between the CPUs' rates bounds how finely one run can compare the two paths.
fn pinned_gemm_rate(cpu: usize, min: Duration) -> Option<f64> {
    let size = std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: `cpu_set_t` is plain data (all zeros is the empty set); sched_{get,set}affinity
    // only read or write the set they are given, of `size` bytes.
    let old = unsafe {
        let mut old: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, size, &mut old) != 0 {
            return None;
        }
        let mut one: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut one);
        if libc::sched_setaffinity(0, size, &one) != 0 {
            return None;
        }
        old
    };
    let (calls, secs) = timed_gemm(PROBE_SHAPE, min);
    // SAFETY: as above; `old` is the set read before.
    unsafe { libc::sched_setaffinity(0, size, &old) };
    let (m, k, n) = PROBE_SHAPE;
    Some(calls as f64 * 2.0 * (m * k * n) as f64 / secs / 1e9)
}

fn gmm_model(x_dim: usize) -> GmmModelFile {
    let comp = |w: f64, m: f64| Component {
        weight: w,
        mean: (0..x_dim)
            .map(|i| if i % 2 == 0 { m } else { -m })
            .collect(),
        std: 0.2,
    };
    GmmModelFile {
        train_steps: 100,
        schedule: ScheduleKind::Cosine,
        components: vec![comp(0.5, 0.5), comp(0.3, -0.4), comp(0.2, 0.1)],
    }
}

fn context(x_dim: usize) -> DemoContext {
    DemoContext {
        x_dim,
        k_dim: 2,
        target: 0.2,
        lambda: 4.0,
        k_max: 2.5,
        x_limit: 1.0,
    }
}

fn ms(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3
}

/// Runs the settings (and the IPC sweep) and prints the tables (or JSON).
pub fn run_bench(args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.plans >= 1, "`--plans` must be at least 1");
    let defaults = ServiceConfig::default();
    let denoisers = args.denoisers.unwrap_or(defaults.denoiser.workers);
    let evaluators = args.evaluators.unwrap_or(defaults.evaluator.workers);
    let max_threads = args
        .max_threads
        .unwrap_or_else(jm2d_client::config::available_cores)
        .max(1);
    let chain_block = args
        .chain_block
        .unwrap_or(Jm2dConfig::default().chain_block);
    let settings = [
        ("paper", 25usize, 128usize, 128usize),
        ("pointmaze", 10, 16, 128),
        ("small", 10, 16, 16),
    ];
    let (model_path, flops_per_row) = match &args.model {
        Some(p) => {
            // A private copy: both paths must serve the same bytes even if the file is replaced
            // (e.g. retrained) while the benchmark runs.
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("bin");
            let copy =
                std::env::temp_dir().join(format!("jm2d-bench-model-{}.{ext}", std::process::id()));
            std::fs::copy(p, &copy).with_context(|| p.display().to_string())?;
            eprintln!("benchmarking a copy of {}", p.display());
            let flops = if ext == "safetensors" {
                Some(
                    jm2d_network::load_denoiser(&copy)
                        .with_context(|| p.display().to_string())?
                        .serve_flops_per_row(),
                )
            } else {
                None
            };
            (copy, flops)
        }
        None => {
            let p =
                std::env::temp_dir().join(format!("jm2d-bench-gmm-{}.toml", std::process::id()));
            std::fs::write(
                &p,
                gmm_model(args.x_dim)
                    .to_toml()
                    .map_err(anyhow::Error::msg)?,
            )?;
            (p, None)
        }
    };
    let result = bench_settings(
        args,
        &settings,
        &model_path,
        flops_per_row,
        (denoisers, evaluators, max_threads, chain_block),
    );
    let _ = std::fs::remove_file(&model_path);
    let rows = result?;
    let ipc = if args.ipc_rounds > 0 {
        sweep(
            &std::env::current_exe()?,
            &SWEEP_BYTES,
            args.ipc_rounds,
            jm2d_client::ipc::SpinPoll::from_micros(args.poll_spin_us),
        )?
    } else {
        Vec::new()
    };
    let report = BenchReport {
        rows,
        ipc,
        poll_spin_us: args.poll_spin_us,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_tables(&report);
    }
    Ok(())
}

fn print_tables(report: &BenchReport) {
    println!(
        "{:<10} {:>9} {:>5} {:>10} {:>7} {:>10} {:>7} {:>9} {:>10} {:>8}",
        "setting",
        "inproc ms",
        "T",
        "service ms",
        "D+E",
        "ratio p50",
        "same",
        "rows",
        "GEMM GF/s",
        "share"
    );
    for r in &report.rows {
        println!(
            "{:<10} {:>9.2} {:>5} {:>10.2} {:>7} {:>10.3} {:>7} {:>9} {:>10.1} {:>8}",
            r.setting,
            r.inproc_ms_p50,
            r.inproc_best_threads,
            r.service_ms_p50,
            format!("{}+{}", r.denoisers, r.evaluators),
            r.ratio_p50,
            format!("{}/{}", r.identical, r.compared),
            r.planner_rows,
            r.gemm_gflops,
            r.gemm_share.map_or("-".into(), |s| format!("{s:.3}"))
        );
    }
    println!();
    println!(
        "{:<10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "stages ms", "queue", "denoise", "evaluate", "reduce", "ipc wait", "total"
    );
    for r in &report.rows {
        if let Some(s) = &r.stages {
            println!(
                "{:<10} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>10.2}",
                r.setting,
                s.queue_wait_ms,
                s.denoise_ms,
                s.evaluate_ms,
                s.reduce_ms,
                s.ipc_wait_ms,
                s.total_ms
            );
        }
    }
    println!();
    println!(
        "{:<10} {:>12}  per-CPU one-thread GEMM GF/s",
        "cpu spread", "fast/slow"
    );
    for r in &report.rows {
        let rates: Vec<String> = r.cpu_gflops.iter().map(|g| format!("{g:.1}")).collect();
        println!(
            "{:<10} {:>12}  {}",
            r.setting,
            r.cpu_spread.map_or("-".into(), |s| format!("{s:.3}")),
            rates.join(" ")
        );
    }
    println!();
    println!(
        "{:<10} {:>12} {:>12} {:>12} {:>12}",
        "workers ms", "denoise busy", "denoise cpu", "eval busy", "eval cpu"
    );
    for r in &report.rows {
        if let Some(s) = &r.stages {
            println!(
                "{:<10} {:>12.2} {:>12.2} {:>12.2} {:>12.2}",
                r.setting,
                s.denoise_busy_ms,
                s.denoise_cpu_ms,
                s.evaluate_busy_ms,
                s.evaluate_cpu_ms
            );
        }
    }
    if !report.ipc.is_empty() {
        println!();
        println!(
            "{:>14} {:>10} {:>10} {:>12}",
            "payload bytes", "p50 µs", "p99 µs", "fill p50 µs"
        );
        for r in &report.ipc {
            println!(
                "{:>14} {:>10.1} {:>10.1} {:>12.1}",
                r.payload_bytes, r.p50_us, r.p99_us, r.fill_p50_us
            );
        }
    }
}

fn bench_settings(
    args: &BenchArgs,
    settings: &[(&str, usize, usize, usize)],
    model_path: &std::path::Path,
    flops_per_row: Option<f64>,
    (denoisers, evaluators, max_threads, chain_block): (usize, usize, usize, usize),
) -> anyhow::Result<Vec<BenchRow>> {
    let denoiser = load_denoiser(model_path)?;
    let (x_dim, cond_dim) = (denoiser.x_dim(), denoiser.cond_dim());
    eprintln!(
        "model {}: x_dim {x_dim}, cond_dim {cond_dim}",
        model_path.display()
    );
    let ctx = context(x_dim);
    let ctx_bytes = encode_context(DEMO_CONTEXT_VERSION, &ctx)?;
    let potential = DemoPotential { ctx };
    let exe = std::env::current_exe()?;
    let mut rows = Vec::new();
    for &(name, steps, n, nk) in settings {
        if args.only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let cfg = Jm2dConfig {
            steps,
            n_chains: n,
            n_k: nk,
            chain_block,
            ..Jm2dConfig::default()
        };
        let request = |seed: u64| PlanRequest {
            seed,
            particles: 1,
            cond: vec![0.0; cond_dim],
        };
        // First every in-process thread count runs a calibration block of plans (its row in
        // `inproc`); then the best one and the service are measured in alternation, plan by plan
        // (each followed by a short GEMM burst), so that a burst of noise from the host — or the
        // other path's cache footprint — hits both paths alike. Every path must give the same
        // plan.
        let counting = Metered::new(&*denoiser);
        let pools = (1..=max_threads)
            .map(|threads| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .context("rayon pool")
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mut samplers = (1..=max_threads)
            .map(|_| {
                let backend = InProcessBackend::new(&counting, &potential, cfg.chain_block);
                Jm2dSampler::new(backend, cfg.clone())
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut reference: Vec<Plan> = Vec::new();
        let mut planner_rows = 0u64;
        let mut inproc = Vec::new();
        let calibration = (args.plans / 3).max(3);
        for (t, (pool, sampler)) in pools.iter().zip(samplers.iter_mut()).enumerate() {
            let mut h = Histogram::<u64>::new(3)?;
            for i in 0..calibration + 3 {
                counting.reset();
                let start = Instant::now();
                let plan = pool.install(|| sampler.sample(&request(i as u64)))?;
                if i >= 3 {
                    h.record((start.elapsed().as_micros() as u64).max(1))?;
                }
                planner_rows = counting.reading().rows;
                match reference.get(i) {
                    None => reference.push(plan),
                    Some(p) => anyhow::ensure!(
                        *p == plan,
                        "{name}: the in-process plan of seed {i} differs between thread counts"
                    ),
                }
            }
            inproc.push(ThreadsRow {
                threads: t + 1,
                ms_p50: ms(&h, 0.5),
                ms_p99: ms(&h, 0.99),
            });
        }
        let Some(best_threads) = inproc
            .iter()
            .min_by(|a, b| a.ms_p50.total_cmp(&b.ms_p50))
            .map(|r| r.threads)
        else {
            anyhow::bail!("no in-process thread count ran");
        };
        let svc_cfg = ServiceConfig {
            service_name: format!("bench-{}-{name}", std::process::id()),
            max_in_flight: 1,
            sampler: cfg.clone(),
            denoiser: jm2d_client::PoolConfig {
                workers: denoisers,
                command: vec![
                    "{exe}".into(),
                    "denoiser-worker".into(),
                    "--model".into(),
                    model_path.display().to_string(),
                ],
            },
            evaluator: jm2d_client::PoolConfig {
                workers: evaluators,
                command: vec!["{exe}".into(), "demo-evaluator".into()],
            },
            poll_spin_us: args.poll_spin_us,
            ..ServiceConfig::default()
        };
        let service = ServiceProcess::spawn(&exe, &svc_cfg, Duration::from_secs(60))?;
        let mut client = service.connect()?;
        let (best_pool, best_sampler) = (&pools[best_threads - 1], &mut samplers[best_threads - 1]);
        let mut best_h = Histogram::<u64>::new(3)?;
        let mut via = Histogram::<u64>::new(3)?;
        // (FLOP, seconds) of the GEMM bursts on `best_threads` threads.
        let mut gemm_run = (0.0f64, 0.0f64);
        let (mut identical, mut compared) = (0usize, 0usize);
        let mut before = StageTotals::default();
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut cpu_rates: Vec<Vec<f64>> = vec![Vec::new(); cpus];
        for i in 0..args.plans + 3 {
            let measured = i >= 3;
            if i == 3 {
                before = client.status(Duration::from_secs(10))?.stages;
            }
            let start = Instant::now();
            let local = best_pool.install(|| best_sampler.sample(&request(i as u64)))?;
            let local_us = start.elapsed().as_micros() as u64;
            let order = PlanOrder {
                request: request(i as u64),
                config: None,
                k_dim: 2,
                context: ctx_bytes.clone(),
                deadline_unix_ms: None,
            };
            let start = Instant::now();
            let plan = client.plan(order, Instant::now() + Duration::from_secs(600))?;
            let service_us = start.elapsed().as_micros() as u64;
            if measured {
                best_h.record(local_us.max(1))?;
                via.record(service_us.max(1))?;
                let (flop, secs) = gemm_burst(best_pool, GEMM_BURST);
                gemm_run.0 += flop;
                gemm_run.1 += secs;
                for (cpu, rates) in cpu_rates.iter_mut().enumerate() {
                    rates.extend(pinned_gemm_rate(cpu, CPU_BURST));
                }
            }
            if let Some(r) = reference.get(i) {
                anyhow::ensure!(*r == local, "{name}: in-process plan of seed {i} changed");
            }
            compared += 1;
            identical += (local == plan) as usize;
        }
        let after = client.status(Duration::from_secs(10))?.stages;
        drop(client);
        drop(service);
        let gemm_flops = gemm_run.0 / gemm_run.1.max(1e-9);
        let cpu_gflops: Vec<f64> = cpu_rates
            .iter_mut()
            .filter(|r| !r.is_empty())
            .map(|r| {
                r.sort_by(f64::total_cmp);
                r[r.len() / 2]
            })
            .collect();
        let cpu_spread = match (
            cpu_gflops.iter().copied().reduce(f64::max),
            cpu_gflops.iter().copied().reduce(f64::min),
        ) {
            (Some(hi), Some(lo)) if lo > 0.0 => Some(hi / lo),
            _ => None,
        };
        let (ip50, sp50) = (ms(&best_h, 0.5), ms(&via, 0.5));
        let plan_flop = flops_per_row.map(|f| f * planner_rows as f64);
        eprintln!(
            "{name}: I={steps} N={n} N_K={nk}, {} plans; in-process best T={best_threads}; service D={denoisers} E={evaluators}; {identical}/{} bitwise identical",
            args.plans, compared
        );
        rows.push(BenchRow {
            setting: name.to_string(),
            steps,
            n_chains: n,
            n_k: nk,
            chain_block,
            inproc_ms_p50: ip50,
            inproc_ms_p99: ms(&best_h, 0.99),
            inproc_best_threads: best_threads,
            inproc,
            denoisers,
            evaluators,
            service_ms_p50: sp50,
            service_ms_p99: ms(&via, 0.99),
            ratio_p50: sp50 / ip50,
            identical,
            compared,
            planner_rows,
            plan_gflop: plan_flop.map(|f| f / 1e9),
            gemm_gflops: gemm_flops / 1e9,
            gemm_share: plan_flop.map(|f| f / (ip50 / 1e3) / gemm_flops),
            stages: StagesRow::per_plan(&after, &before),
            cpu_gflops,
            cpu_spread,
        });
    }
    Ok(rows)
}
