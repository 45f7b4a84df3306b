//! The controller's handle on a running sampler service.

use std::collections::HashMap;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::ipc::ShmService;
use iceoryx2::node::Node;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use jm2d_shared::Plan;
use thiserror::Error;
use tracing::{debug, error, warn};

use crate::ipc::{
    EVENT_WAKE, IpcError, Names, PlanClient, RequestTag, event_open, ipc_err, plan_service,
};
use crate::proto::{
    ClientMessage, PlanOrder, ServiceReply, StatusReport, WireError, decode, encode,
};

/// Why a plan (or any call to the service) did not produce an answer.
#[derive(Debug, Error)]
pub enum ClientError {
    /// No service of that name is running (its plan service does not exist).
    #[error(
        "no JM2D service named `{name}` is running in the iceoryx2 domain {} (a service of \
         another user or another JM2D_IPC_ROOT is not visible)",
        crate::ipc::domain().root.display()
    )]
    NoService { name: String },
    /// The deadline passed before the answer arrived (locally or as judged by the service).
    #[error("deadline passed before the plan was ready")]
    DeadlinePassed,
    /// The service refused the request; `reason` names the field and the limit.
    #[error("request rejected: {reason}")]
    Rejected { reason: String },
    /// The service accepted the request but could not produce the plan.
    #[error("plan failed: {reason}")]
    Failed { reason: String },
    /// The service went away while the request was outstanding.
    #[error("the service disconnected while the request was outstanding")]
    ServiceGone,
    /// The ticket is not (or no longer) outstanding on this client.
    #[error("unknown ticket {0}")]
    UnknownTicket(u64),
    /// The service answered something that does not fit the question.
    #[error("unexpected reply: {0}")]
    Protocol(String),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Wire(#[from] WireError),
}

/// A submitted, not yet collected request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Ticket(pub u64);

/// How many times one request is sent again after losing its response channel.
const MAX_RESENDS: u32 = 8;

type PlanPending = PendingResponse<ShmService, [u8], RequestTag, [u8], RequestTag>;

struct Outstanding {
    response: PlanPending,
    /// What the reply's header must echo.
    tag: RequestTag,
    /// The encoded message, kept to send it again (see [`Client::resend`]).
    bytes: Vec<u8>,
    resends: u32,
    deadline: Option<Instant>,
}

/// A connection to the sampler service `jm2d/{name}/`. Not `Send` (iceoryx2 `ipc` ports are
/// bound to their thread): create one per controller thread.
pub struct Client {
    name: String,
    _node: Node<ShmService>,
    port: PlanClient,
    wake: Notifier<ShmService>,
    done: Listener<ShmService>,
    outstanding: HashMap<u64, Outstanding>,
    /// This client's iceoryx2 node id: the system-wide unique half of every [`RequestTag`].
    node_id: u128,
    next_ticket: u64,
    /// Counter of [`RequestTag::seq`]: one per message sent (a resend gets a new one).
    next_seq: u64,
    duplicate_replies: u64,
    mismatched_replies: u64,
    resent_requests: u64,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("name", &self.name)
            .field("outstanding", &self.outstanding.len())
            .finish()
    }
}

fn unix_ms(at: Instant) -> u64 {
    let now_i = Instant::now();
    let now_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    let t = if at >= now_i {
        now_s + (at - now_i)
    } else {
        now_s.saturating_sub(now_i - at)
    };
    t.as_millis() as u64
}

/// The timeout of a sleep on the plan-done event, at least 1 ms: iceoryx2 waits on a socket with
/// `SO_RCVTIMEO`, whose resolution is 1 µs and where 0 means *no* timeout, so a sub-µs timeout
/// (an open-loop controller's next send time a few ns away) blocked until the next event, that is
/// forever once the service went quiet (seen as hung controllers in a 600 s soak).
fn wait_bound(timeout: Duration) -> Duration {
    timeout.max(Duration::from_millis(1))
}

