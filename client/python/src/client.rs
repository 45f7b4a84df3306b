//! `jm2d._native.Client`: [`jm2d_client::Client`] for Python.

use std::time::{Duration, Instant};

use jm2d_client::{PlanOrder, Ticket};
use jm2d_shared::{Jm2dConfig, Plan, PlanRequest, RepairKind};
use numpy::{AllowTypeChange, PyArray1, PyArrayLike1, PyArrayMethods};
use pyo3::exceptions::{PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};

use crate::client_err;

/// Runs `f` with the GIL released although it uses a `!Send` value.
///
/// `Python::allow_threads` asks for `Send` because, in general, a closure could hand its
/// captures to another thread; it runs `f` itself synchronously on the calling thread. The iceoryx2
/// ports inside [`jm2d_client::Client`] are `!Send` because they must stay on the thread that
/// created them, and they do: this wrapper only lets them through `allow_threads`, whose closure
/// runs (and returns) on the same thread.
#[derive(Debug)]
struct SameThread<T>(T);
// SAFETY: see above; the value is only used inside `allow_threads` on the owning thread.
unsafe impl<T> Send for SameThread<T> {}

impl<T> SameThread<T> {
    fn get(&mut self) -> &mut T {
        &mut self.0
    }
}

fn after(seconds: f64, field: &str) -> PyResult<Instant> {
    if !(0.0..1e9).contains(&seconds) {
        return Err(PyValueError::new_err(format!(
            "`{field}` = {seconds}: must be a finite number of seconds >= 0"
        )));
    }
    Ok(Instant::now() + Duration::from_secs_f64(seconds))
}

/// A sampler config from a dict (or its JSON text): unknown keys are refused naming the key.
fn parse_config(config: &Bound<'_, PyAny>) -> PyResult<Jm2dConfig> {
    let text: String = if let Ok(s) = config.downcast::<PyString>() {
        s.to_string()
    } else {
        let json = config.py().import("json")?;
        json.call_method1("dumps", (config,))?.extract()?
    };
    let cfg: Jm2dConfig = serde_json::from_str(&text)
        .map_err(|e| PyValueError::new_err(format!("sampler `config`: {e}")))?;
    Ok(cfg)
}

fn repair_name(r: RepairKind) -> &'static str {
    match r {
        RepairKind::None => "none",
        RepairKind::BestK => "best_k",
        RepairKind::BestPair => "best_pair",
        RepairKind::Failed => "failed",
    }
}

/// A plan as a dict of NumPy arrays (the Python layer wraps it in `jm2d.Plan`).
fn plan_dict<'py>(py: Python<'py>, plan: Plan) -> PyResult<Bound<'py, PyDict>> {
    let b = plan.particles();
    let d = PyDict::new(py);
    d.set_item(
        "x",
        PyArray1::from_vec(py, plan.x).reshape([b, plan.x_dim])?,
    )?;
    d.set_item(
        "k",
        PyArray1::from_vec(py, plan.k).reshape([b, plan.k_dim])?,
    )?;
    d.set_item("log_weight", PyArray1::from_vec(py, plan.log_weight))?;
    let repair: Vec<&str> = plan.repair.iter().map(|r| repair_name(*r)).collect();
    d.set_item("repair", PyList::new(py, repair)?)?;
    let steps = PyDict::new(py);
    let col = |f: &dyn Fn(&jm2d_shared::sampler::StepDiagnostics) -> f64| {
        plan.steps.iter().map(f).collect::<Vec<f64>>()
    };
    steps.set_item(
        "step",
        PyArray1::from_vec(
            py,
            plan.steps.iter().map(|s| s.step as u64).collect::<Vec<_>>(),
        ),
    )?;
    steps.set_item("ess_mean", PyArray1::from_vec(py, col(&|s| s.ess_mean)))?;
    steps.set_item("ess_min", PyArray1::from_vec(py, col(&|s| s.ess_min)))?;
    steps.set_item(
        "feasible_share",
        PyArray1::from_vec(py, col(&|s| s.feasible_share)),
    )?;
    steps.set_item(
        "fallback_particles",
        PyArray1::from_vec(
            py,
            plan.steps
                .iter()
                .map(|s| s.fallback_particles as u64)
                .collect::<Vec<_>>(),
        ),
    )?;
    d.set_item("steps", steps)?;
    d.set_item("x_dim", plan.x_dim)?;
    d.set_item("k_dim", plan.k_dim)?;
    Ok(d)
}

