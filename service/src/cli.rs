//! The `jm2d-service` command line.

use std::ffi::OsString;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use jm2d_client::{
    Client, DenoiserWorker, EvaluatorWorker, ServiceConfig, StatusReport, WorkerArgs,
};
use tracing_subscriber::EnvFilter;

use crate::bench::{BenchArgs, run_bench};
use crate::demo::demo_factory;
use crate::dispatch::serve;
use crate::model::load_denoiser;

/// JM2D sampler service: the sampler process, its workers, status and benchmark.
#[derive(Debug, Parser)]
#[command(name = "jm2d-service", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the sampler service with its denoiser and evaluator worker pools until SIGINT/SIGTERM.
    Serve {
        /// The service configuration (TOML; unknown keys are rejected). Without it, the defaults.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Serve a denoiser model as a worker (started by `serve`; the pool's command line).
    DenoiserWorker {
        /// Model file: `.toml`/`.json` exact GMM model, or `.safetensors` network.
        #[arg(long)]
        model: PathBuf,
        #[command(flatten)]
        worker: WorkerArgs,
    },
    /// Serve the built-in demonstration potential as an evaluator worker (started by `serve`).
    DemoEvaluator {
        #[command(flatten)]
        worker: WorkerArgs,
    },
    /// Print the workers, their state and the requests in flight of a running service.
    Status {
        /// The instance name (`service_name` in its config).
        #[arg(long, default_value = "default")]
        name: String,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Plan latency in-process (best thread count) vs through the service (default pools), its
    /// stage breakdown, and an IPC round-trip sweep from 64 B to 4 MiB (not a timed test).
    Bench(BenchArgs),
    /// The echo worker of the bench's IPC sweep (started by `bench`).
    #[command(hide = true)]
    IpcEcho {
        /// The bench's private service name.
        #[arg(long)]
        service_name: String,
        /// Poll window after a job (µs), as a worker's `--poll-spin-us`.
        #[arg(long, default_value_t = jm2d_client::ipc::SpinPoll::DEFAULT_US)]
        poll_spin_us: u64,
    },
}

fn init_tracing() {
    // iceoryx2 warns in every process that it runs with its built-in defaults: not news.
    let filter = EnvFilter::try_from_env("JM2D_LOG")
        .unwrap_or_else(|_| EnvFilter::new("info,iceoryx2_bb_loggers=error"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// The `main` of `jm2d-service` (and of any binary that wants the same commands).
pub fn run<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = Cli::parse_from(args);
    init_tracing();
    match cli.command {
        Command::Serve { config } => {
            let cfg = match config {
                Some(p) => ServiceConfig::load(&p)?,
                None => ServiceConfig::default(),
            };
            serve(cfg)?;
        }
        Command::DenoiserWorker { model, worker } => {
            let d = load_denoiser(&model)?;
            DenoiserWorker::new(d).run(&worker)?;
        }
        Command::DemoEvaluator { worker } => {
            EvaluatorWorker::new(demo_factory).run(&worker)?;
        }
        Command::Status { name, json } => {
            let mut c = Client::connect(&name)?;
            let s = c.status(Duration::from_secs(5)).context("status request")?;
            print_stdout(&status_text(&s, json)?)?;
        }
        Command::Bench(args) => run_bench(&args)?,
        Command::IpcEcho {
            service_name,
            poll_spin_us,
        } => crate::ipc_bench::echo_worker(
            &service_name,
            jm2d_client::ipc::SpinPoll::from_micros(poll_spin_us),
        )?,
    }
    Ok(())
}

/// The status report as `jm2d-service status` prints it (a table, or JSON).
fn status_text(s: &StatusReport, json: bool) -> anyhow::Result<String> {
    if json {
        return Ok(serde_json::to_string_pretty(s)? + "\n");
    }
    let mut out = String::new();
    writeln!(
        out,
        "service `{}` (pid {}), model x_dim {} cond_dim {}, {} plans answered",
        s.service_name, s.pid, s.x_dim, s.cond_dim, s.plans_answered
    )?;
    writeln!(
        out,
        "{:<10} {:>5} {:>8} {:<11} {:>8} {:>10}",
        "pool", "index", "pid", "state", "restarts", "jobs"
    )?;
    for w in &s.workers {
        let pid = w.pid.map_or("-".to_string(), |p| p.to_string());
        writeln!(
            out,
            "{:<10} {:>5} {:>8} {:<11} {:>8} {:>10}",
            w.pool, w.index, pid, w.state, w.restarts, w.jobs_done
        )?;
    }
    writeln!(
        out,
        "queued: {} chain jobs, {} pair jobs; {} requests in flight, {} cancelled",
        s.queued_chain_jobs,
        s.queued_pair_jobs,
        s.in_flight.len(),
        s.requests_cancelled
    )?;
    for f in &s.failures {
        writeln!(out, "FAILED: {f}")?;
    }
    for r in &s.in_flight {
        writeln!(
            out,
            "  request {} seed {} particles {} for {} ms",
            r.request_id, r.seed, r.particles, r.age_ms
        )?;
    }
    Ok(out)
}

/// Writes `text` to stdout. A reader that closed the pipe early (`jm2d-service status | head
/// -1`) is not an error: `println!` would panic there, as Rust ignores SIGPIPE.
fn print_stdout(text: &str) -> anyhow::Result<()> {
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("writing to stdout"),
    }
}
