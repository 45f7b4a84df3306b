//! `jm2d-service bench`: plan latency in-process (`Jm2dSampler<InProcessBackend>` on a rayon pool
//! of T threads) against through the service (D denoiser + E evaluator worker processes, T = D + E),
//! measured side by side in one run on the same requests. The model is an exact GMM denoiser over
//! R^x_dim and the potential the built-in demo potential, so the figures measure the service's
//! overhead on a workload whose per-row compute is lighter than a trained network's (a
//! conservative setting for the ratio).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use hdrhistogram::Histogram;
use jm2d_client::{PlanOrder, ServiceConfig, ServiceProcess, encode_context};
use jm2d_shared::gmm::Component;
use jm2d_shared::schedule::ScheduleKind;
use jm2d_shared::{Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, PlanRequest};
use serde::Serialize;

use crate::demo::{DEMO_CONTEXT_VERSION, DemoContext, DemoPotential};
use crate::model::{GmmModelFile, load_denoiser};

/// Options of `jm2d-service bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Print the result as JSON (`{"rows": [...]}`) on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Plans measured per setting and path (after 3 warm-up plans).
    #[arg(long, default_value_t = 50)]
    pub plans: usize,
    /// Denoiser worker processes D.
    #[arg(long, default_value_t = 1)]
    pub denoisers: usize,
    /// Evaluator worker processes E (the in-process pool gets D + E threads).
    #[arg(long, default_value_t = 1)]
    pub evaluators: usize,
    /// Width of a plan row x.
    #[arg(long, default_value_t = 64)]
    pub x_dim: usize,
    /// Chains per job (`chain_block`) in both paths.
    #[arg(long, default_value_t = 16)]
    pub chain_block: usize,
    /// Only run the setting with this name ("paper" or "small").
    #[arg(long)]
    pub only: Option<String>,
    /// Denoiser model file (e.g. `models/maze.safetensors`); default: an exact GMM over
    /// R^`x-dim`. The condition is all zeros (latency does not depend on its value).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// One row of the result table.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub setting: String,
    pub inproc_ms_p50: f64,
    pub service_ms_p50: f64,
    pub ratio_p50: f64,
    pub inproc_ms_p99: f64,
    pub service_ms_p99: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub rows: Vec<BenchRow>,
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

fn quantiles(h: &Histogram<u64>) -> (f64, f64) {
    (
        h.value_at_quantile(0.5) as f64 / 1e3,
        h.value_at_quantile(0.99) as f64 / 1e3,
    )
}

