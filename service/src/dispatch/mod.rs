//! The dispatcher: the sampler process's event loop. It owns every iceoryx2 port of the process
//! (they are bound to their thread), answers controllers, splits each step into chain blocks and
//! pair blocks, keeps both worker pools busy, and supervises the worker processes.
//!
//! Pipelining: a step's chain blocks go to the denoiser pool; as soon as one block's x̂0 rows are
//! back, its pairs go to the evaluator pool while other blocks are still denoising. Several
//! requests (one sampler thread each) share the pools through the same queues.

pub mod messages;
mod pool;
mod send;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use jm2d_client::ServiceConfig;
use jm2d_client::ipc::{
    ChainJobHeader, IpcError, Names, PairJobHeader, PlanServer, chain_service, event_create,
    ipc_err, pair_service, plan_service, worker_event_id,
};
use jm2d_client::proto::{
    ClientMessage, InFlightStatus, PlanOrder, ServiceReply, StatusReport, decode, encode,
};
use jm2d_shared::NoiseSchedule;
use jm2d_shared::schedule::ScheduleKind;
use tracing::{debug, error, info, info_span, warn};

use messages::{JobFailure, ModelInfo, PlanJob, StepOutcome, ToDispatcher};
use pool::{Slot, SlotState, SpawnSpec, Task, TaskKind};

use crate::sampler_thread::sampler_thread;

type DenSlot = Slot<ChainJobHeader, f32>;
type EvalSlot = Slot<PairJobHeader, f64>;
type PlanActive = ActiveRequest<ipc::Service, [u8], (), [u8], ()>;

/// A work the dispatcher is running: its buffers and how many tasks are still out.
enum WorkBody {
    Step(Box<messages::StepWork>),
    Eval(Box<messages::EvalWork>),
}

struct Work {
    body: WorkBody,
    pending: usize,
}

