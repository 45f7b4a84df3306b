//! Service names and builders. The sampler *creates* every service (with explicit limits); workers
//! and clients *open* them with the same types, headers and alignment.

use super::domain::ShmService;
use iceoryx2::node::Node;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, request_response};
use thiserror::Error;

use super::headers::{ChainJobHeader, PairJobHeader, ReplyHeader, RequestTag};

/// An iceoryx2 call (or a check of what it returned) failed: what was being done, and why.
#[derive(Debug, Error)]
#[error("iceoryx2: {context}: {kind}")]
pub struct IpcError {
    pub context: String,
    #[source]
    pub kind: IpcErrorKind,
}

/// Why an [`IpcError`] happened. Callers match on the variants they handle (a service name
/// already taken); iceoryx2's own error stays the source of the rest.
#[derive(Debug, Error)]
pub enum IpcErrorKind {
    /// A service to be created exists already (another instance of the same name runs).
    #[error("the service exists already")]
    AlreadyExists,
    /// iceoryx2 reported this error.
    #[error("{0:?}")]
    Iceoryx(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// A permission or stale-state problem of the project's iceoryx2 domain; the text says what
    /// to do about it (see [`super::domain`]).
    #[error("{0}")]
    Access(String),
    /// Something iceoryx2 returned was not what the protocol expects.
    #[error("{0}")]
    Protocol(String),
}

impl IpcError {
    /// An error of our own protocol (not one iceoryx2 reported).
    pub fn protocol(context: &str, detail: impl Into<String>) -> Self {
        Self {
            context: context.to_string(),
            kind: IpcErrorKind::Protocol(detail.into()),
        }
    }
}

/// Builds an [`IpcError`] mapper keeping iceoryx2's error as the source:
/// `.map_err(ipc_err("open plan service"))`.
pub fn ipc_err<E: std::error::Error + Send + Sync + 'static>(
    context: &str,
) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError {
        context: context.to_string(),
        kind: IpcErrorKind::Iceoryx(Box::new(e)),
    }
}

/// Denoiser job service: request bytes (see [`super::ChainLayout`]) → x̂0 rows (f32).
pub type ChainService =
    request_response::PortFactory<ShmService, [u8], ChainJobHeader, [f32], ReplyHeader>;
pub type ChainClient = Client<ShmService, [u8], ChainJobHeader, [f32], ReplyHeader>;
pub type ChainServer = Server<ShmService, [u8], ChainJobHeader, [f32], ReplyHeader>;
/// Evaluator job service: request bytes (see [`super::PairLayout`]) → log-weights (f64).
pub type PairService =
    request_response::PortFactory<ShmService, [u8], PairJobHeader, [f64], ReplyHeader>;
pub type PairClient = Client<ShmService, [u8], PairJobHeader, [f64], ReplyHeader>;
pub type PairServer = Server<ShmService, [u8], PairJobHeader, [f64], ReplyHeader>;
/// Controller-facing service: bincode [`crate::proto::ClientMessage`] → [`crate::proto::ServiceReply`],
/// the request's [`RequestTag`] in both user headers (the reply echoes the request's).
pub type PlanService =
    request_response::PortFactory<ShmService, [u8], RequestTag, [u8], RequestTag>;
pub type PlanClient = Client<ShmService, [u8], RequestTag, [u8], RequestTag>;
pub type PlanServer = Server<ShmService, [u8], RequestTag, [u8], RequestTag>;
pub type EventService = event::PortFactory<ShmService>;

/// Event id on a worker's wake service: a job is waiting.
pub const EVENT_WAKE: usize = 0;
/// Event id on a worker's wake service: finish and exit.
pub const EVENT_SHUTDOWN: usize = 1;

/// Event id a worker raises on the sampler's event service (0 is the generic wake-up that
/// clients and sampler threads use): 1 + the worker's global index (denoisers first).
pub fn worker_event_id(global_index: usize) -> usize {
    1 + global_index
}

/// The names of one service instance's iceoryx2 services, all under `jm2d/{name}/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Names {
    pub prefix: String,
}

impl Names {
    pub fn new(service_name: &str) -> Self {
        Self {
            prefix: format!("jm2d/{service_name}"),
        }
    }
    fn name(&self, tail: &str) -> Result<ServiceName, IpcError> {
        let s = format!("{}/{tail}", self.prefix);
        ServiceName::new(&s).map_err(ipc_err(&format!("service name `{s}`")))
    }
    /// Plan requests from controllers.
    pub fn plan(&self) -> Result<ServiceName, IpcError> {
        self.name("plan")
    }
    /// Raised by the sampler after it answered a plan request (every client wakes and polls).
    pub fn plan_done(&self) -> Result<ServiceName, IpcError> {
        self.name("plan-done")
    }
    /// The sampler's own wake-up: new plan requests, finished jobs, worker readiness.
    pub fn sampler_events(&self) -> Result<ServiceName, IpcError> {
        self.name("sampler")
    }
    pub fn chain_jobs(&self, i: usize) -> Result<ServiceName, IpcError> {
        self.name(&format!("den/{i}"))
    }
    pub fn pair_jobs(&self, i: usize) -> Result<ServiceName, IpcError> {
        self.name(&format!("eval/{i}"))
    }
    pub fn chain_wake(&self, i: usize) -> Result<ServiceName, IpcError> {
        self.name(&format!("den/{i}/wake"))
    }
    pub fn pair_wake(&self, i: usize) -> Result<ServiceName, IpcError> {
        self.name(&format!("eval/{i}/wake"))
    }
}

