//! A potential written in Python, served by [`jm2d_client::EvaluatorWorker`] (the same worker loop,
//! job protocol, validation and error replies as a Rust evaluator).
//!
//! Mapping onto the Rust harness:
//! - the [`PotentialFactory`] is a Python callable `bind(context: bytes) -> (x_dim, k_dim, call)`
//!   (the `jm2d.Evaluator` class: one instance per scenario context, cached by the worker like any
//!   potential);
//! - [`Potential::log_weights`] takes the GIL and calls `call(xs, ks, out)` with NumPy views of
//!   the job's shared-memory rows (`xs` nx × x_dim and `ks` nk × k_dim float32, read-only) and of
//!   the loaned reply (`out` nx × nk float64, writable): nothing is copied in or out;
//! - the worker waits on iceoryx2 with the GIL released;
//! - an exception becomes the job's error reply (`potential failed: ValueError: …`, so the request
//!   fails with that message) and, by default, the worker then exits so the supervisor starts a
//!   fresh interpreter ([`PotentialFactory::fatal`]).
//!
//! Soundness of the views: they are valid only during the call. All three share one base object,
//! a fresh [`ShmLease`]; every NumPy view derived from them (slices, transposes, `np.asarray`)
//! keeps that base alive. After the call the lease must be referenced by nobody but us; if the
//! Python code kept any view, the worker prints why and exits at once, holding the GIL, before the
//! shared memory is handed back (no Python code can read it after that).

use std::ffi::c_void;
use std::sync::Mutex;
use std::time::Instant;

use jm2d_client::{EvaluatorWorker, PotentialFactory, WorkerArgs, WorkerError};
use jm2d_shared::{Potential, PotentialError};
use numpy::npyffi::{
    self, NPY_ARRAY_ALIGNED, NPY_ARRAY_C_CONTIGUOUS, NPY_ARRAY_WRITEABLE, npy_intp,
};
use numpy::{Element, PY_ARRAY_API, PyArrayDescrMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use tracing::{error, warn};

/// The base object of one call's shared-memory views (see the module docs). Not constructible
/// from Python.
#[pyclass(frozen, module = "jm2d._native")]
#[derive(Debug)]
pub struct ShmLease;

/// Exit status of a worker whose Python code kept a view of shared memory past the call.
const EXIT_KEPT_VIEW: i32 = 70;

/// A 2-D C-contiguous NumPy array over `ptr` whose base is `lease`.
///
/// # Safety
/// `ptr` must point to `rows * cols` valid, aligned `T`s that stay valid (and, if `writable`,
/// exclusively ours) for as long as the returned array or any view of it is alive. The caller
/// checks that through `lease`'s reference count before the memory goes away.
unsafe fn view<'py, T: Element>(
    py: Python<'py>,
    lease: &Bound<'py, ShmLease>,
    ptr: *const T,
    rows: usize,
    cols: usize,
    writable: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let mut dims = [rows as npy_intp, cols as npy_intp];
    let mut flags = NPY_ARRAY_C_CONTIGUOUS | NPY_ARRAY_ALIGNED;
    if writable {
        flags |= NPY_ARRAY_WRITEABLE;
    }
    // SAFETY: NumPy's C API with a descriptor of T, 2 dims, C strides (null) and the caller's
    // data pointer; SetBaseObject steals the lease reference we pass (into_ptr).
    unsafe {
        let arr = PY_ARRAY_API.PyArray_NewFromDescr(
            py,
            PY_ARRAY_API.get_type_object(py, npyffi::NpyTypes::PyArray_Type),
            T::get_dtype(py).into_dtype_ptr(),
            2,
            dims.as_mut_ptr(),
            std::ptr::null_mut(),
            ptr as *mut c_void,
            flags,
            std::ptr::null_mut(),
        );
        if arr.is_null() {
            return Err(PyErr::fetch(py));
        }
        let arr = Bound::from_owned_ptr(py, arr);
        if PY_ARRAY_API.PyArray_SetBaseObject(
            py,
            arr.as_ptr() as *mut npyffi::PyArrayObject,
            lease.clone().into_any().into_ptr(),
        ) != 0
        {
            return Err(PyErr::fetch(py));
        }
        Ok(arr)
    }
}

/// `ExceptionType: message`, the text a failed job carries (the reply keeps 384 bytes).
fn describe(py: Python<'_>, e: &PyErr) -> String {
    let name = e
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "Exception".into());
    let msg = e.value(py).str().map(|s| s.to_string()).unwrap_or_default();
    if msg.is_empty() {
        name
    } else {
        format!("{name}: {msg}")
    }
}

