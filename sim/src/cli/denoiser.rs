//! `jm2d-sim denoiser-worker`: the denoiser worker the sim starts for the JM2D service. It loads
//! models with the service's own loader (`jm2d_service::model::load_denoiser`: .safetensors
//! networks, GMM .toml/.json) and adds the wrappers scenarios need (Avoiding's Diffuser-style
//! inpainting of the current state).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use jm2d_avoiding::plan::{COND_COORDS, Inpainting};
use jm2d_client::{DenoiserWorker, WorkerArgs};
use jm2d_shared::Denoiser;

/// Options (the service's supervisor appends the worker arguments).
#[derive(Debug, Args)]
pub struct DenoiserArgs {
    /// Planner model file (.safetensors network, or an exact GMM .toml/.json).
    #[arg(long)]
    model: PathBuf,
    /// Wrap the model in Avoiding's inpainting of the current state (condition = the state).
    #[arg(long)]
    inpaint_avoiding: bool,
    #[command(flatten)]
    worker: WorkerArgs,
}

pub fn run(a: DenoiserArgs) -> anyhow::Result<()> {
    let model = jm2d_service::model::load_denoiser(&a.model)
        .with_context(|| format!("loading {}", a.model.display()))?;
    let denoiser: Box<dyn Denoiser> = if a.inpaint_avoiding {
        Box::new(Inpainting::new(model, COND_COORDS.to_vec())?)
    } else {
        Box::new(model)
    };
    DenoiserWorker::new(denoiser).run(&a.worker)?;
    Ok(())
}