fn align8() -> Alignment {
    // 8 is a power of two, so `Alignment::new` cannot fail; fall back to the type's own
    // alignment rather than panic.
    Alignment::new(8).unwrap_or_else(|| Alignment::new(1).unwrap_or_else(|| unreachable!()))
}

/// Opens (`create = false`) or creates a denoiser worker's job service.
pub fn chain_service(
    node: &Node<ShmService>,
    name: &ServiceName,
    create: bool,
) -> Result<ChainService, IpcError> {
    let b = node
        .service_builder(name)
        .request_response::<[u8], [f32]>()
        .request_user_header::<ChainJobHeader>()
        .response_user_header::<ReplyHeader>()
        .request_payload_alignment(align8());
    if create {
        b.max_clients(2)
            .max_servers(2)
            .max_nodes(4)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .create()
            .map_err(ipc_err(&format!("create {name}")))
    } else {
        b.open().map_err(ipc_err(&format!("open {name}")))
    }
}

/// Opens or creates an evaluator worker's job service.
pub fn pair_service(
    node: &Node<ShmService>,
    name: &ServiceName,
    create: bool,
) -> Result<PairService, IpcError> {
    let b = node
        .service_builder(name)
        .request_response::<[u8], [f64]>()
        .request_user_header::<PairJobHeader>()
        .response_user_header::<ReplyHeader>()
        .request_payload_alignment(align8());
    if create {
        b.max_clients(2)
            .max_servers(2)
            .max_nodes(4)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .create()
            .map_err(ipc_err(&format!("create {name}")))
    } else {
        b.open().map_err(ipc_err(&format!("open {name}")))
    }
}

/// Opens or creates the controller-facing plan service; `max_clients` only matters on create.
/// Opening a service that does not exist gives `Ok(None)` (no service running).
pub fn plan_service(
    node: &Node<ShmService>,
    name: &ServiceName,
    create: Option<(usize, usize)>,
) -> Result<Option<PlanService>, IpcError> {
    let b = node
        .service_builder(name)
        .request_response::<[u8], [u8]>()
        .request_user_header::<RequestTag>()
        .response_user_header::<RequestTag>();
    match create {
        Some((clients, per_client)) => match b
            .max_clients(clients)
            .max_servers(2)
            .max_nodes(clients + 4)
            .max_active_requests_per_client(per_client)
            .max_loaned_requests(per_client)
            .max_response_buffer_size(2)
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .create()
        {
            Ok(s) => Ok(Some(s)),
            Err(
                iceoryx2::service::builder::request_response::RequestResponseCreateError::AlreadyExists,
            ) => Err(IpcError {
                context: format!("create {name}"),
                kind: IpcErrorKind::AlreadyExists,
            }),
            Err(e) => Err(ipc_err(&format!("create {name}"))(e)),
        },
        None => match b
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .open()
        {
            Ok(s) => Ok(Some(s)),
            Err(iceoryx2::service::builder::request_response::RequestResponseOpenError::DoesNotExist) => {
                Ok(None)
            }
            Err(e) => Err(ipc_err(&format!("open {name}"))(e)),
        },
    }
}

/// Creates an event service with room for `notifiers` notifiers and `listeners` listeners.
pub fn event_create(
    node: &Node<ShmService>,
    name: &ServiceName,
    notifiers: usize,
    listeners: usize,
    max_event_id: usize,
) -> Result<EventService, IpcError> {
    node.service_builder(name)
        .event()
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .max_nodes(notifiers + listeners + 2)
        .event_id_max_value(max_event_id)
        .create()
        .map_err(ipc_err(&format!("create {name}")))
}

/// Opens an event service; `Ok(None)` if it does not exist.
pub fn event_open(
    node: &Node<ShmService>,
    name: &ServiceName,
) -> Result<Option<EventService>, IpcError> {
    match node.service_builder(name).event().open() {
        Ok(s) => Ok(Some(s)),
        Err(iceoryx2::service::builder::event::EventOpenError::DoesNotExist) => Ok(None),
        Err(e) => Err(ipc_err(&format!("open {name}"))(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ipc_errors_keep_the_iceoryx2_error_as_their_source() {
        let e = ServiceName::new("")
            .map_err(ipc_err("service name"))
            .err()
            .unwrap_or_else(|| IpcError::protocol("service name", "an empty name was accepted"));
        assert!(matches!(e.kind, IpcErrorKind::Iceoryx(_)), "{e:?}");
        let source = std::error::Error::source(&e).map(|s| s.to_string());
        assert!(source.is_some(), "{e}");
        assert!(e.to_string().starts_with("iceoryx2: service name: "), "{e}");
    }
}
