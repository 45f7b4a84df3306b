//! The dispatcher: the sampler process's event loop. It owns every iceoryx2 port of the process
//! (they are bound to their thread), answers controllers, splits each step into chain blocks and
//! pair blocks, keeps both worker pools busy, and supervises the worker processes.
//!
//! Pipelining: a step's chain blocks go to the denoiser pool; as soon as one block's x̂0 rows are
//! back, its pairs go to the evaluator pool while other blocks are still denoising. Several
//! requests (one sampler thread each) share the pools through the same queues.

mod inline;
pub mod messages;
mod pool;
mod ports;
mod send;

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::header::payload_header::PayloadHeader;
use iceoryx2::waitset::WaitSetRunResult;
use jm2d_client::ServiceConfig;
use jm2d_client::ipc::{
    ChainJobHeader, IpcError, Names, PairJobHeader, RequestTag, ShmService, SpinPoll, ipc_err,
};
use jm2d_client::proto::{
    ClientMessage, InFlightStatus, PlanOrder, ServiceReply, StageTotals, StatusReport, decode,
    encode,
};
use jm2d_shared::backend::{MIN_SPLIT_ROWS, row_blocks};
use jm2d_shared::{ChainRows, NoiseSchedule};
use tracing::{debug, debug_span, error, info, warn};

use messages::{
    JobFailure, ModelInfo, PlanJob, PlanStages, StepOutcome, ToDispatcher, WorkStages, WorkerTimes,
};
use pool::{Offer, Orphan, Pool, SpawnEnv, Task, TaskKind, kill_group};
use ports::Ports;

use crate::sampler_thread::sampler_thread;

/// How often the polling loops look for SIGINT/SIGTERM (see [`Dispatcher::check_signal`]).
const SIGNAL_CHECK_PERIOD: Duration = Duration::from_millis(10);

type PlanActive = ActiveRequest<ShmService, [u8], RequestTag, [u8], RequestTag>;

/// A work the dispatcher is running: its buffers and how many tasks are still out.
enum WorkBody {
    Step(Box<messages::StepWork>),
    Eval(Box<messages::EvalWork>),
}

struct Work {
    body: WorkBody,
    pending: usize,
    received: Instant,
    first_sent: Option<Instant>,
    /// When the last chain block's rows came back.
    chains_done: Option<Instant>,
    /// The workers' own time on this work's jobs so far.
    workers: WorkerTimes,
}

impl Work {
    fn deadline(&self) -> Option<Instant> {
        match &self.body {
            WorkBody::Step(s) => s.deadline,
            WorkBody::Eval(e) => e.deadline,
        }
    }
    fn request_id(&self) -> u64 {
        match &self.body {
            WorkBody::Step(s) => s.request_id,
            WorkBody::Eval(e) => e.request_id,
        }
    }
    fn new(body: WorkBody, pending: usize) -> Self {
        Self {
            body,
            pending,
            received: Instant::now(),
            first_sent: None,
            chains_done: None,
            workers: WorkerTimes::default(),
        }
    }

    fn stages(&self, now: Instant) -> WorkStages {
        let sent = self.first_sent.unwrap_or(now);
        let chains = self.chains_done.unwrap_or(sent);
        WorkStages {
            queue: sent - self.received,
            denoise: chains - sent,
            evaluate: now - chains,
            workers: self.workers,
        }
    }

    fn finish(self, result: Result<(), JobFailure>) {
        let stages = self.stages(Instant::now());
        let (reply, outcome) = match self.body {
            WorkBody::Step(s) => {
                let s = *s;
                (
                    s.reply,
                    StepOutcome {
                        result,
                        x_hat: s.x_hat,
                        log_w: s.log_w,
                        stages,
                    },
                )
            }
            WorkBody::Eval(e) => {
                let e = *e;
                (
                    e.reply,
                    StepOutcome {
                        result,
                        x_hat: Vec::new(),
                        log_w: e.out,
                        stages,
                    },
                )
            }
        };
        // The sampler thread may have given up (deadline): nobody to tell then.
        let _ = reply.send(outcome);
    }
}

/// A controller request being answered.
struct Held {
    active: PlanActive,
    /// The iceoryx2 node of the client that sent it (from iceoryx2's own request header).
    client_node: u128,
    seed: u64,
    particles: usize,
    since: Instant,
    deadline: Option<Instant>,
}

/// Errors that stop the service.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("a service named `{0}` is already running")]
    NameInUse(String),
}

/// Rows `first .. first + count` of a step's chain matrix.
fn chain_rows(s: &messages::StepWork, first: usize, count: usize) -> ChainRows {
    ChainRows {
        seed: s.seed,
        step: s.step,
        n_chains: s.n_chains,
        first,
        count,
    }
}

fn instant_of_unix_ms(ms: u64) -> Instant {
    let now_ms = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_millis() as u64;
    let now = Instant::now();
    if ms >= now_ms {
        now + Duration::from_millis(ms - now_ms)
    } else {
        now.checked_sub(Duration::from_millis(now_ms - ms))
            .unwrap_or(now)
    }
}

