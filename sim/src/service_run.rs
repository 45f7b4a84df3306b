//! Starting the JM2D service from the sim, with the sim's evaluator and a given planner model.

use std::path::{Path, PathBuf};
use std::time::Duration;

use jm2d_client::{PoolConfig, ServiceConfig, ServiceProcess, locate_binary};
use jm2d_shared::Jm2dConfig;

/// Errors of starting the service from the sim.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(
        "cannot find the `{0}` binary next to this executable; build it with `cargo build --release --bins`"
    )]
    Binary(&'static str),
    #[error(transparent)]
    Spawn(#[from] jm2d_client::SpawnError),
}

/// Settings of a service the sim starts for itself.
#[derive(Debug, Clone)]
pub struct SimService {
    /// Unique instance name (so parallel runs do not collide).
    pub name: String,
    /// Planner model file the denoiser workers serve (.safetensors, or a GMM .toml/.json).
    pub model: PathBuf,
    /// Extra flags of `jm2d-sim denoiser-worker`, e.g. `--inpaint-avoiding` (see `--help`).
    pub denoiser_flags: Vec<String>,
    pub denoisers: usize,
    pub evaluators: usize,
    pub sampler: Jm2dConfig,
}

impl SimService {
    /// Spawns `jm2d-service serve` with `jm2d-sim denoiser-worker` and `jm2d-sim evaluator`
    /// workers; dropping the handle stops it.
    pub fn start(&self) -> Result<ServiceProcess, StartError> {
        let service = locate_binary("jm2d-service").ok_or(StartError::Binary("jm2d-service"))?;
        let sim = std::env::current_exe().map_err(|_| StartError::Binary("jm2d-sim"))?;
        let config = ServiceConfig {
            service_name: self.name.clone(),
            sampler: self.sampler.clone(),
            denoiser: PoolConfig {
                workers: self.denoisers,
                // The sim's own worker: the service's model loader plus the sim's wrappers.
                command: [path_arg(&sim), "denoiser-worker".into()]
                    .into_iter()
                    .chain(self.denoiser_flags.iter().cloned())
                    .chain(["--model".into(), path_arg(&self.model)])
                    .collect(),
            },
            evaluator: PoolConfig {
                workers: self.evaluators,
                command: vec![path_arg(&sim), "evaluator".into()],
            },
            ..ServiceConfig::default()
        };
        // The service logs at info by default; keep the sim's output readable unless asked.
        let log = std::env::var("JM2D_LOG").unwrap_or_else(|_| "error".into());
        // `--via-service`: the service and its workers must not outlive the sim, even killed.
        Ok(ServiceProcess::spawn_tied_to_parent(
            &service,
            &config,
            Duration::from_secs(60),
            &[("JM2D_LOG", &log)],
        )?)
    }
}

fn path_arg(p: &Path) -> String {
    std::fs::canonicalize(p)
        .unwrap_or_else(|_| p.to_path_buf())
        .display()
        .to_string()
}

/// A service instance name unique to this process and purpose.
pub fn unique_name(purpose: &str) -> String {
    format!("sim-{purpose}-{}", std::process::id())
}
