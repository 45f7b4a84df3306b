//! `jm2d-sim denoiser-worker`: a denoiser worker for the JM2D service serving a sim planner that
//! needs scenario-side wrapping (Avoiding's Diffuser-style inpainting of the current state).
//! Plain planners are served by `jm2d-service denoiser-worker` itself.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use jm2d_avoiding::plan::{COND_COORDS, Inpainting};
use jm2d_client::{DenoiserWorker, WorkerArgs};
use jm2d_network::MlpDenoiser;
use jm2d_shared::Denoiser;

/// Options (the service's supervisor appends the worker arguments).
#[derive(Debug, Args)]
pub struct DenoiserArgs {
    /// Planner model file (.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Wrap the model in Avoiding's inpainting of the current state (condition = the state).
    #[arg(long)]
    inpaint_avoiding: bool,
    #[command(flatten)]
    worker: WorkerArgs,
}

pub fn run(a: DenoiserArgs) -> anyhow::Result<()> {
    let model =
        MlpDenoiser::load(&a.model).with_context(|| format!("loading {}", a.model.display()))?;
    let denoiser: Box<dyn Denoiser> = if a.inpaint_avoiding {
        Box::new(Inpainting::new(model, COND_COORDS.to_vec())?)
    } else {
        Box::new(model)
    };
    DenoiserWorker::new(denoiser).run(&a.worker)?;
    Ok(())
}