/// A sleep on the plan-done event that a signal interrupted is an early wake-up, not an error:
/// the caller polls its tickets anyway. (Linux ends a socket wait with a receive timeout with
/// EINTR after SIGSTOP + SIGCONT even without a handler, signal(7); before, a controller that was
/// stopped and continued failed with "wait for plan-done: InterruptSignal".)
fn woken_by_signal(e: iceoryx2::port::listener::ListenerWaitError) -> Result<u64, IpcError> {
    match e {
        iceoryx2::port::listener::ListenerWaitError::InterruptSignal => Ok(0),
        e => Err(ipc_err("wait for plan-done")(e)),
    }
}

impl Client {
    /// Connects to the service instance `name` (the `service_name` of its `service.toml`).
    /// Fails with [`ClientError::NoService`] when none is running.
    pub fn connect(name: &str) -> Result<Self, ClientError> {
        let names = Names::new(name);
        // A controller must keep its own Ctrl-C: iceoryx2 must not install signal handlers here.
        let node = crate::ipc::create_node("create client node", SignalHandlingMode::Disabled)?;
        // Remove what crashed processes left behind, so a dead service is not mistaken for a live one.
        let _ = node.try_cleanup_dead_nodes();
        let no_service = || ClientError::NoService {
            name: name.to_string(),
        };
        let service = plan_service(&node, &names.plan()?, None)?.ok_or_else(no_service)?;
        let port = service
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc_err("create plan client"))?;
        let wake = event_open(&node, &names.sampler_events()?)?
            .ok_or_else(no_service)?
            .notifier_builder()
            .create()
            .map_err(ipc_err("create sampler notifier"))?;
        let done = event_open(&node, &names.plan_done()?)?
            .ok_or_else(no_service)?
            .listener_builder()
            .create()
            .map_err(ipc_err("create plan-done listener"))?;
        let node_id = node.id().value();
        Ok(Self {
            name: name.to_string(),
            _node: node,
            port,
            wake,
            done,
            outstanding: HashMap::new(),
            node_id,
            next_ticket: 1,
            next_seq: 1,
            duplicate_replies: 0,
            mismatched_replies: 0,
            resent_requests: 0,
        })
    }

    /// The instance name this client is connected to.
    pub fn service_name(&self) -> &str {
        &self.name
    }

    /// Writes `bytes` into a loaned request tagged with a fresh [`RequestTag`], sends it and
    /// wakes the sampler.
    fn send_bytes(&mut self, bytes: &[u8]) -> Result<(PlanPending, RequestTag), ClientError> {
        let tag = RequestTag::new(self.node_id, self.next_seq);
        self.next_seq += 1;
        let mut request = self
            .port
            .loan_slice_uninit(bytes.len())
            .map_err(ipc_err("loan plan request"))?;
        *request.user_header_mut() = tag;
        let request = request.write_from_slice(bytes);
        let response = request.send().map_err(ipc_err("send plan request"))?;
        if response.number_of_server_connections() == 0 {
            return Err(ClientError::NoService {
                name: self.name.clone(),
            });
        }
        self.wake
            .notify_with_custom_event_id(EventId::new(EVENT_WAKE))
            .map_err(ipc_err("wake the sampler"))?;
        Ok((response, tag))
    }

    fn send(
        &mut self,
        msg: &ClientMessage,
        deadline: Option<Instant>,
    ) -> Result<Ticket, ClientError> {
        let bytes = encode(msg)?;
        let (response, tag) = self.send_bytes(&bytes)?;
        let t = self.next_ticket;
        self.next_ticket += 1;
        self.outstanding.insert(
            t,
            Outstanding {
                response,
                tag,
                deadline,
                bytes,
                resends: 0,
            },
        );
        Ok(Ticket(t))
    }

    /// The request of `ticket` lost its response channel while the service still runs: sends it
    /// again (the service's answer to an order depends on the order only, so the plan is the
    /// same). Why this happens: in iceoryx2 0.10 a server-side request of a client that died
    /// shares its connection slot, channel and request id with a new client's request; when the
    /// service drops the dead client's request, iceoryx2 closes the new client's channel too.
    /// Each such stale request closes at most one channel, so a few resends always suffice.
    fn resend(&mut self, ticket: Ticket) -> Result<(), ClientError> {
        let Some(out) = self.outstanding.get(&ticket.0) else {
            return Err(ClientError::UnknownTicket(ticket.0));
        };
        if out.resends >= MAX_RESENDS {
            return Err(ClientError::ServiceGone);
        }
        let bytes = out.bytes.clone();
        let (response, tag) = match self.send_bytes(&bytes) {
            Ok(r) => r,
            Err(ClientError::NoService { .. }) => return Err(ClientError::ServiceGone),
            Err(e) => return Err(e),
        };
        self.resent_requests += 1;
        warn!(
            ticket = ticket.0,
            "the request lost its response channel while the service runs: sent again"
        );
        if let Some(out) = self.outstanding.get_mut(&ticket.0) {
            out.response = response;
            out.tag = tag;
            out.resends += 1;
        }
        Ok(())
    }

    /// Submits a plan order without waiting. The deadline (if any) travels with the order and
    /// the service stops working on it once it has passed.
    pub fn submit(
        &mut self,
        mut order: PlanOrder,
        deadline: Option<Instant>,
    ) -> Result<Ticket, ClientError> {
        if let Some(d) = deadline {
            order.deadline_unix_ms = Some(unix_ms(d));
        }
        debug!(seed = order.request.seed, "submit plan");
        self.send(&ClientMessage::Plan(Box::new(order)), deadline)
    }

    fn poll_reply(&mut self, ticket: Ticket) -> Result<Option<ServiceReply>, ClientError> {
        let Some(out) = self.outstanding.get(&ticket.0) else {
            return Err(ClientError::UnknownTicket(ticket.0));
        };
        // Only a reply that echoes this request's tag is this request's answer. Another one (a
        // dead client's reply routed into its reused connection) is counted and dropped, and the
        // request keeps waiting for its own.
        let mut reply = None;
        while let Some(resp) = out.response.receive().map_err(ipc_err("receive reply"))? {
            let got = *resp.user_header();
            if got != out.tag {
                self.mismatched_replies += 1;
                error!(
                    expected = ?out.tag,
                    ?got,
                    "dropped a reply that belongs to another request"
                );
                continue;
            }
            if reply.is_some() {
                // The service answers a request once; a second response is counted.
                self.duplicate_replies += 1;
                continue;
            }
            reply = Some(decode::<ServiceReply>(resp.payload()));
        }
        if let Some(reply) = reply {
            self.outstanding.remove(&ticket.0);
            return Ok(Some(reply?));
        }
        if out.deadline.is_some_and(|d| Instant::now() >= d) {
            self.outstanding.remove(&ticket.0);
            return Err(ClientError::DeadlinePassed);
        }
        if !out.response.is_connected()
            && let Err(e) = self.resend(ticket)
        {
            self.outstanding.remove(&ticket.0);
            return Err(e);
        }
        Ok(None)
    }

    /// Non-blocking: the plan if it is ready, `None` if not yet.
    pub fn poll(&mut self, ticket: Ticket) -> Result<Option<Plan>, ClientError> {
        match self.poll_reply(ticket)? {
            None => Ok(None),
            Some(r) => plan_of(r).map(Some),
        }
    }

    /// Blocks (sleeping on the service's plan-done event, no polling loop) until `ticket`'s
    /// reply arrives, its deadline passes, or `timeout` elapses.
    fn wait_reply(
        &mut self,
        ticket: Ticket,
        timeout: Option<Instant>,
    ) -> Result<ServiceReply, ClientError> {
        loop {
            if let Some(r) = self.poll_reply(ticket)? {
                return Ok(r);
            }
            let dl = self
                .outstanding
                .get(&ticket.0)
                .and_then(|o| o.deadline)
                .into_iter()
                .chain(timeout)
                .min();
            let wait = match dl {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::from_secs(1),
            };
            if timeout.is_some_and(|t| Instant::now() >= t) {
                self.outstanding.remove(&ticket.0);
                return Err(ClientError::DeadlinePassed);
            }
            // Wakes on any client's answer; the 1 s cap re-checks the connection.
            self.done
                .timed_wait(|_| {}, wait_bound(wait.min(Duration::from_secs(1))))
                .or_else(woken_by_signal)?;
        }
    }

    /// Blocks until the plan of `ticket` is ready.
    /// Sleeps until the service signals an answered request (to any client) or `timeout`
    /// passes, whichever is first; then [`Client::poll`] the outstanding tickets. For callers
    /// with several requests outstanding (an open-loop controller).
    pub fn wait_for_replies(&mut self, timeout: Duration) -> Result<(), ClientError> {
        self.done
            .timed_wait(|_| {}, wait_bound(timeout))
            .or_else(woken_by_signal)?;
        Ok(())
    }

    /// Responses received beyond the first of their request (the service answers once: 0).
    pub fn duplicate_replies(&self) -> u64 {
        self.duplicate_replies
    }

    /// Replies dropped because their tag named another request (a reply routed to the wrong
    /// client by a reused connection; with the service's cancellation of dead clients: 0).
    pub fn mismatched_replies(&self) -> u64 {
        self.mismatched_replies
    }

    /// Requests sent again because their response channel was closed under them while the
    /// service ran (see [`Client::resend`]).
    pub fn resent_requests(&self) -> u64 {
        self.resent_requests
    }

    /// Gives up on `ticket`: its reply is no longer read, and the service, which sees the
    /// request's response channel closed, stops working on it at its next job boundary.
    pub fn cancel(&mut self, ticket: Ticket) -> Result<(), ClientError> {
        self.outstanding
            .remove(&ticket.0)
            .map(drop)
            .ok_or(ClientError::UnknownTicket(ticket.0))
    }

    /// Requests outstanding (submitted, not yet answered or given up).
    pub fn outstanding(&self) -> usize {
        self.outstanding.len()
    }

    pub fn wait(&mut self, ticket: Ticket) -> Result<Plan, ClientError> {
        plan_of(self.wait_reply(ticket, None)?)
    }

    /// Blocking plan: submits `order` and waits until the plan arrives or `deadline` passes.
    pub fn plan(&mut self, order: PlanOrder, deadline: Instant) -> Result<Plan, ClientError> {
        let t = self.submit(order, Some(deadline))?;
        self.wait(t)
    }

    /// The service's workers, their state, and the requests in flight.
    pub fn status(&mut self, timeout: Duration) -> Result<StatusReport, ClientError> {
        let t = self.send(&ClientMessage::Status, None)?;
        match self.wait_reply(t, Some(Instant::now() + timeout))? {
            ServiceReply::Status(s) => Ok(*s),
            other => Err(ClientError::Protocol(format!("{other:?}"))),
        }
    }

    /// Asks the service to shut down (workers stopped, shared memory removed).
    pub fn request_shutdown(&mut self, timeout: Duration) -> Result<(), ClientError> {
        let t = self.send(&ClientMessage::Shutdown, None)?;
        match self.wait_reply(t, Some(Instant::now() + timeout)) {
            Ok(ServiceReply::ShuttingDown) | Err(ClientError::ServiceGone) => Ok(()),
            Ok(other) => Err(ClientError::Protocol(format!("{other:?}"))),
            Err(e) => Err(e),
        }
    }
}

fn plan_of(reply: ServiceReply) -> Result<Plan, ClientError> {
    match reply {
        ServiceReply::Plan(p) => Ok(*p),
        ServiceReply::Rejected { reason } => Err(ClientError::Rejected { reason }),
        ServiceReply::DeadlinePassed => Err(ClientError::DeadlinePassed),
        ServiceReply::Failed { reason } => Err(ClientError::Failed { reason }),
        ServiceReply::ShuttingDown => Err(ClientError::Failed {
            reason: "the service is shutting down".into(),
        }),
        other => Err(ClientError::Protocol(format!("{other:?}"))),
    }
}

#[cfg(test)]
mod wait_tests {
    #[test]
    fn a_tiny_wait_is_not_an_endless_one() {
        assert_eq!(
            super::wait_bound(std::time::Duration::from_nanos(3)).as_millis(),
            1
        );
        assert_eq!(super::wait_bound(std::time::Duration::ZERO).as_millis(), 1);
    }
}