/// A connection to a running JM2D service. Bound to the thread that created it.
#[pyclass(unsendable, module = "jm2d._native")]
#[derive(Debug)]
pub struct Client {
    inner: SameThread<jm2d_client::Client>,
}

impl Client {
    #[allow(clippy::too_many_arguments)]
    fn order(
        seed: u64,
        particles: usize,
        k_dim: usize,
        context: &[u8],
        cond: Option<PyArrayLike1<'_, f32, AllowTypeChange>>,
        config: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PlanOrder> {
        let cond = match cond {
            Some(c) => c.as_array().iter().copied().collect(),
            None => Vec::new(),
        };
        let mut order = PlanOrder::new(
            PlanRequest {
                seed,
                particles,
                cond,
            },
            k_dim,
            context.to_vec(),
        );
        if let Some(c) = config {
            order = order.with_config(parse_config(c)?);
        }
        Ok(order)
    }

    /// Waits for `ticket` in slices of at most 100 ms with the GIL released, so that other
    /// Python threads run and Ctrl-C (KeyboardInterrupt) is seen between slices.
    fn wait_ticket(
        &mut self,
        py: Python<'_>,
        ticket: Ticket,
        until: Option<Instant>,
    ) -> PyResult<Plan> {
        loop {
            if let Some(plan) = self.inner.get().poll(ticket).map_err(client_err)? {
                return Ok(plan);
            }
            let slice = match until {
                Some(u) => {
                    let left = u.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        let _ = self.inner.get().cancel(ticket);
                        return Err(client_err(jm2d_client::ClientError::DeadlinePassed));
                    }
                    left.min(Duration::from_millis(100))
                }
                None => Duration::from_millis(100),
            };
            let mut inner = SameThread(&mut self.inner);
            py.allow_threads(move || inner.get().get().wait_for_replies(slice))
                .map_err(client_err)?;
            if let Err(e) = py.check_signals() {
                let _ = self.inner.get().cancel(ticket);
                return Err(e);
            }
        }
    }
}

#[pymethods]
impl Client {
    /// Connects to the service `service_name` (its `service_name` in service.toml); raises
    /// `NoServiceError` when none is running.
    #[new]
    fn new(py: Python<'_>, service_name: &str) -> PyResult<Self> {
        crate::init_tracing("warn,iceoryx2_bb_loggers=error");
        let _ = py;
        let inner = jm2d_client::Client::connect(service_name).map_err(client_err)?;
        Ok(Self {
            inner: SameThread(inner),
        })
    }

    #[getter]
    fn service_name(&mut self) -> String {
        self.inner.get().service_name().to_string()
    }

