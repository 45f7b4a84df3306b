//! `jm2d._native.ServiceProcess`: start `jm2d-service serve` from Python ([`jm2d_client::ServiceProcess`]).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Duration;

use jm2d_client::ServiceConfig;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyString;

use crate::Jm2dError;

/// A running service child process; `shutdown()` (or leaving its `with` block) stops it
/// cleanly: workers stopped, shared memory removed.
#[pyclass(module = "jm2d._native")]
#[derive(Debug)]
pub struct ServiceProcess {
    inner: Mutex<Option<jm2d_client::ServiceProcess>>,
    name: String,
}

/// A service config from TOML text (a str) or a dict (as JSON): unknown keys refused, validated.
fn parse_config(config: &Bound<'_, PyAny>) -> PyResult<ServiceConfig> {
    let cfg: ServiceConfig = if let Ok(s) = config.downcast::<PyString>() {
        toml::from_str(&s.to_string())
            .map_err(|e| PyValueError::new_err(format!("service config: {e}")))?
    } else {
        let json = config.py().import("json")?;
        let text: String = json.call_method1("dumps", (config,))?.extract()?;
        serde_json::from_str(&text)
            .map_err(|e| PyValueError::new_err(format!("service config: {e}")))?
    };
    cfg.validate()
        .map_err(|e| PyValueError::new_err(format!("service config: {e}")))?;
    Ok(cfg)
}

#[pymethods]
impl ServiceProcess {
    /// Starts `program serve --config -` (program: the `jm2d-service` binary) with `config`
    /// (service.toml text, or a dict of the same keys) and waits until every worker is ready.
    /// `env`: extra environment variables for the service and its workers.
    #[new]
    #[pyo3(signature = (program, config, *, ready_timeout = 60.0, env = None))]
    fn new(
        py: Python<'_>,
        program: PathBuf,
        config: &Bound<'_, PyAny>,
        ready_timeout: f64,
        env: Option<HashMap<String, String>>,
    ) -> PyResult<Self> {
        crate::init_tracing("warn,iceoryx2_bb_loggers=error");
        let cfg = parse_config(config)?;
        if !(ready_timeout.is_finite() && ready_timeout > 0.0) {
            return Err(PyValueError::new_err(format!(
                "`ready_timeout` = {ready_timeout}: must be > 0 seconds"
            )));
        }
        let env: Vec<(String, String)> = env.unwrap_or_default().into_iter().collect();
        let name = cfg.service_name.clone();
        let started = py.allow_threads(move || {
            let env: Vec<(&str, &str)> =
                env.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
            jm2d_client::ServiceProcess::spawn_with_env(
                &program,
                &cfg,
                Duration::from_secs_f64(ready_timeout),
                &env,
            )
        });
        let inner = started.map_err(|e| Jm2dError::new_err(e.to_string()))?;
        Ok(Self {
            inner: Mutex::new(Some(inner)),
            name,
        })
    }

    /// The instance name (connect with `jm2d.Client(name)`).
    #[getter]
    fn name(&self) -> String {
        self.name.clone()
    }

    /// The service's process id (None once stopped).
    #[getter]
    fn pid(&self) -> PyResult<Option<u32>> {
        let g = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("service handle poisoned"))?;
        Ok(g.as_ref().and_then(|s| s.pid()))
    }

    /// Shuts the service down (in-band request, then SIGTERM, then SIGKILL) and waits for it;
    /// returns its exit code (None: killed by a signal, or already stopped).
    #[pyo3(signature = (timeout = 10.0))]
    fn shutdown(&self, py: Python<'_>, timeout: f64) -> PyResult<Option<i32>> {
        let taken = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("service handle poisoned"))?
            .take();
        let Some(s) = taken else { return Ok(None) };
        let t = Duration::from_secs_f64(if timeout.is_finite() && timeout > 0.0 {
            timeout
        } else {
            10.0
        });
        let status = py.allow_threads(move || s.shutdown(t));
        Ok(status.and_then(|s| s.code()))
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    #[pyo3(signature = (*_args))]
    fn __exit__(&self, py: Python<'_>, _args: &Bound<'_, pyo3::types::PyTuple>) -> PyResult<bool> {
        self.shutdown(py, 10.0)?;
        Ok(false)
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        // jm2d_client::ServiceProcess shuts the service down on drop.
        if let Ok(mut g) = self.inner.lock() {
            g.take();
        }
    }
}
