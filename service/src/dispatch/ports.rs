//! The sampler process's iceoryx2 ports: the plan server controllers talk to, the sampler event
//! every worker and sampler thread raises, and one job client + wake notifier per worker.

use std::time::Instant;

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use jm2d_client::ServiceConfig;
use jm2d_client::ipc::ShmService;
use jm2d_client::ipc::{
    ChainClient, ChainJobHeader, EventService, IpcError, IpcErrorKind, Names, PairClient,
    PairJobHeader, PlanServer, PlanService, chain_service, event_create, ipc_err, pair_service,
    plan_service, worker_event_id,
};

use super::ServeError;
use super::pool::{Slot, SlotState};

/// Every port the dispatcher thread owns (iceoryx2 ports are bound to their thread), except the
/// sampler event's listener, which [`Ports::create`] hands out separately for the event loop's
/// WaitSet.
pub struct Ports {
    pub node: Node<ShmService>,
    pub plan_server: PlanServer,
    pub plan_done: Notifier<ShmService>,
    pub denoisers: Vec<Slot<ChainJobHeader, f32>>,
    pub evaluators: Vec<Slot<PairJobHeader, f64>>,
    /// The services stay open as long as their ports.
    _services: (PlanService, Vec<EventService>),
}

impl std::fmt::Debug for Ports {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ports")
            .field("denoisers", &self.denoisers.len())
            .field("evaluators", &self.evaluators.len())
            .finish()
    }
}

fn slot<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static>(
    pool: &'static str,
    index: usize,
    event_id: usize,
    client: iceoryx2::port::client::Client<ShmService, [u8], H, [T], jm2d_client::ipc::ReplyHeader>,
    wake: Notifier<ShmService>,
) -> Slot<H, T> {
    Slot {
        pool,
        index,
        event_id,
        client,
        wake,
        child: None,
        state: SlotState::Down {
            since: Instant::now(),
        },
        job: None,
        restarts: 0,
        jobs_done: 0,
        failed_starts: 0,
        last_stderr: Default::default(),
    }
}

impl Ports {
    /// Creates the sampler node (after removing what dead nodes left) and all its services;
    /// returns them with the listener of the sampler event (raised by clients, sampler threads
    /// and workers: the event loop sleeps on it).
    pub fn create(cfg: &ServiceConfig) -> Result<(Self, Listener<ShmService>), ServeError> {
        let names = Names::new(&cfg.service_name);
        let node = jm2d_client::ipc::create_node(
            "create sampler node",
            SignalHandlingMode::HandleTerminationRequests,
        )?;
        super::clean_dead_nodes(&node);
        let (d, e) = (cfg.denoiser.workers, cfg.evaluator.workers);
        let plan = match plan_service(
            &node,
            &names.plan()?,
            Some((cfg.max_clients, cfg.max_requests_per_client)),
        ) {
            Ok(Some(p)) => p,
            Ok(None) => unreachable!("create never answers None"),
            Err(IpcError {
                kind: IpcErrorKind::AlreadyExists,
                ..
            }) => {
                return Err(ServeError::NameInUse(cfg.service_name.clone()));
            }
            Err(err) => return Err(err.into()),
        };
        let plan_server = plan
            .server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc_err("create plan server"))?;
        let plan_done_svc = event_create(&node, &names.plan_done()?, 2, cfg.max_clients + 2, 4)?;
        let plan_done = plan_done_svc
            .notifier_builder()
            .create()
            .map_err(ipc_err("create plan-done notifier"))?;
        let sampler_svc = event_create(
            &node,
            &names.sampler_events()?,
            d + e + cfg.max_clients + cfg.max_in_flight + 4,
            2,
            worker_event_id(d + e) + 1,
        )?;
        let listener = sampler_svc
            .listener_builder()
            .create()
            .map_err(ipc_err("create sampler listener"))?;
        let mut services = vec![plan_done_svc, sampler_svc];
        let mut denoisers = Vec::with_capacity(d);
        for i in 0..d {
            let client: ChainClient = chain_service(&node, &names.chain_jobs(i)?, true)?
                .client_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(ipc_err("create chain client"))?;
            let wake_svc = event_create(&node, &names.chain_wake(i)?, 2, 2, 2)?;
            let wake = wake_svc
                .notifier_builder()
                .create()
                .map_err(ipc_err("create chain wake notifier"))?;
            services.push(wake_svc);
            denoisers.push(slot("denoiser", i, worker_event_id(i), client, wake));
        }
        let mut evaluators = Vec::with_capacity(e);
        for i in 0..e {
            let client: PairClient = pair_service(&node, &names.pair_jobs(i)?, true)?
                .client_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(ipc_err("create pair client"))?;
            let wake_svc = event_create(&node, &names.pair_wake(i)?, 2, 2, 2)?;
            let wake = wake_svc
                .notifier_builder()
                .create()
                .map_err(ipc_err("create pair wake notifier"))?;
            services.push(wake_svc);
            evaluators.push(slot("evaluator", i, worker_event_id(d + i), client, wake));
        }
        let ports = Self {
            node,
            plan_server,
            plan_done,
            denoisers,
            evaluators,
            _services: (plan, services),
        };
        Ok((ports, listener))
    }
}
