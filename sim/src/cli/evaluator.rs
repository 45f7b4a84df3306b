//! `jm2d-sim evaluator`: a potential-evaluator worker serving the sim's scenarios to the service.
//! Started by the service's evaluator pool (`[evaluator] command = ["…/jm2d-sim", "evaluator"]`),
//! which appends the worker arguments.

use clap::Args;
use jm2d_client::{EvaluatorWorker, WorkerArgs};

/// Worker arguments (filled in by the service's supervisor).
#[derive(Debug, Args)]
pub struct EvaluatorArgs {
    #[command(flatten)]
    worker: WorkerArgs,
}

pub fn run(args: EvaluatorArgs) -> anyhow::Result<()> {
    EvaluatorWorker::new(jm2d_sim::service_ctx::build_potential).run(&args.worker)?;
    Ok(())
}
