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
    let is_network = a.model.extension().is_some_and(|e| e == "safetensors");
    let denoiser: Box<dyn Denoiser> = if a.inpaint_avoiding && is_network {
        // A trained planner may take s_0's lag as its condition: the wrapper needs its
        // normalisation, so load it as a network.
        let model = jm2d_network::load_denoiser(&a.model)
            .with_context(|| format!("loading {}", a.model.display()))?;
        Box::new(super::avoiding::planner_denoiser(model)?.0)
    } else {
        let model = jm2d_service::model::load_denoiser(&a.model)
            .with_context(|| format!("loading {}", a.model.display()))?;
        if a.inpaint_avoiding {
            Box::new(Inpainting::new(model, COND_COORDS.to_vec())?)
        } else {
            model
        }
    };
    DenoiserWorker::new(denoiser).run(&a.worker)?;
    Ok(())
}