pub struct Dispatcher {
    cfg: ServiceConfig,
    spawn_env: SpawnEnv,
    ports: Ports,
    den: Pool<ChainJobHeader, f32>,
    eval: Pool<PairJobHeader, f64>,
    works: HashMap<u64, Work>,
    next_work: u64,
    next_job: u64,
    held: HashMap<u64, Held>,
    /// Requests cancelled whose sampler thread has not reported yet: their new works fail at once.
    cancelled: HashSet<u64>,
    requests_cancelled: u64,
    backlog: Vec<PlanJob>,
    next_request: u64,
    info: Option<ModelInfo>,
    rx: Receiver<ToDispatcher>,
    /// Requests for the dispatcher thread to run itself, and whether it is running one.
    inline_queue: VecDeque<PlanJob>,
    inline_busy: bool,
    /// Messages taken off `rx` while polling for work (handled before `rx` in the next turn).
    early: VecDeque<ToDispatcher>,
    job_tx: Option<Sender<PlanJob>>,
    /// The sampler threads' side of `job_tx`: the inline slot takes a queued request from it
    /// when every sampler thread is busy (none is waiting on it, so the lock is free).
    job_rx: Arc<Mutex<Receiver<PlanJob>>>,
    threads: Vec<JoinHandle<()>>,
    plans_answered: u64,
    redispatched: u64,
    stages: StageTotals,
    shutdown: bool,
    /// Polling for the next event while a plan is being sampled.
    spin: SpinPoll,
    /// SIGINT/SIGTERM seen by [`Dispatcher::check_signal`], and when it last looked.
    signalled: bool,
    last_signal_check: Instant,
    /// The machine's available parallelism (see [`Dispatcher::poll_for_reply`]).
    cores: usize,
    last_supervise: Instant,
    /// When the node list was last read for [`Dispatcher::cancel_abandoned`].
    last_liveness: Instant,
}

impl std::fmt::Debug for Dispatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dispatcher")
            .field("service", &self.cfg.service_name)
            .finish()
    }
}