/// After a call: exits the process if Python code still holds a view of the shared memory.
fn check_released(py: Python<'_>, lease: &Bound<'_, ShmLease>) {
    if lease.get_refcnt() == 1 {
        return;
    }
    // A reference cycle (e.g. a frame kept by a traceback) may hold the views: collect once.
    if let Ok(gc) = py.import("gc") {
        let _ = gc.call_method0("collect");
    }
    if lease.get_refcnt() == 1 {
        return;
    }
    let msg = "jm2d evaluator: log_weights kept a NumPy view of the shared-memory buffers \
               (xs, ks or out, or a slice of them) beyond the call; they are valid only during the \
               call (copy with np.array(xs) to keep data). The worker exits now, before that \
               memory is handed back.";
    error!("{msg}");
    eprintln!("{msg}");
    // Exit while holding the GIL: no Python thread runs again in this process.
    std::process::exit(EXIT_KEPT_VIEW);
}

/// One scenario context's potential: the Python `call(xs, ks, out)` and its widths.
struct PyPotential {
    call: Py<PyAny>,
    x_dim: usize,
    k_dim: usize,
    /// Shared with the factory: set on an exception when the worker must be replaced.
    fatal: std::sync::Arc<Mutex<Option<String>>>,
    restart_on_exception: bool,
}

impl PyPotential {
    /// Calls the Python potential on views of the job's buffers; `Err` carries the Python
    /// exception's text.
    fn call_python(
        &self,
        py: Python<'_>,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), String> {
        let lease = Bound::new(py, ShmLease).map_err(|e| describe(py, &e))?;
        let result = {
            // SAFETY: the slices are the job's payload and the loaned reply, valid and (out)
            // exclusively borrowed for this whole function; `check_released` below ensures no
            // view outlives it. Shapes were checked by `check_pair_shapes`.
            let views = unsafe {
                (
                    view(py, &lease, xs.as_ptr(), nx, self.x_dim, false),
                    view(py, &lease, ks.as_ptr(), nk, self.k_dim, false),
                    view(py, &lease, out.as_mut_ptr() as *const f64, nx, nk, true),
                )
            };
            match views {
                (Ok(x), Ok(k), Ok(o)) => self.call.bind(py).call1((x, k, o)).map(drop),
                (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => Err(e),
            }
        };
        let result = result.map_err(|e| {
            // The traceback goes to the worker's stderr (the supervisor forwards it).
            e.print(py);
            describe(py, &e)
        });
        check_released(py, &lease);
        result
    }
}

impl Potential for PyPotential {
    fn x_dim(&self) -> usize {
        self.x_dim
    }
    fn k_dim(&self) -> usize {
        self.k_dim
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        jm2d_shared::potential::check_pair_shapes(self, xs, ks, out, nx, nk)?;
        let r = Python::with_gil(|py| self.call_python(py, xs, nx, ks, nk, out));
        r.map_err(|msg| {
            if self.restart_on_exception
                && let Ok(mut f) = self.fatal.lock()
            {
                f.get_or_insert_with(|| msg.clone());
            }
            PotentialError::Other(msg)
        })
    }
}

/// The Python `bind(context) -> (x_dim, k_dim, call)` as a [`PotentialFactory`].
struct PyFactory {
    bind: Py<PyAny>,
    fatal: std::sync::Arc<Mutex<Option<String>>>,
    restart_on_exception: bool,
}

impl PotentialFactory for PyFactory {
    fn build(&self, ctx: &[u8]) -> Result<Box<dyn Potential>, PotentialError> {
        Python::with_gil(|py| {
            let bound = self
                .bind
                .bind(py)
                .call1((PyBytes::new(py, ctx),))
                .and_then(|r| r.extract::<(usize, usize, Py<PyAny>)>())
                .map_err(|e| {
                    e.print(py);
                    PotentialError::Context(describe(py, &e))
                })?;
            let (x_dim, k_dim, call) = bound;
            Ok(Box::new(PyPotential {
                call,
                x_dim,
                k_dim,
                fatal: self.fatal.clone(),
                restart_on_exception: self.restart_on_exception,
            }) as Box<dyn Potential>)
        })
    }

