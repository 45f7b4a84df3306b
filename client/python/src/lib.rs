//! `jm2d._native`: the Python extension module behind the `jm2d` package. It wraps the Rust
//! client crate (one implementation of the wire protocol and of the worker harness):
//!
//! - [`client::Client`]: `plan` / `submit` / `poll` / `wait` / `status` of [`jm2d_client::Client`],
//!   plans as NumPy arrays, [`jm2d_client::ClientError`] as typed Python exceptions;
//! - [`evaluator::serve_evaluator`]: [`jm2d_client::EvaluatorWorker`] serving a potential written in
//!   Python, on zero-copy NumPy views of the shared-memory job buffers;
//! - [`service::ServiceProcess`]: [`jm2d_client::ServiceProcess`] (start a service from Python);
//! - the demo scenario's context and the versioned context envelope.
//!
//! The pure-Python layer (`python/jm2d/__init__.py`) adds the `Evaluator` base class, the
//! `Plan` dataclass and argument parsing.

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

mod client;
mod evaluator;
mod service;

create_exception!(
    jm2d,
    Jm2dError,
    PyException,
    "Base class of every error of the jm2d package."
);
create_exception!(
    jm2d,
    RejectedError,
    Jm2dError,
    "The service refused the request; the message names the field and the limit."
);
create_exception!(
    jm2d,
    DeadlineError,
    Jm2dError,
    "The deadline passed before the plan was ready."
);
create_exception!(
    jm2d,
    ServiceGoneError,
    Jm2dError,
    "The service went away (or never was there) while a request needed it."
);
create_exception!(
    jm2d,
    NoServiceError,
    ServiceGoneError,
    "No service of that name is running."
);
create_exception!(
    jm2d,
    PlanFailedError,
    Jm2dError,
    "The service accepted the request but could not produce the plan (e.g. a worker's error)."
);

/// The Python exception of a client error, carrying the Rust error's message.
pub(crate) fn client_err(e: jm2d_client::ClientError) -> PyErr {
    use jm2d_client::ClientError as E;
    let msg = e.to_string();
    match e {
        E::NoService { .. } => NoServiceError::new_err(msg),
        E::DeadlinePassed => DeadlineError::new_err(msg),
        E::Rejected { .. } => RejectedError::new_err(msg),
        E::Failed { .. } => PlanFailedError::new_err(msg),
        E::ServiceGone => ServiceGoneError::new_err(msg),
        _ => Jm2dError::new_err(msg),
    }
}

/// The context bytes of the built-in demo potential (what `jm2d-service demo-evaluator` serves):
/// `encode_context(1, DemoContext { .. })`.
#[pyfunction]
#[pyo3(signature = (*, x_dim, k_dim, target, lambda_, k_max, x_limit))]
fn demo_context<'py>(
    py: Python<'py>,
    x_dim: usize,
    k_dim: usize,
    target: f32,
    lambda_: f64,
    k_max: f32,
    x_limit: f32,
) -> PyResult<Bound<'py, PyBytes>> {
    let ctx = jm2d_client::demo::DemoContext {
        x_dim,
        k_dim,
        target,
        lambda: lambda_,
        k_max,
        x_limit,
    };
    let bytes = ctx
        .encode()
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(PyBytes::new(py, &bytes))
}

/// Decodes demo context bytes into a dict (`x_dim`, `k_dim`, `target`, `lambda_`, `k_max`,
/// `x_limit`); raises `ValueError` naming what is wrong (magic, version, `lambda`).
#[pyfunction]
fn decode_demo_context<'py>(
    py: Python<'py>,
    context: &[u8],
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let p = jm2d_client::demo::DemoPotential::from_context(context)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let d = pyo3::types::PyDict::new(py);
    d.set_item("x_dim", p.ctx.x_dim)?;
    d.set_item("k_dim", p.ctx.k_dim)?;
    d.set_item("target", p.ctx.target)?;
    d.set_item("lambda_", p.ctx.lambda)?;
    d.set_item("k_max", p.ctx.k_max)?;
    d.set_item("x_limit", p.ctx.x_limit)?;
    Ok(d)
}

/// Wraps `body` (any bytes: JSON, msgpack, …) in the versioned scenario-context envelope
/// (magic `JM2C`, little-endian u32 `version`, body) that plan orders carry and the sampler
/// passes to evaluators without looking inside.
#[pyfunction]
fn encode_context<'py>(py: Python<'py>, version: u32, body: &[u8]) -> Bound<'py, PyBytes> {
    let mut out = b"JM2C".to_vec();
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(body);
    PyBytes::new(py, &out)
}

/// The body of a context written by `encode_context(version, body)`; raises `ValueError` on a
/// missing magic or another version.
#[pyfunction]
fn decode_context<'py>(
    py: Python<'py>,
    version: u32,
    context: &[u8],
) -> PyResult<Bound<'py, PyBytes>> {
    if context.len() < 8 || &context[..4] != b"JM2C" {
        return Err(PyValueError::new_err(
            "not a JM2D scenario context (magic `JM2C` missing)",
        ));
    }
    let mut v = [0u8; 4];
    v.copy_from_slice(&context[4..8]);
    let got = u32::from_le_bytes(v);
    if got != version {
        return Err(PyValueError::new_err(format!(
            "context schema version {got}, this evaluator reads version {version}"
        )));
    }
    Ok(PyBytes::new(py, &context[8..]))
}

/// Logs of the Rust side go to stderr, filtered by `JM2D_LOG` (as in the Rust binaries).
fn init_tracing(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("JM2D_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("Jm2dError", py.get_type::<Jm2dError>())?;
    m.add("RejectedError", py.get_type::<RejectedError>())?;
    m.add("DeadlineError", py.get_type::<DeadlineError>())?;
    m.add("ServiceGoneError", py.get_type::<ServiceGoneError>())?;
    m.add("NoServiceError", py.get_type::<NoServiceError>())?;
    m.add("PlanFailedError", py.get_type::<PlanFailedError>())?;
    m.add_class::<client::Client>()?;
    m.add_class::<service::ServiceProcess>()?;
    m.add_class::<evaluator::ShmLease>()?;
    m.add_function(wrap_pyfunction!(evaluator::serve_evaluator, m)?)?;
    m.add_function(wrap_pyfunction!(evaluator::bench_harness, m)?)?;
    m.add_function(wrap_pyfunction!(demo_context, m)?)?;
    m.add_function(wrap_pyfunction!(decode_demo_context, m)?)?;
    m.add_function(wrap_pyfunction!(encode_context, m)?)?;
    m.add_function(wrap_pyfunction!(decode_context, m)?)?;
    m.add("PROTOCOL_VERSION", jm2d_client::proto::PROTOCOL_VERSION)?;
    Ok(())
}