/// Runs the service until SIGINT/SIGTERM or a shutdown request, then stops the workers and
/// removes every shared-memory resource.
pub fn serve(cfg: ServiceConfig) -> Result<(), ServeError> {
    let names = Names::new(&cfg.service_name);
    let (mut ports, listener) = Ports::create(&cfg)?;
    let (d, e) = (cfg.denoiser.workers, cfg.evaluator.workers);
    let den = Pool::new(
        "denoiser",
        std::mem::take(&mut ports.denoisers),
        cfg.denoiser.command.clone(),
    );
    let eval = Pool::new(
        "evaluator",
        std::mem::take(&mut ports.evaluators),
        cfg.evaluator.command.clone(),
    );

    let (tx, rx) = mpsc::channel();
    let (job_tx, job_rx) = mpsc::channel::<PlanJob>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let mut threads = Vec::new();
    // One request in flight runs on the dispatcher thread itself (`inline`).
    for t in 0..cfg.max_in_flight.saturating_sub(1) {
        let (names, jobs, tx, limits, spin) = (
            names.clone(),
            job_rx.clone(),
            tx.clone(),
            cfg.limits.clone(),
            SpinPoll::from_micros(cfg.poll_spin_us),
        );
        let h = std::thread::Builder::new()
            .name(format!("jm2d-sampler-{t}"))
            .spawn(move || {
                if let Err(e) = sampler_thread(t, names, jobs, tx, limits, spin) {
                    error!(thread = t, "sampler thread failed: {e}");
                }
            })
            .map_err(|e| IpcError::protocol("spawn sampler thread", e.to_string()))?;
        threads.push(h);
    }
    drop(tx);

    let cfg_spin = cfg.poll_spin_us;
    let spawn_env = SpawnEnv {
        exe: std::env::current_exe().unwrap_or_else(|_| PathBuf::from("jm2d-service")),
        service_name: cfg.service_name.clone(),
        max_request_bytes: cfg.limits.max_request_bytes,
        poll_spin_us: cfg.poll_spin_us,
    };
    let mut disp = Dispatcher {
        cfg,
        spawn_env,
        ports,
        den,
        eval,
        works: HashMap::new(),
        next_work: 1,
        next_job: 1,
        held: HashMap::new(),
        cancelled: HashSet::new(),
        requests_cancelled: 0,
        backlog: Vec::new(),
        next_request: 1,
        info: None,
        rx,
        early: VecDeque::new(),
        inline_queue: VecDeque::new(),
        inline_busy: false,
        job_tx: Some(job_tx),
        job_rx,
        threads,
        plans_answered: 0,
        redispatched: 0,
        stages: StageTotals::default(),
        shutdown: false,
        spin: SpinPoll::from_micros(cfg_spin),
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        signalled: false,
        last_signal_check: Instant::now(),
        last_supervise: Instant::now(),
        last_liveness: Instant::now(),
    };
    disp.spawn_all();
    info!(service = %disp.cfg.service_name, denoisers = d, evaluators = e, "service up");

    let waitset = WaitSetBuilder::new()
        .create::<ShmService>()
        .map_err(ipc_err("create waitset"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(ipc_err("attach sampler listener"))?;
    let mut ids = Vec::new();
    let result = loop {
        // Sleeps until a client, a sampler thread or a worker raises the sampler event; the
        // 100 ms timeout only paces process supervision.
        let r = match waitset.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Continue,
            Duration::from_millis(100),
        ) {
            Ok(r) => r,
            Err(e) => break Err(ipc_err("wait")(e).into()),
        };
        if matches!(
            r,
            WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
        ) {
            info!("signal received: shutting down");
            break Ok(());
        }
        ids.clear();
        if let Err(e) = listener.try_wait(|a| ids.push(a.id.as_value())) {
            break Err(ipc_err("read sampler events")(e).into());
        }
        if let Err(e) = disp.turn(&ids) {
            break Err(e.into());
        }
        if let Err(e) = disp.run_inline(&listener) {
            break Err(e.into());
        }
        // While work is in flight the next event (a worker's reply, a sampler thread's next
        // step) is usually due soon: poll for it awake before sleeping again (see `SpinPoll`).
        if let Err(e) = disp.poll_while_busy(&listener, &mut ids) {
            break Err(e.into());
        }
        if disp.signalled {
            info!("signal received: shutting down");
            break Ok(());
        }
        if disp.shutdown {
            info!("shutdown requested by a client");
            break Ok(());
        }
    };
    disp.stop();
    result
}

/// Removes what dead processes (a crashed sampler, killed workers) left in shared memory.
pub fn clean_dead_nodes(node: &Node<ShmService>) {
    let mut dead = 0usize;
    let _ = Node::<ShmService>::list(node.config(), |state| {
        if let NodeState::Dead(_) = state {
            dead += 1;
        }
        CallbackProgression::Continue
    });
    if dead > 0 {
        info!(dead, "cleaning up dead iceoryx2 nodes");
    }
    let _ = node.try_cleanup_dead_nodes();
}

impl Dispatcher {
    fn spawn_all(&mut self) {
        self.den.spawn_all(&self.spawn_env);
        self.eval.spawn_all(&self.spawn_env);
    }

    /// One turn of the event loop.
    /// Handles events as they come while a plan is being sampled, polling for up to the
    /// `poll_spin_us` window after the last one; returns when idle or the window passes.
    fn poll_while_busy(
        &mut self,
        listener: &Listener<ShmService>,
        ids: &mut Vec<usize>,
    ) -> Result<(), IpcError> {
        // `held`: requests not answered yet (between two steps of a plan no work is in flight,
        // but the sampler thread's next step is due within microseconds).
        while !self.works.is_empty() || !self.held.is_empty() {
            let got = self.poll_window(listener, ids)?;
            if !got && !self.poll_for_reply() {
                break;
            }
            self.turn(ids)?;
            self.run_inline(listener)?;
            if self.shutdown || self.check_signal() {
                break;
            }
        }
        Ok(())
    }

    /// Polls for up to the `poll_spin_us` window until a sampler event (its ids land in `ids`)
    /// or a message, reply or request ([`Dispatcher::work_arrived`]) is there; whether one is.
    fn poll_window(
        &mut self,
        listener: &Listener<ShmService>,
        ids: &mut Vec<usize>,
    ) -> Result<bool, IpcError> {
        let spin = self.spin;
        ids.clear();
        let got = spin.until(|| {
            listener
                .try_wait(|a| ids.push(a.id.as_value()))
                .map_err(ipc_err("read sampler events"))?;
            Ok::<_, IpcError>((!ids.is_empty() || self.work_arrived()).then_some(()))
        })?;
        Ok(got.is_some())
    }

    /// Whether a worker's reply, a sampler thread's message or a plan request is waiting, read
    /// from shared memory and the channel directly. Why: their senders raise the sampler event
    /// only after the message is in place, and on these VMs that `sendto` plus the poller's
    /// `recvfrom` cost several µs per hand-off, ~8 hand-offs per plan step.
    fn work_arrived(&mut self) -> bool {
        if let Ok(m) = self.rx.try_recv() {
            self.early.push_back(m);
        }
        !self.early.is_empty()
            || self.den.has_reply()
            || self.eval.has_reply()
            || self.ports.plan_server.has_requests().unwrap_or(true)
    }

    /// Whether the dispatcher should keep polling past the poll window: a worker is running a
    /// job of ours (its reply is due) and a core is left for the poll. Why: a sleeping
    /// dispatcher sees a reply ~35 µs late on these VMs, and a PointMaze-setting plan's first
    /// chain job (~2.3 ms) outlasts the window; but with every core computing, a poller takes
    /// time from the workers (measured: paper setting 1.28–1.34 × in-process with it, 1.05
    /// without). A hung job still ends by `job_timeout_ms` (supervision runs every turn).
    fn poll_for_reply(&self) -> bool {
        let busy = self.den.jobs_out() + self.eval.jobs_out();
        busy > 0 && busy < self.cores
    }

    /// Whether SIGINT/SIGTERM arrived (then `signalled` stays set). The top-level wait sees a
    /// signal itself; this is for the loops that keep polling while work is out (under steady
    /// load, or during a long inline request, they may not return to it for a long time).
    /// Checked at most every [`SIGNAL_CHECK_PERIOD`]: the check is a syscall.
    fn check_signal(&mut self) -> bool {
        if !self.signalled && self.last_signal_check.elapsed() >= SIGNAL_CHECK_PERIOD {
            self.last_signal_check = Instant::now();
            // `wait(0)` reports (and consumes) a pending termination request or interrupt.
            self.signalled = self.ports.node.wait(Duration::ZERO).is_err();
        }
        self.signalled
    }

    fn turn(&mut self, ids: &[usize]) -> Result<(), IpcError> {
        self.mark_ready(ids);
        self.receive_plans()?;
        self.drain_threads()?;
        self.collect();
        if self.last_supervise.elapsed() >= Duration::from_millis(50) {
            self.supervise();
            self.last_supervise = Instant::now();
        }
        self.pump();
        Ok(())
    }

    fn mark_ready(&mut self, ids: &[usize]) {
        for &id in ids {
            self.den.mark_ready(id);
            self.eval.mark_ready(id);
        }
    }

    fn respond(&mut self, active: PlanActive, reply: &ServiceReply) {
        if !active.is_connected() {
            return;
        }
        // The reply echoes the request's tag: the client drops any reply that does not.
        let tag = *active.user_header();
        let sent = encode(reply).map_err(|e| e.to_string()).and_then(|bytes| {
            let mut r = active
                .loan_slice_uninit(bytes.len())
                .map_err(|e| format!("{e:?}"))?;
            *r.user_header_mut() = tag;
            r.write_from_slice(&bytes)
                .send()
                .map_err(|e| format!("{e:?}"))
        });
        if let Err(e) = sent {
            warn!("could not answer a client: {e}");
        }
        drop(active);
        let _ = self.ports.plan_done.notify();
    }

    fn status(&self) -> StatusReport {
        let workers: Vec<_> = self.den.status().chain(self.eval.status()).collect();
        let mut in_flight: Vec<_> = self
            .held
            .iter()
            .map(|(id, h)| InFlightStatus {
                request_id: *id,
                seed: h.seed,
                particles: h.particles,
                age_ms: h.since.elapsed().as_millis() as u64,
            })
            .collect();
        in_flight.sort_by_key(|r| r.request_id);
        StatusReport {
            service_name: self.cfg.service_name.clone(),
            pid: std::process::id(),
            x_dim: self.info.as_ref().map_or(0, |i| i.x_dim),
            cond_dim: self.info.as_ref().map_or(0, |i| i.cond_dim),
            workers,
            in_flight,
            queued_chain_jobs: self.den.queue.len(),
            queued_pair_jobs: self.eval.queue.len(),
            plans_answered: self.plans_answered,
            jobs_redispatched: self.redispatched,
            requests_cancelled: self.requests_cancelled,
            failures: self
                .den
                .failure
                .iter()
                .chain(&self.eval.failure)
                .cloned()
                .collect(),
            default_config: Some(self.cfg.sampler.clone()),
            stages: self.stages,
        }
    }

    fn receive_plans(&mut self) -> Result<(), IpcError> {
        while let Some(active) = self
            .ports
            .plan_server
            .receive()
            .map_err(ipc_err("receive plan request"))?
        {
            match decode::<ClientMessage>(active.payload()) {
                Err(e) => self.respond(
                    active,
                    &ServiceReply::Rejected {
                        reason: format!("undecodable request: {e}"),
                    },
                ),
                Ok(ClientMessage::Status) => {
                    let s = self.status();
                    self.respond(active, &ServiceReply::Status(Box::new(s)));
                }
                Ok(ClientMessage::Shutdown) => {
                    self.respond(active, &ServiceReply::ShuttingDown);
                    self.shutdown = true;
                }
                Ok(ClientMessage::Plan(order)) => self.accept(active, order),
            }
        }
        Ok(())
    }

    fn accept(&mut self, active: PlanActive, order: Box<PlanOrder>) {
        if let Some(why) = self.pool_failure() {
            let reply = ServiceReply::Failed {
                reason: why.to_string(),
            };
            self.respond(active, &reply);
            return;
        }
        let id = self.next_request;
        self.next_request += 1;
        let deadline = order.deadline_unix_ms.map(instant_of_unix_ms);
        debug!(request = id, seed = order.request.seed, "plan request");
        let client_node = active.header().node_id().value();
        self.held.insert(
            id,
            Held {
                active,
                client_node,
                seed: order.request.seed,
                particles: order.request.particles,
                since: Instant::now(),
                deadline,
            },
        );
        let job = PlanJob {
            request_id: id,
            order,
            info: self.info.clone().unwrap_or(ModelInfo {
                x_dim: 0,
                cond_dim: 0,
                schedule: NoiseSchedule::cosine(1).unwrap_or_else(|_| unreachable!()),
                min_split_rows: MIN_SPLIT_ROWS,
            }),
            defaults: self.cfg.sampler.clone(),
            deadline,
        };
        if self.info.is_some() {
            self.start_job(job);
        } else {
            // The model's dimensions are not known before a denoiser answered its info job.
            self.backlog.push(job);
        }
    }

    fn start_job(&mut self, job: PlanJob) {
        // The dispatcher thread runs one request itself (see `inline`); the others go to the
        // sampler threads, or wait for the inline slot when there are none.
        if self.threads.is_empty() || (!self.inline_busy && self.inline_queue.is_empty()) {
            self.inline_queue.push_back(job);
            return;
        }
        let id = job.request_id;
        let sent = self.job_tx.as_ref().map(|tx| tx.send(job).is_ok());
        if sent != Some(true)
            && let Some(h) = self.held.remove(&id)
        {
            self.respond(h.active, &ServiceReply::ShuttingDown);
        }
    }

    fn drain_threads(&mut self) -> Result<(), IpcError> {
        while let Some(msg) = self.early.pop_front().or_else(|| self.rx.try_recv().ok()) {
            match msg {
                ToDispatcher::Step(s) if self.pool_failure().is_some() => {
                    let why = self.pool_failure().unwrap_or_default().to_string();
                    Work::new(WorkBody::Step(s), 0).finish(Err(JobFailure::Failed(why)));
                }
                ToDispatcher::Eval(e) if self.pool_failure().is_some() => {
                    let why = self.pool_failure().unwrap_or_default().to_string();
                    Work::new(WorkBody::Eval(e), 0).finish(Err(JobFailure::Failed(why)));
                }
                ToDispatcher::Step(s) if self.cancelled.contains(&s.request_id) => {
                    Work::new(WorkBody::Step(s), 0).finish(Err(JobFailure::Cancelled));
                }
                ToDispatcher::Eval(e) if self.cancelled.contains(&e.request_id) => {
                    Work::new(WorkBody::Eval(e), 0).finish(Err(JobFailure::Cancelled));
                }
                ToDispatcher::Step(s) => self.add_step(s),
                ToDispatcher::Eval(e) => {
                    let id = self.next_work;
                    self.next_work += 1;
                    self.works.insert(id, Work::new(WorkBody::Eval(e), 1));
                    self.eval.queue.push_back(Task {
                        work: id,
                        kind: TaskKind::Eval,
                        attempts: 0,
                    });
                }
                ToDispatcher::PlanDone {
                    request_id,
                    reply,
                    stages,
                } => self.plan_done(request_id, &reply, &stages),
            }
        }
        Ok(())
    }

    /// A request's plan is finished (by a sampler thread or inline): answer its client.
    fn plan_done(&mut self, request_id: u64, reply: &ServiceReply, stages: &PlanStages) {
        if self.cancelled.remove(&request_id) {
            // Its client is gone: nobody to answer.
            return;
        }
        self.plans_answered += 1;
        if matches!(reply, ServiceReply::Plan(_)) {
            self.add_stages(stages);
        }
        if let Some(h) = self.held.remove(&request_id) {
            info!(
                request = request_id,
                ms = h.since.elapsed().as_secs_f64() * 1e3,
                "plan answered"
            );
            self.respond(h.active, reply);
        }
    }

    fn add_step(&mut self, s: Box<messages::StepWork>) {
        let id = self.next_work;
        self.next_work += 1;
        // Debug level: a span per step would cost every plan step at the default info level.
        let _span = debug_span!("step", request = s.request_id, i = s.step).entered();
        let n = s.n_chains;
        // As in-process: row blocks of at most `chain_block` rows, one per denoiser while each keeps
        // the model's `min_split_rows` (steps start only once the model is known).
        let min_rows = self
            .info
            .as_ref()
            .map_or(MIN_SPLIT_ROWS, |i| i.min_split_rows);
        let blocks = row_blocks(
            s.particles * n,
            s.chain_block,
            self.den.slots.len(),
            min_rows,
        );
        // The work is done when every pair block (one per particle a chain block touches) is.
        let mut tasks = 0;
        for (first, count) in blocks {
            let rows = chain_rows(&s, first, count);
            if s.x_dim == 0 {
                // No plan variable (MBD): nothing to denoise, straight to the pairs.
                for (b, at, cnt) in rows.segments() {
                    self.eval.queue.push_back(Task {
                        work: id,
                        kind: TaskKind::Pairs {
                            b,
                            begin: at - b * n,
                            count: cnt,
                        },
                        attempts: 0,
                    });
                    tasks += 1;
                }
            } else {
                self.den.queue.push_back(Task {
                    work: id,
                    kind: TaskKind::Chains { first, count },
                    attempts: 0,
                });
                tasks += rows.segments().count();
            }
        }
        self.works.insert(id, Work::new(WorkBody::Step(s), tasks));
        if tasks == 0 {
            self.complete(id);
        }
    }

    fn add_stages(&mut self, p: &PlanStages) {
        let us = |d: Duration| d.as_micros() as u64;
        let t = &mut self.stages;
        t.plans += 1;
        t.queue_wait_us += us(p.works.queue);
        t.denoise_us += us(p.works.denoise);
        t.evaluate_us += us(p.works.evaluate);
        t.reduce_us += us(p.total.saturating_sub(p.waited));
        t.ipc_wait_us += us(p.waited.saturating_sub(p.works.sum()));
        t.total_us += us(p.total);
        let w = &p.works.workers;
        t.denoise_busy_us += us(w.denoise_busy);
        t.denoise_cpu_us += us(w.denoise_cpu);
        t.evaluate_busy_us += us(w.evaluate_busy);
        t.evaluate_cpu_us += us(w.evaluate_cpu);
    }

    fn complete(&mut self, id: u64) {
        if let Some(w) = self.works.remove(&id) {
            w.finish(Ok(()));
        }
    }

    fn fail(&mut self, id: u64, why: JobFailure) {
        if let Some(w) = self.works.remove(&id) {
            debug!(work = id, ?why, "work failed");
            w.finish(Err(why));
        }
    }

    /// Sends queued tasks to idle workers.
    fn pump(&mut self) {
        let now = Instant::now();
        if self.info.is_none() {
            // The model's dimensions come from a denoiser's answer to an info job.
            for i in 0..self.den.slots.len() {
                if !self.den.slots[i].is_idle() {
                    continue;
                }
                let job_id = self.next_job;
                self.next_job += 1;
                let t = Task {
                    work: 0,
                    kind: TaskKind::Info,
                    attempts: 0,
                };
                match send::info(&self.den.slots[i], job_id) {
                    Ok(p) => self.den.assign(i, t, job_id, p, now),
                    Err(e) => warn!("info job: {e}"),
                }
            }
        }
        let (mut expired, mut sent) = (Vec::new(), Vec::new());
        let works = &self.works;
        if self.info.is_some() {
            self.den.pump(
                now,
                &mut self.next_job,
                |slot, task, job_id| match works.get(&task.work) {
                    None => Offer::Gone,
                    Some(w) if w.deadline().is_some_and(|d| now >= d) => Offer::Expired,
                    Some(Work {
                        body: WorkBody::Step(s),
                        ..
                    }) => match send::chains(slot, s, task.kind, job_id) {
                        Ok(p) => {
                            sent.push(task.work);
                            Offer::Sent(p)
                        }
                        Err(e) => Offer::NotSent(e),
                    },
                    Some(_) => Offer::Gone,
                },
                &mut expired,
            );
        }
        self.eval.pump(
            now,
            &mut self.next_job,
            |slot, task, job_id| match works.get(&task.work) {
                None => Offer::Gone,
                Some(w) if w.deadline().is_some_and(|d| now >= d) => Offer::Expired,
                Some(w) => {
                    let sent_job = match &w.body {
                        WorkBody::Step(s) => send::pairs(slot, s, task.kind, job_id),
                        WorkBody::Eval(e) => send::eval(slot, e, job_id),
                    };
                    match sent_job {
                        Ok(p) => {
                            sent.push(task.work);
                            Offer::Sent(p)
                        }
                        Err(e) => Offer::NotSent(e),
                    }
                }
            },
            &mut expired,
        );
        for id in sent {
            if let Some(w) = self.works.get_mut(&id) {
                w.first_sent.get_or_insert(now);
            }
        }
        for id in expired {
            self.fail(id, JobFailure::Deadline);
        }
    }

    /// Takes every finished job's reply and copies its rows into the work's buffers.
    fn collect(&mut self) {
        let mut from = 0;
        while let Some((i, task, resp)) = self.den.collect(&mut from) {
            let h = *resp.user_header();
            // Named only when a message needs it: no allocation per successful reply.
            let who = || format!("denoiser {i}");
            if task.kind == TaskKind::Info {
                self.set_info(&h, &who());
                continue;
            }
            let TaskKind::Chains { first, count } = task.kind else {
                continue;
            };
            if let Some(failure) = JobFailure::from_reply(&h, &who) {
                self.fail(task.work, failure);
                continue;
            }
            let Some(work) = self.works.get_mut(&task.work) else {
                continue;
            };
            work.chains_done = Some(Instant::now());
            work.workers.denoise_busy += Duration::from_nanos(h.busy_ns);
            work.workers.denoise_cpu += Duration::from_nanos(h.cpu_ns);
            let WorkBody::Step(s) = &mut work.body else {
                continue;
            };
            let xd = s.x_dim;
            let rows = resp.payload();
            if rows.len() != count * xd {
                let m = format!(
                    "{}: reply has {} values, expected {}",
                    who(),
                    rows.len(),
                    count * xd
                );
                self.fail(task.work, JobFailure::Failed(m));
                continue;
            }
            s.x_hat[first * xd..(first + count) * xd].copy_from_slice(rows);
            // This block's candidates are ready: its pairs can be scored while other blocks denoise.
            let n = s.n_chains;
            for (b, at, cnt) in chain_rows(s, first, count).segments() {
                self.eval.queue.push_back(Task {
                    work: task.work,
                    kind: TaskKind::Pairs {
                        b,
                        begin: at - b * n,
                        count: cnt,
                    },
                    attempts: 0,
                });
            }
        }
        let mut from = 0;
        while let Some((i, task, resp)) = self.eval.collect(&mut from) {
            let h = *resp.user_header();
            let who = || format!("evaluator {i}");
            if let Some(failure) = JobFailure::from_reply(&h, &who) {
                self.fail(task.work, failure);
                continue;
            }
            let Some(work) = self.works.get_mut(&task.work) else {
                continue;
            };
            work.workers.evaluate_busy += Duration::from_nanos(h.busy_ns);
            work.workers.evaluate_cpu += Duration::from_nanos(h.cpu_ns);
            let vals = resp.payload();
            let (dst, expected) = match (&mut work.body, task.kind) {
                (WorkBody::Step(s), TaskKind::Pairs { b, begin, count }) => {
                    let at = (b * s.n_chains + begin) * s.n_k;
                    (&mut s.log_w[at..at + count * s.n_k], count * s.n_k)
                }
                (WorkBody::Eval(e), TaskKind::Eval) => {
                    let len = e.out.len();
                    (&mut e.out[..], len)
                }
                _ => continue,
            };
            if vals.len() != expected {
                let m = format!(
                    "{}: reply has {} values, expected {expected}",
                    who(),
                    vals.len()
                );
                self.fail(task.work, JobFailure::Failed(m));
                continue;
            }
            dst.copy_from_slice(vals);
            work.pending -= 1;
            if work.pending == 0 {
                self.complete(task.work);
            }
        }
    }

    fn set_info(&mut self, h: &jm2d_client::ipc::ReplyHeader, who: &str) {
        let info = match ModelInfo::from_reply(h) {
            Ok(i) => i,
            Err(e) => {
                error!("{who} reports an unusable schedule: {e}");
                return;
            }
        };
        info!(
            x_dim = info.x_dim,
            cond_dim = info.cond_dim,
            train_steps = h.train_steps,
            min_split_rows = info.min_split_rows,
            "model info"
        );
        self.info = Some(info.clone());
        for mut job in std::mem::take(&mut self.backlog) {
            job.info = info.clone();
            self.start_job(job);
        }
    }

    /// Cancels the requests nobody waits for any more: the client's node is dead or gone (its
    /// process died: iceoryx2 keeps the request's connection open until the node is cleaned
    /// up, and then hands its slot to the next client) or the client dropped its pending
    /// request (it gave up or cancelled). Requests whose deadline passed lose their queued jobs
    /// the same way but are still answered (`DeadlinePassed`: a client may wait for it).
    /// Queued jobs are dropped and the works in flight fail, so the sampler threads stop at the
    /// next job boundary; jobs already running on a worker finish (their replies are ignored).
    fn cancel_abandoned(&mut self, now: Instant) {
        if self.held.is_empty() {
            return;
        }
        // Nodes that are alive or whose state cannot be told (not ours to judge) count as
        // present; a node that is listed dead or not at all has no process behind it. Listing
        // reads every node's files: at most every `LIVENESS_PERIOD`, not every turn.
        const LIVENESS_PERIOD: Duration = Duration::from_millis(200);
        let mut present = HashSet::new();
        let listed = if now - self.last_liveness >= LIVENESS_PERIOD {
            self.last_liveness = now;
            Node::<ShmService>::list(self.ports.node.config(), |state| {
                if !matches!(state, NodeState::Dead(_)) {
                    present.insert(state.node_id().value());
                }
                CallbackProgression::Continue
            })
            .is_ok()
        } else {
            false
        };
        let (mut gone, mut expired) = (Vec::new(), Vec::new());
        for (id, h) in &self.held {
            if listed && !present.contains(&h.client_node) {
                gone.push((*id, "client process gone"));
            } else if !h.active.is_connected() {
                gone.push((*id, "client dropped the request"));
            } else if h.deadline.is_some_and(|d| now >= d) {
                expired.push(*id);
            }
        }
        for (id, why) in gone {
            self.cancel(id, why);
        }
        for id in expired {
            self.drop_works(id, JobFailure::Deadline);
        }
    }

    /// Stops request `id` without answering it (see [`Dispatcher::cancel_abandoned`]).
    fn cancel(&mut self, id: u64, why: &str) {
        let Some(h) = self.held.remove(&id) else {
            return;
        };
        info!(
            request = id,
            why,
            ms = h.since.elapsed().as_secs_f64() * 1e3,
            "request cancelled"
        );
        self.requests_cancelled += 1;
        // Dropping the request without a response (the client does not read it).
        drop(h);
        self.backlog.retain(|j| j.request_id != id);
        self.cancelled.insert(id);
        self.drop_works(id, JobFailure::Cancelled);
    }

    /// Fails every work of request `id` with `why` and drops their queued jobs.
    fn drop_works(&mut self, id: u64, why: JobFailure) {
        let works: Vec<u64> = self
            .works
            .iter()
            .filter(|(_, w)| w.request_id() == id)
            .map(|(k, _)| *k)
            .collect();
        if works.is_empty() {
            return;
        }
        for w in works {
            self.fail(w, why.clone());
        }
        let works = &self.works;
        self.den.queue.retain(|t| works.contains_key(&t.work));
        self.eval.queue.retain(|t| works.contains_key(&t.work));
    }

    /// Restarts dead workers, re-dispatching their jobs; kills hung or never-ready ones.
    fn supervise(&mut self) {
        let now = Instant::now();
        self.cancel_abandoned(now);
        let job_timeout = Duration::from_millis(self.cfg.job_timeout_ms);
        let start_timeout = Duration::from_millis(self.cfg.worker_start_timeout_ms);
        let (mut den_orphans, mut eval_orphans) = (Vec::new(), Vec::new());
        let den_dead = self
            .den
            .supervise(now, job_timeout, start_timeout, &mut den_orphans);
        let eval_dead = self
            .eval
            .supervise(now, job_timeout, start_timeout, &mut eval_orphans);
        if den_dead || eval_dead {
            // The dead worker's node still holds its server port and shared memory: remove it so
            // the new worker can take the port at once.
            clean_dead_nodes(&self.ports.node);
        }
        self.requeue(true, den_orphans);
        self.requeue(false, eval_orphans);
        let max = self.cfg.max_start_failures;
        let gave_up = [
            self.den.give_up_on_failed_starts(max),
            self.eval.give_up_on_failed_starts(max),
        ];
        for why in gave_up.into_iter().flatten() {
            self.fail_everything(&why);
        }
        self.den.respawn_down(&self.spawn_env, now);
        self.eval.respawn_down(&self.spawn_env, now);
    }

    /// Why the service cannot plan: a pool gave up on a worker that never started.
    fn pool_failure(&self) -> Option<&str> {
        self.den.failure.as_deref().or(self.eval.failure.as_deref())
    }

    /// A pool failed: every request fails with `why` now (the ones waiting for the model's
    /// info are answered here, the sampling ones through their failed works).
    fn fail_everything(&mut self, why: &str) {
        let ids: Vec<u64> = self.works.keys().copied().collect();
        for id in ids {
            self.fail(id, JobFailure::Failed(why.to_string()));
        }
        for job in std::mem::take(&mut self.backlog) {
            if let Some(h) = self.held.remove(&job.request_id) {
                self.respond(
                    h.active,
                    &ServiceReply::Failed {
                        reason: why.to_string(),
                    },
                );
            }
        }
    }

    /// Puts a dead worker's task back at the head of its pool's queue, or fails its work when it
    /// has run out of attempts.
    fn requeue(&mut self, denoiser: bool, orphans: Vec<Orphan>) {
        let pool = if denoiser { "denoiser" } else { "evaluator" };
        for Orphan { task: t, index } in orphans {
            if t.kind == TaskKind::Info {
                continue;
            }
            if t.attempts + 1 >= self.cfg.max_job_attempts {
                self.fail(
                    t.work,
                    JobFailure::Failed(format!(
                        "{pool} {index} died; the job failed {} times",
                        t.attempts + 1
                    )),
                );
                continue;
            }
            info!(pool, index, "re-dispatching the dead worker's job");
            self.redispatched += 1;
            let t = Task {
                attempts: t.attempts + 1,
                ..t
            };
            if denoiser {
                self.den.queue.push_front(t);
            } else {
                self.eval.queue.push_front(t);
            }
        }
    }

    /// Clean shutdown: answer everyone, stop the sampler threads and the workers, and remove
    /// what killed workers left in shared memory.
    fn stop(&mut self) {
        let held: Vec<_> = self.held.drain().collect();
        for (_, h) in held {
            self.respond(h.active, &ServiceReply::ShuttingDown);
        }
        self.backlog.clear();
        self.inline_queue.clear();
        self.job_tx = None;
        let ids: Vec<u64> = self.works.keys().copied().collect();
        for id in ids {
            self.fail(id, JobFailure::Failed("service shutting down".into()));
        }
        // Sampler threads may still be reporting: keep draining until they all exited.
        for h in std::mem::take(&mut self.threads) {
            while !h.is_finished() {
                self.early.clear();
                while self.rx.try_recv().is_ok() {}
                std::thread::sleep(Duration::from_millis(5));
            }
            let _ = h.join();
        }
        self.den.request_exit();
        self.eval.request_exit();
        let start = Instant::now();
        let mut children: Vec<_> = self.den.take_children().collect();
        children.extend(self.eval.take_children());
        while !children.is_empty() && start.elapsed() < Duration::from_secs(3) {
            children.retain_mut(|c| match c.try_wait() {
                Ok(Some(_)) => {
                    // Whatever the worker left running in its group goes with it.
                    kill_group(c.id());
                    false
                }
                _ => true,
            });
            std::thread::sleep(Duration::from_millis(10));
        }
        for mut c in children {
            warn!(
                pid = c.id(),
                "worker did not exit: killing its process group"
            );
            kill_group(c.id());
            let _ = c.wait();
        }
        clean_dead_nodes(&self.ports.node);
        info!(plans = self.plans_answered, "service stopped");
    }
}
