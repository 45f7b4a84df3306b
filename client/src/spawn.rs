//! Starting a service from a controller: spawn `jm2d-service serve --config <file>` and wait until
//! every worker is ready; shut it down cleanly on drop.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use thiserror::Error;
use tracing::{info, warn};

use crate::client::{Client, ClientError};
use crate::config::{ServiceConfig, ServiceConfigError};

/// Failure to start a service.
#[derive(Debug, Error)]
pub enum SpawnError {
    #[error(transparent)]
    Config(#[from] ServiceConfigError),
    #[error("writing the config file {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("starting {program}: {source}")]
    Start {
        program: PathBuf,
        source: std::io::Error,
    },
    #[error("the service exited during start-up with {0}")]
    Exited(ExitStatus),
    #[error("the service was not ready within {0:?} (last error: {1})")]
    Timeout(Duration, String),
    #[error("a service named `{0}` is already running")]
    NameInUse(String),
    /// A worker pool gave up: its worker never started (the message names the command and its
    /// last stderr line). The service is shut down.
    #[error("{0}")]
    WorkerFailed(String),
}

/// Finds a binary of the workspace: `$JM2D_SERVICE_BIN` (for `jm2d-service`), then next to the
/// running executable, then one directory up (test executables live in `target/*/deps`).
pub fn locate_binary(name: &str) -> Option<PathBuf> {
    if name == "jm2d-service"
        && let Some(p) = std::env::var_os("JM2D_SERVICE_BIN")
    {
        return Some(PathBuf::from(p));
    }
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?;
    [dir.join(name), dir.parent()?.join(name)]
        .into_iter()
        .find(|p| p.is_file())
}

/// A running `jm2d-service serve` child process. Dropping it shuts the service down (in-band
/// shutdown request, then SIGTERM, then SIGKILL as last resorts).
#[derive(Debug)]
pub struct ServiceProcess {
    child: Option<Child>,
    name: String,
    config_path: PathBuf,
}

impl ServiceProcess {
    /// Writes `config` to a temporary file, starts `program serve --config <file>` and waits
    /// (polling the status at 20 ms during start-up only) until all workers are ready.
    pub fn spawn(
        program: &Path,
        config: &ServiceConfig,
        ready_timeout: Duration,
    ) -> Result<Self, SpawnError> {
        Self::spawn_with_env(program, config, ready_timeout, &[])
    }

    /// [`ServiceProcess::spawn`] with extra environment variables for the service and its
    /// workers (e.g. `("JM2D_LOG", "warn")` to quiet their logs).
    pub fn spawn_with_env(
        program: &Path,
        config: &ServiceConfig,
        ready_timeout: Duration,
        env: &[(&str, &str)],
    ) -> Result<Self, SpawnError> {
        config.validate()?;
        if Client::connect(&config.service_name).is_ok() {
            return Err(SpawnError::NameInUse(config.service_name.clone()));
        }
        let config_path = std::env::temp_dir().join(format!(
            "jm2d-service-{}-{}.toml",
            config.service_name,
            std::process::id()
        ));
        std::fs::write(&config_path, config.to_toml()?).map_err(|source| SpawnError::Write {
            path: config_path.clone(),
            source,
        })?;
        let child = Command::new(program)
            .arg("serve")
            .arg("--config")
            .arg(&config_path)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .spawn()
            .map_err(|source| SpawnError::Start {
                program: program.to_path_buf(),
                source,
            })?;
        let mut me = Self {
            child: Some(child),
            name: config.service_name.clone(),
            config_path,
        };
        let expected = config.denoiser.workers + config.evaluator.workers;
        let start = Instant::now();
        let mut last;
        loop {
            if let Some(c) = me.child.as_mut()
                && let Ok(Some(status)) = c.try_wait()
            {
                me.child = None;
                return Err(SpawnError::Exited(status));
            }
            match Client::connect(&me.name).and_then(|mut c| c.status(Duration::from_secs(2))) {
                Ok(s) if !s.failures.is_empty() => {
                    return Err(SpawnError::WorkerFailed(s.failures.join("; ")));
                }
                Ok(s) => {
                    let ready = s
                        .workers
                        .iter()
                        .filter(|w| w.state == "idle" || w.state == "busy")
                        .count();
                    if ready == expected && s.x_dim > 0 {
                        info!(name = %me.name, "service ready");
                        return Ok(me);
                    }
                    last = format!("{ready} of {expected} workers ready");
                }
                Err(e) => last = e.to_string(),
            }
            if start.elapsed() > ready_timeout {
                return Err(SpawnError::Timeout(ready_timeout, last));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The instance name (connect with [`Client::connect`]).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A new client connection to this service.
    pub fn connect(&self) -> Result<Client, ClientError> {
        Client::connect(&self.name)
    }

    /// The service's process id.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Shuts the service down and waits for it to exit.
    pub fn shutdown(mut self, timeout: Duration) -> Option<ExitStatus> {
        self.stop(timeout)
    }

    fn wait_exit(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(Some(s)) = child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    fn stop(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        if let Ok(mut c) = Client::connect(&self.name) {
            let _ = c.request_shutdown(Duration::from_secs(2));
        }
        if let Some(s) = Self::wait_exit(&mut child, timeout) {
            return Some(s);
        }
        warn!(name = %self.name, "service did not stop on request: SIGTERM");
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(child.id().to_string())
            .status();
        if let Some(s) = Self::wait_exit(&mut child, Duration::from_secs(3)) {
            return Some(s);
        }
        warn!(name = %self.name, "service did not stop on SIGTERM: SIGKILL");
        let _ = child.kill();
        child.wait().ok()
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        let _ = self.stop(Duration::from_secs(10));
        let _ = std::fs::remove_file(&self.config_path);
    }
}
