//! `service.toml`: the configuration of one sampler service instance (unknown keys rejected,
//! every default explicit). It lives in the client crate so that a controller can build one and
//! start the service with [`crate::ServiceProcess`].

use std::path::{Path, PathBuf};

use jm2d_shared::Jm2dConfig;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A worker pool: how many processes, and the command line that starts one.
///
/// The supervisor appends `--service-name <name> --worker-index <i> --max-request-bytes <n>`
/// to `command`; `{exe}` in `command` is replaced by the path of the running `jm2d-service`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoolConfig {
    /// Number of worker processes.
    pub workers: usize,
    /// Program and leading arguments of each worker.
    pub command: Vec<String>,
}

/// Upper bounds on what a request (and so every job message) may ask for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub max_particles: usize,
    /// Upper bound on `n_chains` (N) and on `chain_block`.
    pub max_chains: usize,
    /// Upper bound on `n_k` (N_K).
    pub max_n_k: usize,
    /// Upper bound on `steps` (I).
    pub max_steps: usize,
    /// Upper bound on x_dim, k_dim and cond_dim.
    pub max_dim: usize,
    pub max_context_bytes: usize,
    /// Upper bound on one job's request payload, in bytes.
    pub max_request_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_particles: 256,
            max_chains: 4096,
            max_n_k: 4096,
            max_steps: 1000,
            max_dim: 4096,
            max_context_bytes: 1 << 20,
            max_request_bytes: 64 << 20,
        }
    }
}

/// The whole `service.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Instance name: every iceoryx2 service of this instance lives under `jm2d/{service_name}/`.
    pub service_name: String,
    /// Plan requests sampled at the same time (one on the dispatcher thread itself, the others
    /// on a sampler thread each); more wait in a queue.
    pub max_in_flight: usize,
    /// Controller processes that may be connected at once.
    pub max_clients: usize,
    /// Requests one client may have outstanding at once.
    pub max_requests_per_client: usize,
    /// Defaults of a request that brings no sampler config. `chain_block` sets the job size.
    pub sampler: Jm2dConfig,
    /// Denoiser workers. Default: one per core ([`default_denoisers`]), `{exe} denoiser-worker`
    /// (add `--model <file>`).
    pub denoiser: PoolConfig,
    /// Potential evaluators. Default: one per two cores ([`default_evaluators`]),
    /// `{exe} demo-evaluator` (the built-in test potential).
    pub evaluator: PoolConfig,
    pub limits: Limits,
    /// A job running longer than this is presumed hung: its worker is killed and restarted and
    /// the job re-dispatched.
    pub job_timeout_ms: u64,
    /// A job whose worker died this many times fails its request.
    pub max_job_attempts: u32,
    /// Time a worker may take from spawn to ready before it is killed and started again.
    pub worker_start_timeout_ms: u64,
    /// A worker that fails to start (exits or times out before it is ready) this many times in
    /// a row marks its pool failed: requests then fail at once with the worker's command and
    /// last stderr line instead of waiting for a worker that never comes. Restarts in between
    /// back off exponentially (100 ms, 200 ms, … up to 5 s).
    pub max_start_failures: u32,
    /// How long (µs) the dispatcher, the sampler threads and the workers poll for the next
    /// message before they block (see [`crate::ipc::SpinPoll`]: waking an idle CPU costs ~80 µs
    /// on the VMs measured). 0: block at once (no polling; for machines shared with other work).
    pub poll_spin_us: u64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            service_name: "default".into(),
            max_in_flight: 2,
            max_clients: 16,
            max_requests_per_client: 4,
            sampler: Jm2dConfig::default(),
            denoiser: PoolConfig {
                workers: default_denoisers(),
                command: vec!["{exe}".into(), "denoiser-worker".into()],
            },
            evaluator: PoolConfig {
                workers: default_evaluators(),
                command: vec!["{exe}".into(), "demo-evaluator".into()],
            },
            limits: Limits::default(),
            job_timeout_ms: 120_000,
            max_job_attempts: 3,
            worker_start_timeout_ms: 30_000,
            max_start_failures: 5,
            poll_spin_us: crate::ipc::SpinPoll::DEFAULT_US,
        }
    }
}

/// The machine's available parallelism (1 if unknown).
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Default denoiser pool: one worker per core (denoising is the bulk of a plan's compute).
pub fn default_denoisers() -> usize {
    available_cores()
}

/// Default evaluator pool: one worker per two cores, at least one (pair scoring is lighter and
/// runs interleaved with denoising on the same cores).
pub fn default_evaluators() -> usize {
    (available_cores() / 2).max(1)
}

impl Default for PoolConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            command: Vec::new(),
        }
    }
}