/// Runs both settings and prints the table (or JSON).
pub fn run_bench(args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.plans >= 1, "`--plans` must be at least 1");
    let threads = args.denoisers + args.evaluators;
    let settings = [
        ("paper", 25usize, 128usize, 128usize),
        ("small", 10, 16, 16),
    ];
    let (model_path, temp_model) = match &args.model {
        Some(p) => {
            // A private copy: both paths must serve the same bytes even if the file is replaced
            // (e.g. retrained) while the benchmark runs.
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("bin");
            let copy =
                std::env::temp_dir().join(format!("jm2d-bench-model-{}.{ext}", std::process::id()));
            std::fs::copy(p, &copy).with_context(|| p.display().to_string())?;
            eprintln!("benchmarking a copy of {}", p.display());
            (copy, true)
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
            (p, true)
        }
    };
    let denoiser = load_denoiser(&model_path)?;
    let (x_dim, cond_dim) = (denoiser.x_dim(), denoiser.cond_dim());
    eprintln!(
        "model {}: x_dim {x_dim}, cond_dim {cond_dim}",
        model_path.display()
    );
    let ctx = context(x_dim);
    let ctx_bytes = encode_context(DEMO_CONTEXT_VERSION, &ctx)?;
    let potential = DemoPotential { ctx };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("rayon pool")?;
    let exe = std::env::current_exe()?;
    let mut rows = Vec::new();
    for (name, steps, n, nk) in settings {
        if args.only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let cfg = Jm2dConfig {
            steps,
            n_chains: n,
            n_k: nk,
            chain_block: args.chain_block,
            ..Jm2dConfig::default()
        };
        let request = |seed: u64| PlanRequest {
            seed,
            particles: 1,
            cond: vec![0.0; cond_dim],
        };
        // In-process.
        let mut inproc = Histogram::<u64>::new(3)?;
        let mut inproc_plans = Vec::new();
        let backend = InProcessBackend::new(&*denoiser, &potential, cfg.chain_block);
        let mut sampler = Jm2dSampler::new(backend, cfg.clone())?;
        for i in 0..args.plans + 3 {
            let t = Instant::now();
            let plan = pool.install(|| sampler.sample(&request(i as u64)))?;
            let us = t.elapsed().as_micros() as u64;
            if i >= 3 {
                inproc.record(us.max(1))?;
            }
            inproc_plans.push(plan);
        }
        // Through the service.
        let svc_cfg = ServiceConfig {
            service_name: format!("bench-{}-{name}", std::process::id()),
            max_in_flight: 1,
            sampler: cfg.clone(),
            denoiser: jm2d_client::PoolConfig {
                workers: args.denoisers,
                command: vec![
                    "{exe}".into(),
                    "denoiser-worker".into(),
                    "--model".into(),
                    model_path.display().to_string(),
                ],
            },
            evaluator: jm2d_client::PoolConfig {
                workers: args.evaluators,
                command: vec!["{exe}".into(), "demo-evaluator".into()],
            },
            ..ServiceConfig::default()
        };
        let service = ServiceProcess::spawn(&exe, &svc_cfg, Duration::from_secs(60))?;
        let mut client = service.connect()?;
        let mut via = Histogram::<u64>::new(3)?;
        let (mut identical, mut same_feasibility, mut max_diff) = (0usize, true, 0.0f64);
        for (i, r) in inproc_plans.iter().enumerate() {
            let order = PlanOrder {
                request: request(i as u64),
                config: None,
                k_dim: 2,
                context: ctx_bytes.clone(),
                deadline_unix_ms: None,
            };
            let t = Instant::now();
            let plan = client.plan(order, Instant::now() + Duration::from_secs(600))?;
            let us = t.elapsed().as_micros() as u64;
            if i >= 3 {
                via.record(us.max(1))?;
            }
            identical += (*r == plan) as usize;
            same_feasibility &= (0..plan.particles()).all(|b| plan.feasible(b) == r.feasible(b));
            for (a, b) in plan.x.iter().chain(&plan.k).zip(r.x.iter().chain(&r.k)) {
                max_diff = max_diff.max((*a as f64 - *b as f64).abs());
            }
        }
        drop(client);
        drop(service);
        let (ip50, ip99) = quantiles(&inproc);
        let (sp50, sp99) = quantiles(&via);
        eprintln!(
            "{name}: I={steps} N={n} N_K={nk}, {} plans, T={threads} (D={} E={}); vs in-process: {identical}/{} bitwise identical, max |Δ| {max_diff:.3e}, same feasibility: {same_feasibility}",
            args.plans,
            args.denoisers,
            args.evaluators,
            args.plans + 3
        );
        rows.push(BenchRow {
            setting: name.to_string(),
            inproc_ms_p50: ip50,
            service_ms_p50: sp50,
            ratio_p50: sp50 / ip50,
            inproc_ms_p99: ip99,
            service_ms_p99: sp99,
        });
    }
    if temp_model {
        let _ = std::fs::remove_file(&model_path);
    }
    let report = BenchReport { rows };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{:<8} {:>14} {:>15} {:>9} {:>14} {:>15}",
            "setting",
            "inproc p50 ms",
            "service p50 ms",
            "ratio",
            "inproc p99 ms",
            "service p99 ms"
        );
        for r in &report.rows {
            println!(
                "{:<8} {:>14.2} {:>15.2} {:>9.3} {:>14.2} {:>15.2}",
                r.setting,
                r.inproc_ms_p50,
                r.service_ms_p50,
                r.ratio_p50,
                r.inproc_ms_p99,
                r.service_ms_p99
            );
        }
    }
    Ok(())
}
