//! # jm2d-service: the JM2D sampler service
//!
//! `jm2d-service serve --config service.toml` runs the long-running sampler: `Jm2dSampler` over
//! [`backend::ServiceBackend`], which dispatches every step's chain blocks to D denoiser-worker
//! processes and their pair blocks to E potential-evaluator processes over iceoryx2 shared memory
//! (DESIGN §3). The [`dispatch`] module is the event loop and the supervisor; [`model`] loads
//! the models a `denoiser-worker` serves; [`demo`] is the built-in evaluator potential; [`bench`]
//! measures plan latency in-process against through the service.
//!
//! The binary's `main` is [`cli::run`], so another binary (e.g. the integration tests' launcher)
//! can expose exactly the same commands.

pub mod backend;
pub mod bench;
pub mod cli;
pub mod demo;
pub mod dispatch;
pub mod ipc_bench;
pub mod model;
pub mod sampler_thread;