/// A `service.toml` that cannot be used; names the field.
#[derive(Debug, Error)]
pub enum ServiceConfigError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("parsing {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("`{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
}

impl ServiceConfig {
    /// Reads and validates a TOML file; `-` reads the TOML from stdin (how [`crate::ServiceProcess`]
    /// passes it, so that no file is left behind when its parent dies).
    pub fn load(path: &Path) -> Result<Self, ServiceConfigError> {
        let read = if path == Path::new("-") {
            std::io::read_to_string(std::io::stdin())
        } else {
            std::fs::read_to_string(path)
        };
        let text = read.map_err(|source| ServiceConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let cfg: Self = toml::from_str(&text).map_err(|e| ServiceConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The TOML text of this configuration.
    pub fn to_toml(&self) -> Result<String, ServiceConfigError> {
        toml::to_string_pretty(self).map_err(|e| ServiceConfigError::Invalid {
            field: "(all)",
            reason: e.to_string(),
        })
    }

    /// Checks every field; the error names the field and the limit.
    pub fn validate(&self) -> Result<(), ServiceConfigError> {
        let bad = |field, reason: String| Err(ServiceConfigError::Invalid { field, reason });
        let name_ok = !self.service_name.is_empty()
            && self.service_name.len() <= 64
            && self
                .service_name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return bad(
                "service_name",
                format!(
                    "`{}` must be 1..=64 characters of [A-Za-z0-9_-]",
                    self.service_name
                ),
            );
        }
        for (field, v, max) in [
            ("max_in_flight", self.max_in_flight, 64),
            ("max_clients", self.max_clients, 256),
            ("max_requests_per_client", self.max_requests_per_client, 64),
            ("denoiser.workers", self.denoiser.workers, 256),
            ("evaluator.workers", self.evaluator.workers, 256),
        ] {
            if v == 0 || v > max {
                return bad(field, format!("{v} is outside [1, {max}]"));
            }
        }
        if self.denoiser.command.is_empty() {
            return bad("denoiser.command", "must name a program".into());
        }
        if self.evaluator.command.is_empty() {
            return bad("evaluator.command", "must name a program".into());
        }
        if self.max_job_attempts == 0 {
            return bad("max_job_attempts", "must be at least 1".into());
        }
        if self.max_start_failures == 0 {
            return bad("max_start_failures", "must be at least 1".into());
        }
        if self.poll_spin_us > crate::ipc::SpinPoll::MAX_US {
            return bad(
                "poll_spin_us",
                format!(
                    "{} is over the limit of {} µs",
                    self.poll_spin_us,
                    crate::ipc::SpinPoll::MAX_US
                ),
            );
        }
        if self.job_timeout_ms == 0 {
            return bad("job_timeout_ms", "must be at least 1".into());
        }
        self.sampler
            .validate()
            .map_err(|e| ServiceConfigError::Invalid {
                field: "sampler",
                reason: e.to_string(),
            })?;
        let l = &self.limits;
        for (field, v) in [
            ("limits.max_particles", l.max_particles),
            ("limits.max_chains", l.max_chains),
            ("limits.max_n_k", l.max_n_k),
            ("limits.max_steps", l.max_steps),
            ("limits.max_dim", l.max_dim),
            ("limits.max_request_bytes", l.max_request_bytes),
        ] {
            if v == 0 {
                return bad(field, "must be at least 1".into());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_toml_and_unknown_keys_are_rejected() {
        let cfg = ServiceConfig::default();
        let text = cfg.to_toml().unwrap();
        let back: ServiceConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
        let err = toml::from_str::<ServiceConfig>("service_nmae = \"x\"").unwrap_err();
        assert!(err.to_string().contains("service_nmae"), "{err}");
        let err = toml::from_str::<ServiceConfig>("[denoiser]\nworkerz = 2").unwrap_err();
        assert!(err.to_string().contains("workerz"), "{err}");
    }

    #[test]
    fn validation_names_the_field() {
        let over = ServiceConfig {
            poll_spin_us: crate::ipc::SpinPoll::MAX_US + 1,
            ..Default::default()
        };
        let e = over.validate().unwrap_err().to_string();
        assert!(e.contains("poll_spin_us") && e.contains("100000"), "{e}");
        let off = ServiceConfig {
            poll_spin_us: 0,
            ..Default::default()
        };
        assert!(off.validate().is_ok());
        let cfg = ServiceConfig {
            max_in_flight: 0,
            ..Default::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("max_in_flight")
        );
        let cfg = ServiceConfig {
            service_name: "a/b".into(),
            ..Default::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("service_name")
        );
    }
}
