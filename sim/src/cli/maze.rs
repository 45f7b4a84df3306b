//! `jm2d-sim maze …`: PointMaze (D4RL maze2d) demonstrations and the paper's safety-filter
//! experiments (Sec. 5.1: Fig. 5, Fig. 6, Table 1). Training is `jm2d-sim train maze`.

use clap::{Args, Subcommand};

pub mod bench;
pub mod demos;
pub mod eval;
pub mod model;
pub mod plot;
pub mod probe;
mod rows;
pub mod train;

/// PointMaze subcommands.
#[derive(Debug, Args)]
pub struct MazeArgs {
    #[command(subcommand)]
    command: MazeCommand,
}

#[derive(Debug, Subcommand)]
enum MazeCommand {
    /// Writes a demonstration dataset (waypoint controller with action noise, random goals).
    Demos(demos::DemosArgs),
    /// Fig. 5: dp, rail, gibbs, jm2d over wall paddings (large maze: the paper's protocol, w ∈ {0, 0.05, …, 0.25}).
    Eval(eval::EvalArgs),
    /// Table 1: rail and jm2d at w = 0.2 with three backup variants.
    AblationBackup(eval::AblationBackupArgs),
    /// Fig. 6: jm2d's intervention rate against N = N_K ∈ {8, 16, 32, 64, 128}.
    AblationSamples(eval::AblationSamplesArgs),
    /// Wall time of one replan (default: JM2D at N = 16, N_K = 128, I = 10 on the large maze).
    BenchReplan(bench::BenchReplanArgs),
    /// What a method proposes from one given state and whether the safety filter executes it.
    Plan(probe::PlanArgs),
}

pub fn run(args: MazeArgs) -> anyhow::Result<()> {
    match args.command {
        MazeCommand::Demos(a) => demos::run(a),
        MazeCommand::Eval(a) => eval::run_eval(a),
        MazeCommand::AblationBackup(a) => eval::run_ablation_backup(a),
        MazeCommand::AblationSamples(a) => eval::run_ablation_samples(a),
        MazeCommand::BenchReplan(a) => bench::run(a),
        MazeCommand::Plan(a) => probe::run(a),
    }
}
