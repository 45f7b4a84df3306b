//! `jm2d-sim avoiding`: the D3IL Avoiding experiments (paper Sec. 6.2): demonstrations, planner
//! training, the unconstrained planner check, Table 2 (`eval`), Table 3 (`ablation-u`), and what
//! the methods propose from one state (`plan`).
//!
//! Each experiment prints a table (or one JSON object with `--json`) and writes a PNG of the
//! executed trajectories, one panel per method (and scenario).

mod commands;
mod cost;
mod demos;
mod grid;
mod planner;
mod plot;
mod probe;
mod report;
mod setup;
mod train;

use clap::{Args, Subcommand};

use commands::{ablation_cmd, eval_cmd, modes_cmd};
use cost::{CostArgs, plan_cost_cmd};
use demos::{DemoArgs, demos_cmd};
pub(crate) use planner::planner_denoiser;
use probe::{ProbeArgs, probe_cmd};
use setup::EvalArgs;
pub use train::{TrainArgs, train};

/// The D3IL Avoiding scenario.
#[derive(Debug, Args)]
pub struct AvoidingArgs {
    #[command(subcommand)]
    command: AvoidingCommand,
}

#[derive(Debug, Subcommand)]
enum AvoidingCommand {
    /// Generate the scripted demonstrations (all 24 modes) and report their statistics.
    Demos(DemoArgs),
    /// Train the Diffuser-style planner on the demonstrations (same as `jm2d-sim train avoiding`).
    Train(TrainArgs),
    /// The planner without constraints: success rate and D3IL mode entropy.
    Modes(EvalArgs),
    /// Table 2: safe success and violating steps of every method on every scenario.
    Eval(EvalArgs),
    /// Table 3: JM2D with u-step + Tweedie clean estimates (u ∈ {0, 1, 2, 5, 10}) and full chains.
    AblationU(EvalArgs),
    /// What one JM2D plan costs (plans/s, planner rows, batch per forward) and where its time goes.
    PlanCost(CostArgs),
    /// What the methods propose from one given state under one scenario: each proposal's
    /// planned positions, heading and violation g.
    Plan(ProbeArgs),
}

pub fn run(args: AvoidingArgs) -> anyhow::Result<()> {
    match args.command {
        AvoidingCommand::Demos(a) => demos_cmd(&a),
        AvoidingCommand::Train(a) => train(&a),
        AvoidingCommand::Modes(a) => modes_cmd(&a),
        AvoidingCommand::Eval(a) => eval_cmd(&a),
        AvoidingCommand::AblationU(a) => ablation_cmd(&a),
        AvoidingCommand::PlanCost(a) => plan_cost_cmd(&a),
        AvoidingCommand::Plan(a) => probe_cmd(&a),
    }
}