    fn fatal(&self) -> Option<String> {
        self.fatal.lock().ok().and_then(|f| f.clone())
    }
}

/// Serves a Python potential as an evaluator worker of service `service_name` until shutdown
/// (SIGINT/SIGTERM, the sampler's shutdown event, or the supervisor gone): returns None. Returns
/// the message of the exception after which the worker stopped (`restart_on_exception`: the
/// caller then exits non-zero and the supervisor starts a fresh worker).
#[pyfunction]
// Each argument is a Python keyword argument of the binding, mirroring `WorkerArgs`.
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (bind, *, service_name, worker_index, event_id, max_request_bytes = 64 << 20, poll_spin_us = jm2d_client::ipc::SpinPoll::DEFAULT_US, restart_on_exception = true))]
pub fn serve_evaluator(
    py: Python<'_>,
    bind: Py<PyAny>,
    service_name: String,
    worker_index: usize,
    event_id: usize,
    max_request_bytes: usize,
    poll_spin_us: u64,
    restart_on_exception: bool,
) -> PyResult<Option<String>> {
    crate::init_tracing("info,iceoryx2_bb_loggers=error");
    let args = WorkerArgs {
        service_name,
        worker_index,
        event_id,
        max_request_bytes,
        poll_spin_us,
    };
    let fatal = std::sync::Arc::new(Mutex::new(None));
    let factory = PyFactory {
        bind,
        fatal: fatal.clone(),
        restart_on_exception,
    };
    // The worker waits on iceoryx2 with the GIL released; each job takes it back for its call.
    let r = py.allow_threads(move || EvaluatorWorker::new(factory).run(&args));
    match r {
        Ok(()) => Ok(None),
        Err(WorkerError::Fatal(msg)) => {
            warn!("{msg}");
            Ok(Some(msg))
        }
        Err(WorkerError::NoService(name)) => Err(crate::NoServiceError::new_err(format!(
            "service `{name}` is not running (its job service does not exist)"
        ))),
        Err(e) => Err(crate::Jm2dError::new_err(e.to_string())),
    }
}

/// The harness's own cost, in-process (no IPC): µs per `log_weights` call of a Python potential
/// through the same path a job takes (views, call, lease check) and of the Rust demo potential,
/// on the same `nx` × `nk` demo payload. Returns (python_us, rust_us) per call. `check`: fail
/// unless both potentials' log-weights are bitwise equal (off for a potential that is not the
/// demo one, e.g. a no-op measuring the harness alone).
#[pyfunction]
#[pyo3(signature = (bind, context, nx, nk, iters, check = true))]
pub fn bench_harness(
    py: Python<'_>,
    bind: Py<PyAny>,
    context: &[u8],
    nx: usize,
    nk: usize,
    iters: usize,
    check: bool,
) -> PyResult<(f64, f64)> {
    let rust = jm2d_client::demo::DemoPotential::from_context(context)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let (xd, kd) = (rust.ctx.x_dim, rust.ctx.k_dim);
    let factory = PyFactory {
        bind,
        fatal: std::sync::Arc::new(Mutex::new(None)),
        restart_on_exception: false,
    };
    let xs: Vec<f32> = (0..nx * xd)
        .map(|i| ((i % 17) as f32 - 8.0) * 0.05)
        .collect();
    let ks: Vec<f32> = (0..nk * kd)
        .map(|i| ((i % 13) as f32 - 6.0) * 0.1)
        .collect();
    let mut out = vec![0.0f64; nx * nk];
    let iters = iters.max(1);
    let run = |p: &dyn Potential, out: &mut [f64]| -> PyResult<f64> {
        let t = Instant::now();
        for _ in 0..iters {
            p.log_weights(&xs, nx, &ks, nk, out)
                .map_err(|e| PyValueError::new_err(e.to_string()))?;
        }
        Ok(t.elapsed().as_secs_f64() * 1e6 / iters as f64)
    };
    let python = factory
        .build(context)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    // The GIL is released as in the worker, so each call takes it back like a job does.
    let mut out_py = out.clone();
    let (py_us, rust_us) = py.allow_threads(|| -> PyResult<(f64, f64)> {
        let py_us = run(python.as_ref(), &mut out_py)?;
        let rust_us = run(&rust, &mut out)?;
        Ok((py_us, rust_us))
    })?;
    if check
        && out_py
            .iter()
            .zip(&out)
            .any(|(a, b)| a.to_bits() != b.to_bits())
    {
        return Err(PyValueError::new_err(
            "the Python potential's log-weights differ from the Rust demo potential's",
        ));
    }
    Ok((py_us, rust_us))
}