    /// Blocking plan: submits the order and waits until the plan arrives or `timeout` seconds
    /// pass (the deadline travels with the order: the service stops working on it too).
    #[pyo3(signature = (*, seed, k_dim, context, particles = 1, cond = None, config = None, timeout = 10.0))]
    #[allow(clippy::too_many_arguments)]
    fn plan<'py>(
        &mut self,
        py: Python<'py>,
        seed: u64,
        k_dim: usize,
        context: &[u8],
        particles: usize,
        cond: Option<PyArrayLike1<'py, f32, AllowTypeChange>>,
        config: Option<&Bound<'py, PyAny>>,
        timeout: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let deadline = after(timeout, "timeout")?;
        let order = Self::order(seed, particles, k_dim, context, cond, config)?;
        let t = self
            .inner
            .get()
            .submit(order, Some(deadline))
            .map_err(client_err)?;
        let plan = self.wait_ticket(py, t, Some(deadline))?;
        plan_dict(py, plan)
    }

    /// Submits an order without waiting; returns a ticket for `poll` / `wait`. `timeout`
    /// (seconds, optional) becomes the order's deadline.
    #[pyo3(signature = (*, seed, k_dim, context, particles = 1, cond = None, config = None, timeout = None))]
    #[allow(clippy::too_many_arguments)]
    fn submit<'py>(
        &mut self,
        seed: u64,
        k_dim: usize,
        context: &[u8],
        particles: usize,
        cond: Option<PyArrayLike1<'py, f32, AllowTypeChange>>,
        config: Option<&Bound<'py, PyAny>>,
        timeout: Option<f64>,
    ) -> PyResult<u64> {
        let deadline = timeout.map(|t| after(t, "timeout")).transpose()?;
        let order = Self::order(seed, particles, k_dim, context, cond, config)?;
        let t = self
            .inner
            .get()
            .submit(order, deadline)
            .map_err(client_err)?;
        Ok(t.0)
    }

    /// Non-blocking: the plan of `ticket` if it is ready, else None. Raises the request's error
    /// (`DeadlineError`, `RejectedError`, `PlanFailedError`, …) once it has one.
    fn poll<'py>(&mut self, py: Python<'py>, ticket: u64) -> PyResult<Option<Bound<'py, PyDict>>> {
        match self.inner.get().poll(Ticket(ticket)).map_err(client_err)? {
            Some(p) => Ok(Some(plan_dict(py, p)?)),
            None => Ok(None),
        }
    }

    /// Blocks (GIL released) until the plan of `ticket` arrives, its deadline passes, or
    /// `timeout` seconds pass (then `DeadlineError`, and the ticket is given up).
    #[pyo3(signature = (ticket, timeout = None))]
    fn wait<'py>(
        &mut self,
        py: Python<'py>,
        ticket: u64,
        timeout: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let until = timeout.map(|t| after(t, "timeout")).transpose()?;
        let plan = self.wait_ticket(py, Ticket(ticket), until)?;
        plan_dict(py, plan)
    }

    /// Gives up on `ticket` (the service stops working on it at its next job boundary).
    fn cancel(&mut self, ticket: u64) -> PyResult<()> {
        self.inner
            .get()
            .cancel(Ticket(ticket))
            .map_err(|e| PyKeyError::new_err(e.to_string()))
    }

    /// Requests outstanding on this client.
    fn outstanding(&mut self) -> usize {
        self.inner.get().outstanding()
    }

    /// The service's status report (workers, their pids, states and restarts; requests in
    /// flight; stage totals) as a dict, the JSON of `jm2d-service status --json`.
    #[pyo3(signature = (timeout = 5.0))]
    fn status<'py>(&mut self, py: Python<'py>, timeout: f64) -> PyResult<Bound<'py, PyAny>> {
        let _ = after(timeout, "timeout")?;
        let d = Duration::from_secs_f64(timeout);
        let mut inner = SameThread(&mut self.inner);
        let s = py
            .allow_threads(move || inner.get().get().status(d))
            .map_err(client_err)?;
        let text = serde_json::to_string(&s).map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    /// Asks the service to shut down (workers stopped, shared memory removed).
    #[pyo3(signature = (timeout = 5.0))]
    fn request_shutdown(&mut self, py: Python<'_>, timeout: f64) -> PyResult<()> {
        let _ = after(timeout, "timeout")?;
        let d = Duration::from_secs_f64(timeout);
        let mut inner = SameThread(&mut self.inner);
        py.allow_threads(move || inner.get().get().request_shutdown(d))
            .map_err(client_err)
    }
}
