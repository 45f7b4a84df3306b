//! # jm2d-client: what a controller (and a worker) links to talk to the JM2D sampler service
//!
//! - [`Client`]: connect to a running service; blocking [`Client::plan`] with a deadline, or
//!   non-blocking [`Client::submit`] / [`Client::poll`]; typed [`ClientError`]s for a deadline
//!   passed, no service, a rejected request (with the reason naming the field) and failures.
//! - [`ServiceProcess`]: start `jm2d-service serve` with a [`ServiceConfig`] from your own process
//!   and wait until its workers are ready; dropping it shuts the service down cleanly.
//! - [`EvaluatorWorker`] / [`DenoiserWorker`]: the worker harness. An evaluator binary for a
//!   scenario potential is a few lines (see below); the sampler never learns what the scenario is.
//! - [`proto`]: the plan order and reply messages; [`encode_context`] / [`decode_context`]: the
//!   versioned scenario-context envelope that only the evaluator decodes.
//! - [`ipc`]: the iceoryx2 job protocol (headers, payload layouts, service builders).
//! - [`demo`]: the built-in demo potential and its context (what `jm2d-service demo-evaluator`
//!   serves).
//!
//! Python: `client/python/` builds this crate into the package `jm2d` (pyo3 + maturin): the same
//! [`Client`] and [`EvaluatorWorker`] with NumPy arrays, so there is one implementation of the
//! protocol.
//!
//! ## Driving a scenario through the service (controller side)
//!
//! ```no_run
//! use std::time::{Duration, Instant};
//! use jm2d_client::{PlanOrder, ServiceConfig, ServiceProcess, encode_context, locate_binary};
//! use jm2d_shared::PlanRequest;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // Start the service (skip this and just `Client::connect` when it already runs).
//! let mut cfg = ServiceConfig::default(); // or ServiceConfig::load(path)
//! cfg.service_name = "maze-eval".into();
//! cfg.denoiser.workers = 1;
//! cfg.evaluator.workers = 1;
//! cfg.denoiser.command = vec!["{exe}".into(), "denoiser-worker".into(), "--model".into(), "models/maze.safetensors".into()];
//! cfg.evaluator.command = vec!["target/release/maze-evaluator".into()];
//! let service = ServiceProcess::spawn(&locate_binary("jm2d-service").unwrap(), &cfg, Duration::from_secs(30))?;
//! let mut client = service.connect()?;
//!
//! // Per control step: the observation goes into the planner condition and the scenario context.
//! let context = encode_context(1, &(0.1f64 /* e.g. padding, walls, observation */))?;
//! let request = PlanRequest { seed: 42, particles: 1, cond: vec![0.0; 10] };
//! let order = PlanOrder::new(request, 2, context); // k_dim 2; the service's [sampler] defaults
//! let plan = client.plan(order, Instant::now() + Duration::from_secs(5))?;
//! // Or without blocking: let t = client.submit(order, Some(deadline))?; … client.poll(t)?
//! println!("x0 = {:?}, feasible = {}", plan.x_row(0), plan.feasible(0));
//! # Ok(()) }
//! ```
//!
//! ## An evaluator binary for a scenario potential
//!
//! ```no_run
//! use jm2d_client::{EvaluatorWorker, decode_context};
//! use jm2d_shared::{Potential, PotentialError, potential::Uninformative};
//!
//! fn main() -> Result<(), Box<dyn std::error::Error>> {
//!     EvaluatorWorker::new(|ctx: &[u8]| -> Result<Box<dyn Potential>, PotentialError> {
//!         let _padding: f64 = decode_context(1, ctx)?; // the scenario's own context type
//!         Ok(Box::new(Uninformative { x_dim: 64, k_dim: 2 }))
//!     })
//!     .run_from_env()?; // parses --service-name/--worker-index/--event-id/--max-request-bytes
//!     Ok(())
//! }
//! ```
//! and in `service.toml`: `[evaluator] command = ["target/release/my-evaluator"]`.

pub mod client;
pub mod config;
pub mod demo;
pub mod ipc;
pub mod proto;
pub mod spawn;
pub mod worker;

pub use client::{Client, ClientError, Ticket};
pub use config::{Limits, PoolConfig, ServiceConfig, ServiceConfigError};
pub use proto::{
    ClientMessage, PlanOrder, ServiceReply, StatusReport, WorkerStatus, decode_context,
    encode_context,
};
pub use spawn::{ServiceProcess, SpawnError, die_with_parent, locate_binary};
pub use worker::{DenoiserWorker, EvaluatorWorker, PotentialFactory, WorkerArgs, WorkerError};
