//! `jm2d-sim train <scenario>`: trains a scenario's planner. One variant per scenario.

use clap::Subcommand;

/// Which scenario's planner to train.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// PointMaze: the Diffusion-Policy planner on `jm2d-sim maze demos` data.
    Maze(super::maze::train::TrainArgs),
}

pub fn run(cmd: TrainCommand) -> anyhow::Result<()> {
    match cmd {
        TrainCommand::Maze(args) => super::maze::train::run(args),
    }
}
