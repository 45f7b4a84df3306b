//! The iceoryx2 side of the job protocol: service names, the plain `#[repr(C)]` headers of every
//! message, the byte layout of the job payloads, and one builder per service (used by the creator
//! and the openers alike, so that both always agree on types, headers and alignment).
//!
//! Data path (DESIGN §3): the sampler loans a request slice from shared memory and writes the job's
//! rows into it in place; the worker reads them in place and writes its result rows (x̂0 rows as
//! `f32`, log-weights as `f64`) into a loaned response slice in place. Nothing on this path is
//! serialised: the payloads are raw little-endian numbers at 8-byte aligned offsets.
//!
//! iceoryx2 broadcasts a request to every connected server, so every worker has its *own* job
//! service (`{prefix}/den/{i}` or `{prefix}/eval/{i}`) and its own wake-up event service.

mod checks;
pub mod domain;
mod headers;
mod job_clock;
mod layout;
mod services;
mod spin;

pub use checks::{
    ChainJobView, JobFieldError, PairJobView, chain_schedule, check_chain_job, check_pair_job,
};
pub use domain::{Domain, ShmService, create_node, domain, init_domain, ipc_config};
pub use headers::{
    ChainJobHeader, EstimatorCode, JobKind, MSG_CAP, PairJobHeader, ReplyHeader, ReplyStatus,
    RequestTag, ScheduleCode, fnv1a,
};
pub use job_clock::JobClock;
pub use layout::{ChainLayout, PairLayout, PayloadError, cast, cast_mut, pad8};
pub use services::{
    ChainClient, ChainServer, ChainService, EVENT_SHUTDOWN, EVENT_WAKE, EventService, IpcError,
    IpcErrorKind, Names, PairClient, PairServer, PairService, PlanClient, PlanServer, PlanService,
    chain_service, event_create, event_open, ipc_err, pair_service, plan_service, worker_event_id,
};
pub use spin::SpinPoll;
