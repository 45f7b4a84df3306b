//! Starting a service from a controller: spawn `jm2d-service serve --config -` (the config on
//! its stdin) and wait until every worker is ready; shut it down cleanly on drop.

use std::io::Write;
use std::os::unix::process::CommandExt;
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
    #[error("writing the config to {path}: {source}")]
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
/// Makes the child spawned by `cmd` receive `signal` when the spawning *thread* of this process
/// dies, even by SIGKILL, when no `Drop` runs (Linux `PR_SET_PDEATHSIG`); the spawn fails if this
/// process died before the child could arm it.
pub fn die_with_parent(cmd: &mut Command, signal: libc::c_int) {
    let parent = std::process::id();
    // SAFETY: the closure runs in the forked child before exec and calls only
    // async-signal-safe functions (prctl, getppid); it allocates nothing.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, signal) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may have died before the prctl: then nobody would signal.
            if libc::getppid() as u32 != parent {
                return Err(std::io::Error::other("the parent exited during the spawn"));
            }
            Ok(())
        });
    }
}

#[derive(Debug)]
pub struct ServiceProcess {
    child: Option<Child>,
    name: String,
}

impl ServiceProcess {
    /// Starts `program serve --config -`, writes `config` to its stdin and waits (polling the
    /// status at 20 ms during start-up only) until all workers are ready.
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
        Self::start(program, config, ready_timeout, env, false)
    }

    /// [`ServiceProcess::spawn_with_env`] for a service that must not outlive its parent: the
    /// service gets SIGTERM (and shuts down cleanly: workers stopped, shared memory removed)
    /// when the parent dies, even by SIGKILL, when no `Drop` runs (Linux `PR_SET_PDEATHSIG`).
    /// The signal follows the *thread* that spawned the service: call this from a thread that
    /// lives as long as the service should (e.g. `main`).
    pub fn spawn_tied_to_parent(
        program: &Path,
        config: &ServiceConfig,
        ready_timeout: Duration,
        env: &[(&str, &str)],
    ) -> Result<Self, SpawnError> {
        Self::start(program, config, ready_timeout, env, true)
    }

    fn start(
        program: &Path,
        config: &ServiceConfig,
        ready_timeout: Duration,
        env: &[(&str, &str)],
        tied: bool,
    ) -> Result<Self, SpawnError> {
        config.validate()?;
        if Client::connect(&config.service_name).is_ok() {
            return Err(SpawnError::NameInUse(config.service_name.clone()));
        }
        let text = config.to_toml()?;
        let mut cmd = Command::new(program);
        // The service (and, through it, its workers) joins this process's iceoryx2 domain.
        cmd.args(["serve", "--config", "-"])
            .env(crate::ipc::domain::ROOT_ENV, &crate::ipc::domain().root)
            .envs(env.iter().copied())
            .stdin(Stdio::piped());
        if tied {
            die_with_parent(&mut cmd, libc::SIGTERM);
        }
        let mut child = cmd.spawn().map_err(|source| SpawnError::Start {
            program: program.to_path_buf(),
            source,
        })?;
        // The config is far smaller than a pipe buffer: this write does not wait on the child.
        let written = match child.stdin.take() {
            Some(mut stdin) => stdin.write_all(text.as_bytes()),
            None => Err(std::io::Error::other("no stdin pipe")),
        };
        let mut me = Self {
            child: Some(child),
            name: config.service_name.clone(),
        };
        written.map_err(|source| SpawnError::Write {
            path: PathBuf::from("-"),
            source,
        })?;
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
    }
}