impl Work {
    fn deadline(&self) -> Option<Instant> {
        match &self.body {
            WorkBody::Step(s) => s.deadline,
            WorkBody::Eval(e) => e.deadline,
        }
    }
    fn finish(self, result: Result<(), JobFailure>) {
        let (reply, outcome) = match self.body {
            WorkBody::Step(s) => {
                let s = *s;
                (
                    s.reply,
                    StepOutcome {
                        result,
                        x_hat: s.x_hat,
                        log_w: s.log_w,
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
    seed: u64,
    particles: usize,
    since: Instant,
}

/// Errors that stop the service.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("a service named `{0}` is already running")]
    NameInUse(String),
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
    exe: PathBuf,
    node: Node<ipc::Service>,
    plan_server: PlanServer,
    plan_done: Notifier<ipc::Service>,
    den: Vec<DenSlot>,
    eval: Vec<EvalSlot>,
    chain_q: VecDeque<Task>,
    pair_q: VecDeque<Task>,
    works: HashMap<u64, Work>,
    next_work: u64,
    next_job: u64,
    held: HashMap<u64, Held>,
    backlog: Vec<PlanJob>,
    next_request: u64,
    info: Option<ModelInfo>,
    rx: Receiver<ToDispatcher>,
    job_tx: Option<Sender<PlanJob>>,
    threads: Vec<JoinHandle<()>>,
    plans_answered: u64,
    redispatched: u64,
    shutdown: bool,
    last_supervise: Instant,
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
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(ipc_err("create sampler node"))?;
    clean_dead_nodes(&node);
    let (d, e) = (cfg.denoiser.workers, cfg.evaluator.workers);
    let plan = match plan_service(
        &node,
        &names.plan()?,
        Some((cfg.max_clients, cfg.max_requests_per_client)),
    ) {
        Ok(Some(p)) => p,
        Ok(None) => unreachable!("create never answers None"),
        Err(err) if err.detail.contains("AlreadyExists") => {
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
    let mut services = Vec::new();
    let mut den = Vec::with_capacity(d);
    for i in 0..d {
        let svc = chain_service(&node, &names.chain_jobs(i)?, true)?;
        let client = svc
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
        den.push(DenSlot {
            pool: "denoiser",
            index: i,
            event_id: worker_event_id(i),
            client,
            wake,
            child: None,
            state: SlotState::Down {
                since: Instant::now(),
            },
            job: None,
            restarts: 0,
            jobs_done: 0,
        });
    }
    let mut eval = Vec::with_capacity(e);
    for i in 0..e {
        let svc = pair_service(&node, &names.pair_jobs(i)?, true)?;
        let client = svc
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
        eval.push(EvalSlot {
            pool: "evaluator",
            index: i,
            event_id: worker_event_id(d + i),
            client,
            wake,
            child: None,
            state: SlotState::Down {
                since: Instant::now(),
            },
            job: None,
            restarts: 0,
            jobs_done: 0,
        });
    }

    let (tx, rx) = mpsc::channel();
    let (job_tx, job_rx) = mpsc::channel::<PlanJob>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let mut threads = Vec::new();
    for t in 0..cfg.max_in_flight {
        let (names, jobs, tx, limits) = (
            names.clone(),
            job_rx.clone(),
            tx.clone(),
            cfg.limits.clone(),
        );
        let h = std::thread::Builder::new()
            .name(format!("jm2d-sampler-{t}"))
            .spawn(move || {
                if let Err(e) = sampler_thread(t, names, jobs, tx, limits) {
                    error!(thread = t, "sampler thread failed: {e}");
                }
            })
            .map_err(|e| IpcError {
                context: "spawn sampler thread".into(),
                detail: e.to_string(),
            })?;
        threads.push(h);
    }
    drop(tx);

    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("jm2d-service"));
    let mut disp = Dispatcher {
        cfg,
        exe,
        node,
        plan_server,
        plan_done,
        den,
        eval,
        chain_q: VecDeque::new(),
        pair_q: VecDeque::new(),
        works: HashMap::new(),
        next_work: 1,
        next_job: 1,
        held: HashMap::new(),
        backlog: Vec::new(),
        next_request: 1,
        info: None,
        rx,
        job_tx: Some(job_tx),
        threads,
        plans_answered: 0,
        redispatched: 0,
        shutdown: false,
        last_supervise: Instant::now(),
    };
    disp.spawn_all();
    info!(service = %disp.cfg.service_name, denoisers = d, evaluators = e, "service up");

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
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
        if disp.shutdown {
            info!("shutdown requested by a client");
            break Ok(());
        }
    };
    disp.stop();
    drop(services);
    result
}

/// Removes what dead processes (a crashed sampler, killed workers) left in shared memory.
pub fn clean_dead_nodes(node: &Node<ipc::Service>) {
    let mut dead = 0usize;
    let _ = Node::<ipc::Service>::list(node.config(), |state| {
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
    fn spawn_spec(&self, pool: &'static str) -> (Vec<String>, usize) {
        let cmd = if pool == "denoiser" {
            self.cfg.denoiser.command.clone()
        } else {
            self.cfg.evaluator.command.clone()
        };
        (cmd, self.cfg.limits.max_request_bytes)
    }

    fn spawn_all(&mut self) {
        let (dc, max) = self.spawn_spec("denoiser");
        let (ec, _) = self.spawn_spec("evaluator");
        let name = self.cfg.service_name.clone();
        let exe = self.exe.clone();
        for s in &mut self.den {
            s.spawn(&SpawnSpec {
                command: &dc,
                exe: &exe,
                service_name: &name,
                max_request_bytes: max,
            });
        }
        for s in &mut self.eval {
            s.spawn(&SpawnSpec {
                command: &ec,
                exe: &exe,
                service_name: &name,
                max_request_bytes: max,
            });
        }
    }

    /// One turn of the event loop.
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
        for id in ids {
            for s in &mut self.den {
                if s.event_id == *id && matches!(s.state, SlotState::Starting { .. }) {
                    info!(pool = s.pool, index = s.index, "worker ready");
                    s.state = SlotState::Idle;
                }
            }
            for s in &mut self.eval {
                if s.event_id == *id && matches!(s.state, SlotState::Starting { .. }) {
                    info!(pool = s.pool, index = s.index, "worker ready");
                    s.state = SlotState::Idle;
                }
            }
        }
    }

    fn respond(&mut self, active: PlanActive, reply: &ServiceReply) {
        if !active.is_connected() {
            return;
        }
        let sent = encode(reply).map_err(|e| e.to_string()).and_then(|bytes| {
            let r = active
                .loan_slice_uninit(bytes.len())
                .map_err(|e| format!("{e:?}"))?;
            r.write_from_slice(&bytes)
                .send()
                .map_err(|e| format!("{e:?}"))
        });
        if let Err(e) = sent {
            warn!("could not answer a client: {e}");
        }
        drop(active);
        let _ = self.plan_done.notify();
    }

    fn status(&self) -> StatusReport {
        let mut workers: Vec<_> = self.den.iter().map(|s| s.status()).collect();
        workers.extend(self.eval.iter().map(|s| s.status()));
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
            queued_chain_jobs: self.chain_q.len(),
            queued_pair_jobs: self.pair_q.len(),
            plans_answered: self.plans_answered,
            jobs_redispatched: self.redispatched,
            default_config: Some(self.cfg.sampler.clone()),
        }
    }

    fn receive_plans(&mut self) -> Result<(), IpcError> {
        while let Some(active) = self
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
        let id = self.next_request;
        self.next_request += 1;
        let deadline = order.deadline_unix_ms.map(instant_of_unix_ms);
        debug!(request = id, seed = order.request.seed, "plan request");
        self.held.insert(
            id,
            Held {
                active,
                seed: order.request.seed,
                particles: order.request.particles,
                since: Instant::now(),
            },
        );
        let job = PlanJob {
            request_id: id,
            order,
            info: self.info.clone().unwrap_or(ModelInfo {
                x_dim: 0,
                cond_dim: 0,
                schedule: NoiseSchedule::cosine(1).unwrap_or_else(|_| unreachable!()),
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
        let id = job.request_id;
        let sent = self.job_tx.as_ref().map(|tx| tx.send(job).is_ok());
        if sent != Some(true)
            && let Some(h) = self.held.remove(&id)
        {
            self.respond(h.active, &ServiceReply::ShuttingDown);
        }
    }

    fn drain_threads(&mut self) -> Result<(), IpcError> {
        while let Ok(msg) = self.rx.try_recv() {
            match msg {
                ToDispatcher::Step(s) => self.add_step(s),
                ToDispatcher::Eval(e) => {
                    let id = self.next_work;
                    self.next_work += 1;
                    self.works.insert(
                        id,
                        Work {
                            body: WorkBody::Eval(e),
                            pending: 1,
                        },
                    );
                    self.pair_q.push_back(Task {
                        work: id,
                        kind: TaskKind::Eval,
                        attempts: 0,
                    });
                }
                ToDispatcher::PlanDone { request_id, reply } => {
                    self.plans_answered += 1;
                    if let Some(h) = self.held.remove(&request_id) {
                        info!(
                            request = request_id,
                            ms = h.since.elapsed().as_secs_f64() * 1e3,
                            "plan answered"
                        );
                        self.respond(h.active, &reply);
                    }
                }
            }
        }
        Ok(())
    }

    fn add_step(&mut self, s: Box<messages::StepWork>) {
        let id = self.next_work;
        self.next_work += 1;
        let _span = info_span!("step", request = s.request_id, i = s.step).entered();
        let (bsz, n, block) = (s.particles, s.n_chains, s.chain_block.max(1));
        let mut tasks = 0;
        for b in 0..bsz {
            let mut begin = 0;
            while begin < n {
                let count = block.min(n - begin);
                let kind = if s.x_dim == 0 {
                    // No plan variable (MBD): nothing to denoise, straight to the pairs.
                    TaskKind::Pairs { b, begin, count }
                } else {
                    TaskKind::Chains { b, begin, count }
                };
                let t = Task {
                    work: id,
                    kind,
                    attempts: 0,
                };
                if s.x_dim == 0 {
                    self.pair_q.push_back(t);
                } else {
                    self.chain_q.push_back(t);
                }
                tasks += 1;
                begin += count;
            }
        }
        self.works.insert(
            id,
            Work {
                body: WorkBody::Step(s),
                pending: tasks,
            },
        );
        if tasks == 0 {
            self.complete(id);
        }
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
        for i in 0..self.den.len() {
            if !self.den[i].is_idle() {
                continue;
            }
            if self.info.is_none() {
                let job_id = self.next_job;
                self.next_job += 1;
                let t = Task {
                    work: 0,
                    kind: TaskKind::Info,
                    attempts: 0,
                };
                match send::info(&self.den[i], job_id) {
                    Ok(p) => {
                        self.den[i].job = Some((t, job_id, p));
                        self.den[i].state = SlotState::Busy { since: now };
                    }
                    Err(e) => warn!("info job: {e}"),
                }
                continue;
            }
            while let Some(task) = self.chain_q.pop_front() {
                let Some(work) = self.works.get(&task.work) else {
                    continue;
                };
                if work.deadline().is_some_and(|d| now >= d) {
                    self.fail(task.work, JobFailure::Deadline);
                    continue;
                }
                let job_id = self.next_job;
                self.next_job += 1;
                let WorkBody::Step(s) = &work.body else {
                    continue;
                };
                match send::chains(&self.den[i], s, task.kind, job_id) {
                    Ok(p) => {
                        self.den[i].job = Some((task, job_id, p));
                        self.den[i].state = SlotState::Busy { since: now };
                    }
                    Err(e) => {
                        warn!(index = i, "cannot send a chain job: {e}");
                        self.chain_q.push_front(task);
                    }
                }
                break;
            }
        }
        for i in 0..self.eval.len() {
            if !self.eval[i].is_idle() {
                continue;
            }
            while let Some(task) = self.pair_q.pop_front() {
                let Some(work) = self.works.get(&task.work) else {
                    continue;
                };
                if work.deadline().is_some_and(|d| now >= d) {
                    self.fail(task.work, JobFailure::Deadline);
                    continue;
                }
                let job_id = self.next_job;
                self.next_job += 1;
                let sent = match &work.body {
                    WorkBody::Step(s) => send::pairs(&self.eval[i], s, task.kind, job_id),
                    WorkBody::Eval(e) => send::eval(&self.eval[i], e, job_id),
                };
                match sent {
                    Ok(p) => {
                        self.eval[i].job = Some((task, job_id, p));
                        self.eval[i].state = SlotState::Busy { since: now };
                    }
                    Err(e) => {
                        warn!(index = i, "cannot send a pair job: {e}");
                        self.pair_q.push_front(task);
                    }
                }
                break;
            }
        }
    }

    /// Takes every finished job's reply and copies its rows into the work's buffers.
    fn collect(&mut self) {
        for i in 0..self.den.len() {
            let got = match &self.den[i].job {
                Some((_, _, p)) => p.receive(),
                None => continue,
            };
            let resp = match got {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    warn!(index = i, "receive from denoiser: {e:?}");
                    continue;
                }
            };
            let Some((task, job_id, _pending)) = self.den[i].job.take() else {
                continue;
            };
            self.den[i].state = SlotState::Idle;
            self.den[i].jobs_done += 1;
            let h = *resp.user_header();
            if h.job_id != job_id {
                warn!(
                    index = i,
                    got = h.job_id,
                    expected = job_id,
                    "stale reply ignored"
                );
                continue;
            }
            // Named only when a message needs it: no allocation per successful reply.
            let who = || format!("denoiser {i}");
            if task.kind == TaskKind::Info {
                self.set_info(&h, &who());
                continue;
            }
            let TaskKind::Chains { b, begin, count } = task.kind else {
                continue;
            };
            if let Some(failure) = JobFailure::from_reply(&h, &who) {
                self.fail(task.work, failure);
                continue;
            }
            let Some(Work {
                body: WorkBody::Step(s),
                ..
            }) = self.works.get_mut(&task.work)
            else {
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
            let at = (b * s.n_chains + begin) * xd;
            s.x_hat[at..at + count * xd].copy_from_slice(rows);
            // This block's candidates are ready: its pairs can be scored while other blocks denoise.
            self.pair_q.push_back(Task {
                work: task.work,
                kind: TaskKind::Pairs { b, begin, count },
                attempts: 0,
            });
        }
        for i in 0..self.eval.len() {
            let got = match &self.eval[i].job {
                Some((_, _, p)) => p.receive(),
                None => continue,
            };
            let resp = match got {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    warn!(index = i, "receive from evaluator: {e:?}");
                    continue;
                }
            };
            let Some((task, job_id, _pending)) = self.eval[i].job.take() else {
                continue;
            };
            self.eval[i].state = SlotState::Idle;
            self.eval[i].jobs_done += 1;
            let h = *resp.user_header();
            if h.job_id != job_id {
                warn!(
                    index = i,
                    got = h.job_id,
                    expected = job_id,
                    "stale reply ignored"
                );
                continue;
            }
            let who = || format!("evaluator {i}");
            if let Some(failure) = JobFailure::from_reply(&h, &who) {
                self.fail(task.work, failure);
                continue;
            }
            let Some(work) = self.works.get_mut(&task.work) else {
                continue;
            };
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
        let kind = if h.schedule_kind == 0 {
            ScheduleKind::Cosine
        } else {
            ScheduleKind::LinearBeta {
                beta_start: h.beta_start,
                beta_end: h.beta_end,
            }
        };
        let schedule = match NoiseSchedule::new(kind, h.train_steps as usize) {
            Ok(s) => s,
            Err(e) => {
                error!("{who} reports an unusable schedule: {e}");
                return;
            }
        };
        let info = ModelInfo {
            x_dim: h.x_dim as usize,
            cond_dim: h.cond_dim as usize,
            schedule,
        };
        info!(
            x_dim = info.x_dim,
            cond_dim = info.cond_dim,
            train_steps = h.train_steps,
            "model info"
        );
        self.info = Some(info.clone());
        for mut job in std::mem::take(&mut self.backlog) {
            job.info = info.clone();
            self.start_job(job);
        }
    }

    /// Restarts dead workers, re-dispatching their jobs; kills hung or never-ready ones.
    fn supervise(&mut self) {
        let now = Instant::now();
        let job_timeout = Duration::from_millis(self.cfg.job_timeout_ms);
        let start_timeout = Duration::from_millis(self.cfg.worker_start_timeout_ms);
        let mut orphaned: Vec<(Task, &'static str, usize)> = Vec::new();
        let mut any_dead = false;
        macro_rules! check {
            ($slots:expr) => {
                for s in $slots.iter_mut() {
                    if let Some(c) = s.child.as_mut() {
                        match c.try_wait() {
                            Ok(Some(status)) => {
                                warn!(pool = s.pool, index = s.index, %status, "worker died");
                                s.child = None;
                                s.restarts += 1;
                                any_dead = true;
                                if let Some((t, _, _)) = s.job.take() {
                                    orphaned.push((t, s.pool, s.index));
                                }
                                s.state = SlotState::Down { since: now - Duration::from_secs(1) };
                            }
                            Ok(None) => {
                                let hung = matches!(s.state, SlotState::Busy { since } if now - since > job_timeout);
                                let stuck = matches!(s.state, SlotState::Starting { since } if now - since > start_timeout);
                                if hung || stuck {
                                    warn!(pool = s.pool, index = s.index, hung, stuck, "killing worker");
                                    let _ = c.kill();
                                }
                            }
                            Err(e) => warn!(pool = s.pool, index = s.index, "try_wait: {e}"),
                        }
                    }
                }
            };
        }
        check!(self.den);
        check!(self.eval);
        if any_dead {
            // The dead worker's node still holds its server port and shared memory: remove it so
            // the new worker can take the port at once.
            clean_dead_nodes(&self.node);
        }
        for (t, pool, index) in orphaned {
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
            if pool == "denoiser" {
                self.chain_q.push_front(t);
            } else {
                self.pair_q.push_front(t);
            }
        }
        let (dc, max) = self.spawn_spec("denoiser");
        let (ec, _) = self.spawn_spec("evaluator");
        let name = self.cfg.service_name.clone();
        let exe = self.exe.clone();
        let again = |since: Instant| now - since >= Duration::from_millis(500);
        for s in &mut self.den {
            if let SlotState::Down { since } = s.state
                && again(since)
            {
                s.spawn(&SpawnSpec {
                    command: &dc,
                    exe: &exe,
                    service_name: &name,
                    max_request_bytes: max,
                });
            }
        }
        for s in &mut self.eval {
            if let SlotState::Down { since } = s.state
                && again(since)
            {
                s.spawn(&SpawnSpec {
                    command: &ec,
                    exe: &exe,
                    service_name: &name,
                    max_request_bytes: max,
                });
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
        self.job_tx = None;
        let ids: Vec<u64> = self.works.keys().copied().collect();
        for id in ids {
            self.fail(id, JobFailure::Failed("service shutting down".into()));
        }
        // Sampler threads may still be reporting: keep draining until they all exited.
        for h in std::mem::take(&mut self.threads) {
            while !h.is_finished() {
                while self.rx.try_recv().is_ok() {}
                std::thread::sleep(Duration::from_millis(5));
            }
            let _ = h.join();
        }
        for s in &self.den {
            s.request_exit();
        }
        for s in &self.eval {
            s.request_exit();
        }
        let start = Instant::now();
        let mut children: Vec<_> = self
            .den
            .iter_mut()
            .filter_map(|s| s.child.take())
            .chain(self.eval.iter_mut().filter_map(|s| s.child.take()))
            .collect();
        while !children.is_empty() && start.elapsed() < Duration::from_secs(3) {
            children.retain_mut(|c| !matches!(c.try_wait(), Ok(Some(_))));
            std::thread::sleep(Duration::from_millis(10));
        }
        for mut c in children {
            warn!(pid = c.id(), "worker did not exit: killing it");
            let _ = c.kill();
            let _ = c.wait();
        }
        clean_dead_nodes(&self.node);
        info!(plans = self.plans_answered, "service stopped");
    }
}
