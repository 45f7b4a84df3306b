//! `jm2d-sim`: scenarios, baselines and the paper's experiments.
//!
//! One subcommand per experiment family; each lives in its own module under `cli/`.

use clap::{Parser, Subcommand};

mod cli;

/// Scenarios of JM2D (Donut, PointMaze, Avoiding), their baselines and the paper's experiments.
#[derive(Debug, Parser)]
#[command(name = "jm2d-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The paper's Donut toy experiments: joint sampling (Fig. 3) and constrained generation (Fig. 9).
    /// The main job: start the JM2D service and its workers, drive the PointMaze closed loop
    /// through it on the shipped planner, print the metrics and write a plot.
    Demo(cli::demo::DemoArgs),
    Donut(cli::donut::DonutArgs),
    /// A potential-evaluator worker for the JM2D service, serving the sim's scenarios (started by
    /// the service's evaluator pool, which passes the worker arguments).
    Evaluator(cli::evaluator::EvaluatorArgs),
    /// A denoiser worker for the JM2D service serving a wrapped sim planner (Avoiding's
    /// inpainting); started by the service's denoiser pool.
    DenoiserWorker(cli::denoiser::DenoiserArgs),
    /// PointMaze (D4RL maze2d): demonstrations and the safety-filter experiments (Fig. 5, 6, Table 1).
    Maze(cli::maze::MazeArgs),
    /// D3IL Avoiding (Sec. 6.2): demos, planner check, Table 2 (`eval`), Table 3 (`ablation-u`).
    Avoiding(cli::avoiding::AvoidingArgs),
    /// Train a scenario's diffusion planner (writes a safetensors model file).
    #[command(subcommand)]
    Train(cli::train::TrainCommand),
    /// Throughput benchmarks of the planner network and the trainer.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new("warn,iceoryx2_bb_loggers=error")
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Demo(args) => cli::demo::run(args),
        Command::Donut(args) => cli::donut::run(args),
        Command::Evaluator(args) => cli::evaluator::run(args),
        Command::DenoiserWorker(args) => cli::denoiser::run(args),
        Command::Avoiding(args) => cli::avoiding::run(args),
        Command::Maze(args) => cli::maze::run(args),
        Command::Train(cmd) => cli::train::run(cmd),
        Command::Bench(cmd) => cli::bench::run(cmd),
    }
}
