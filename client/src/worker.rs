//! The worker harness: what a potential-evaluator process (or a custom denoiser process) runs.
//!
//! A worker opens its own job service, waits on its wake-up event (WaitSet, no polling), reads
//! each job's rows in place from shared memory, writes its result rows in place into a loaned
//! response, and raises its event on the sampler's event service. It exits on SIGINT/SIGTERM, on
//! the sampler's shutdown event, or when its parent (the supervisor) is gone.

use std::time::Duration;

use crate::ipc::ShmService;
use clap::Args;
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use jm2d_shared::chain::{ChainScratch, ChainSpec, run_chain_rows};
use jm2d_shared::{Denoiser, Potential, PotentialError};
use thiserror::Error;
use tracing::{debug, debug_span, info, info_span, warn};

use crate::ipc::{
    ChainJobHeader, EVENT_SHUTDOWN, IpcError, JobClock, JobKind, Names, PairJobHeader, ReplyHeader,
    ReplyStatus, ScheduleCode, SpinPoll, chain_schedule, chain_service, check_chain_job,
    check_pair_job, event_open, ipc_err, pair_service,
};

/// The arguments the supervisor appends to every worker's command line.
#[derive(Debug, Clone, Args)]
pub struct WorkerArgs {
    /// Instance name of the service (its `service_name`).
    #[arg(long)]
    pub service_name: String,
    /// Index of this worker within its pool (selects its job service).
    #[arg(long)]
    pub worker_index: usize,
    /// Event id this worker raises on the sampler's event service when a job is done.
    #[arg(long)]
    pub event_id: usize,
    /// Largest job payload this worker accepts, in bytes (the service's `limits.max_request_bytes`).
    #[arg(long, default_value_t = 64 << 20)]
    pub max_request_bytes: usize,
    /// After a job, poll this long (µs) for the next one before sleeping (the service's
    /// `poll_spin_us`; 0: sleep at once). See [`crate::ipc::SpinPoll`].
    #[arg(long, default_value_t = SpinPoll::DEFAULT_US)]
    pub poll_spin_us: u64,
}

/// Failure of a worker process (not of a job: job errors go back to the sampler in the reply).
#[derive(Debug, Error)]
pub enum WorkerError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("service `{0}` is not running (its job service does not exist)")]
    NoService(String),
    /// The potential asked the worker to exit after replying to its job (see
    /// [`PotentialFactory::fatal`]); the supervisor starts a fresh worker.
    #[error("the potential failed and asked for a fresh worker: {0}")]
    Fatal(String),
}

/// Builds a request's [`Potential`] from its opaque, versioned scenario-context bytes.
pub trait PotentialFactory {
    fn build(&self, ctx: &[u8]) -> Result<Box<dyn Potential>, PotentialError>;

    /// Checked after every job: `Some(reason)` makes the worker exit (after the job's reply,
    /// an error reply carrying the potential's message, has been sent) with
    /// [`WorkerError::Fatal`], so that the supervisor starts a fresh process. For potentials
    /// whose failure leaves their state suspect (the Python harness: an exception inside
    /// `log_weights`). Default: never.
    fn fatal(&self) -> Option<String> {
        None
    }
}

impl<F> PotentialFactory for F
where
    F: Fn(&[u8]) -> Result<Box<dyn Potential>, PotentialError>,
{
    fn build(&self, ctx: &[u8]) -> Result<Box<dyn Potential>, PotentialError> {
        self(ctx)
    }
}

/// What one drain of a worker's job queue did.
struct Drained {
    served: usize,
    /// Exit after notifying the sampler (a [`PotentialFactory::fatal`] potential).
    stop: bool,
}

/// The ports every worker holds.
struct WorkerPorts {
    node: Node<ShmService>,
    wake: Listener<ShmService>,
    done: Notifier<ShmService>,
    event_id: EventId,
    /// Polling for the next job after one is served.
    spin: SpinPoll,
}

impl WorkerPorts {
    fn open(wake_name: ServiceName, args: &WorkerArgs) -> Result<Self, WorkerError> {
        // Default signal handling: SIGINT/SIGTERM end the WaitSet wait and the worker exits cleanly.
        let node = crate::ipc::create_node(
            "create worker node",
            SignalHandlingMode::HandleTerminationRequests,
        )?;
        let _ = node.try_cleanup_dead_nodes();
        let no_service = || WorkerError::NoService(args.service_name.clone());
        let wake = event_open(&node, &wake_name)?
            .ok_or_else(no_service)?
            .listener_builder()
            .create()
            .map_err(ipc_err("create wake listener"))?;
        let done = event_open(&node, &Names::new(&args.service_name).sampler_events()?)?
            .ok_or_else(no_service)?
            .notifier_builder()
            .create()
            .map_err(ipc_err("create done notifier"))?;
        Ok(Self {
            node,
            wake,
            done,
            event_id: EventId::new(args.event_id),
            spin: SpinPoll::from_micros(args.poll_spin_us),
        })
    }

    fn notify_done(&self) -> Result<(), IpcError> {
        self.done
            .notify_with_custom_event_id(self.event_id)
            .map(|_| ())
            .map_err(ipc_err("notify the sampler"))
    }

    /// Runs `drain` every time a job may be waiting, until a shutdown reason.
    fn run(&self, mut drain: impl FnMut() -> Result<Drained, IpcError>) -> Result<(), WorkerError> {
        let waitset = WaitSetBuilder::new()
            .create::<ShmService>()
            .map_err(ipc_err("create waitset"))?;
        let _guard = waitset
            .attach_notification(&self.wake)
            .map_err(ipc_err("attach wake listener"))?;
        let parent = std::os::unix::process::parent_id();
        // Ready: the sampler may dispatch to us from now on.
        self.notify_done()?;
        loop {
            let r = waitset
                .wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Continue,
                    Duration::from_millis(500),
                )
                .map_err(ipc_err("wait"))?;
            if matches!(
                r,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ) {
                info!("signal received: worker exits");
                return Ok(());
            }
            let mut stop = false;
            self.wake
                .try_wait(|a| stop |= a.id.as_value() == EVENT_SHUTDOWN)
                .map_err(ipc_err("read wake events"))?;
            let mut drained = drain()?;
            if drained.served > 0 {
                self.notify_done()?;
                // The next job of a running request usually follows within the poll window:
                // catching it awake saves the idle CPU's wake-up (see `SpinPoll`).
                while !drained.stop {
                    let next = self
                        .spin
                        .until(|| drain().map(|d| (d.served > 0 || d.stop).then_some(d)))?;
                    let Some(d) = next else { break };
                    if d.served > 0 {
                        self.notify_done()?;
                    }
                    drained = d;
                }
            }
            if drained.stop {
                warn!("the potential asked for a fresh worker: worker exits");
                return Ok(());
            }
            if stop {
                info!("shutdown event: worker exits");
                return Ok(());
            }
            if std::os::unix::process::parent_id() != parent {
                warn!("supervisor is gone: worker exits");
                return Ok(());
            }
        }
    }
}

/// Sends an empty reply carrying an error.
fn reply_error<
    H: std::fmt::Debug + ZeroCopySend,
    T: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static,
>(
    req: &ActiveRequest<ShmService, [u8], H, [T], ReplyHeader>,
    job_id: u64,
    status: ReplyStatus,
    msg: &str,
) -> Result<(), IpcError> {
    debug!(job_id, msg, "job refused");
    let mut resp = req.loan_slice(0).map_err(ipc_err("loan error reply"))?;
    let h = resp.user_header_mut();
    h.job_id = job_id;
    h.set_error(status, msg);
    resp.send().map_err(ipc_err("send error reply"))
}

/// A small cache of potentials built from recent contexts (several requests may be in flight).
struct PotentialCache {
    entries: Vec<(u64, Vec<u8>, Box<dyn Potential>)>,
}

impl PotentialCache {
    const CAP: usize = 4;

    fn get(
        &mut self,
        factory: &dyn PotentialFactory,
        hash: u64,
        ctx: &[u8],
    ) -> Result<&dyn Potential, PotentialError> {
        let pos = self
            .entries
            .iter()
            .position(|(h, bytes, _)| *h == hash && bytes.as_slice() == ctx);
        let pos = match pos {
            Some(p) => p,
            None => {
                let p = factory.build(ctx)?;
                if self.entries.len() == Self::CAP {
                    self.entries.pop();
                }
                self.entries.insert(0, (hash, ctx.to_vec(), p));
                0
            }
        };
        Ok(self.entries[pos].2.as_ref())
    }
}

/// Serves a potential built per request by a [`PotentialFactory`].
///
/// ```no_run
/// use jm2d_client::{EvaluatorWorker, decode_context};
/// use jm2d_shared::{Potential, PotentialError};
/// # fn my_potential(_: f64) -> Box<dyn Potential> { unimplemented!() }
/// fn main() -> Result<(), Box<dyn std::error::Error>> {
///     EvaluatorWorker::new(|ctx: &[u8]| -> Result<Box<dyn Potential>, PotentialError> {
///         let padding: f64 = decode_context(1, ctx)?;
///         Ok(my_potential(padding))
///     })
///     .run_from_env()?;
///     Ok(())
/// }
/// ```
pub struct EvaluatorWorker<F> {
    factory: F,
}

impl<F> std::fmt::Debug for EvaluatorWorker<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EvaluatorWorker")
    }
}

#[derive(Debug, clap::Parser)]
struct BareWorkerCli {
    #[command(flatten)]
    args: WorkerArgs,
}

impl<F: PotentialFactory> EvaluatorWorker<F> {
    pub fn new(factory: F) -> Self {
        Self { factory }
    }

    /// Parses the supervisor's arguments ([`WorkerArgs`]) from the process's command line and
    /// runs until shutdown. For a binary whose only job is to be an evaluator.
    pub fn run_from_env(self) -> Result<(), WorkerError> {
        use clap::Parser;
        let cli = BareWorkerCli::parse();
        self.run(&cli.args)
    }

    /// Runs until shutdown with the given arguments.
    pub fn run(self, args: &WorkerArgs) -> Result<(), WorkerError> {
        let names = Names::new(&args.service_name);
        let span = info_span!("evaluator", index = args.worker_index);
        let _e = span.enter();
        let ports = WorkerPorts::open(names.pair_wake(args.worker_index)?, args)?;
        let service = pair_service(&ports.node, &names.pair_jobs(args.worker_index)?, false)?;
        let server = service
            .server_builder()
            .initial_max_slice_len(1024)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc_err("create evaluator server"))?;
        let mut cache = PotentialCache {
            entries: Vec::new(),
        };
        let max = args.max_request_bytes;
        info!("evaluator ready");
        ports.run(|| {
            let mut served = 0;
            while let Some(req) = server.receive().map_err(ipc_err("receive job"))? {
                serve_pair(&req, &self.factory, &mut cache, max)?;
                served += 1;
                if self.factory.fatal().is_some() {
                    // The sampler sends a worker one job at a time; one sent meanwhile is
                    // re-dispatched once this worker is gone, as after a crash.
                    return Ok(Drained { served, stop: true });
                }
            }
            Ok(Drained {
                served,
                stop: false,
            })
        })?;
        match self.factory.fatal() {
            Some(reason) => Err(WorkerError::Fatal(reason)),
            None => Ok(()),
        }
    }
}

fn serve_pair(
    req: &ActiveRequest<ShmService, [u8], PairJobHeader, [f64], ReplyHeader>,
    factory: &dyn PotentialFactory,
    cache: &mut PotentialCache,
    max_bytes: usize,
) -> Result<(), IpcError> {
    let clock = JobClock::start();
    let h = *req.user_header();
    // Per-job spans are debug level: at the default info level they cost nothing per job.
    let _span = debug_span!("pair_job", job = h.job_id, nx = h.nx, nk = h.nk).entered();
    let fail = |status, msg: String| reply_error(req, h.job_id, status, &msg);
    let job = match check_pair_job(&h, req.payload(), max_bytes) {
        Ok(j) => j,
        Err(e) => return fail(ReplyStatus::Rejected, e.to_string()),
    };
    let (ctx, xs, ks) = (job.ctx, job.xs, job.ks);
    let potential = match cache.get(factory, h.ctx_hash, ctx) {
        Ok(p) => p,
        Err(e) => return fail(ReplyStatus::Rejected, e.to_string()),
    };
    if potential.x_dim() as u64 != h.x_dim || potential.k_dim() as u64 != h.k_dim {
        return fail(
            ReplyStatus::Rejected,
            format!(
                "`k_dim`: the scenario context builds a potential over x_dim {} × k_dim {}, the request has x_dim {} × k_dim {}",
                potential.x_dim(),
                potential.k_dim(),
                h.x_dim,
                h.k_dim
            ),
        );
    }
    let (nx, nk) = (h.nx as usize, h.nk as usize);
    let mut resp = req
        .loan_slice(nx * nk)
        .map_err(ipc_err("loan log-weight reply"))?;
    // The potential writes its log-weights straight into shared memory.
    let res = potential.log_weights(xs, nx, ks, nk, resp.payload_mut());
    let res = res.and_then(|_| jm2d_shared::backend::check_no_nan(resp.payload(), 0));
    match res {
        Ok(()) => {
            let r = resp.user_header_mut();
            r.job_id = h.job_id;
            clock.stamp(r);
            resp.send().map_err(ipc_err("send log-weights"))
        }
        Err(e) => {
            drop(resp);
            fail(ReplyStatus::Failed, e.to_string())
        }
    }
}

/// Serves any [`Denoiser`] as a denoiser worker: runs [`run_chain_job`] and writes the x̂0 rows
/// into the loaned reply.
pub struct DenoiserWorker<D: ?Sized> {
    denoiser: Box<D>,
}

impl<D: ?Sized> std::fmt::Debug for DenoiserWorker<D> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DenoiserWorker")
    }
}

/// The spec of the previous job, reused while requests repeat it.
struct SpecCache {
    alphas: Vec<f64>,
    timesteps: Vec<u64>,
    spec: Option<ChainSpec>,
    /// The job's chain rows (chain_count × x_dim) while they are denoised: the chains iterate in
    /// this private buffer and are copied into the loaned reply once at the end. Measured: with
    /// the chains iterating in the loaned reply itself, the worker's denoise stage was ~30 %
    /// slower than the same chains in-process (paper setting, 1 worker vs 1 thread: 484 vs 376
    /// ms per plan; 379 ms with this buffer) with the same instruction profile.
    rows: Vec<f32>,
}

impl<D: Denoiser + ?Sized> DenoiserWorker<D> {
    /// A worker for `denoiser` (a `Box<dyn Denoiser>` works too).
    pub fn new(denoiser: Box<D>) -> Self {
        Self { denoiser }
    }

    /// Parses [`WorkerArgs`] from the command line and runs until shutdown.
    pub fn run_from_env(self) -> Result<(), WorkerError> {
        use clap::Parser;
        let cli = BareWorkerCli::parse();
        self.run(&cli.args)
    }

    /// Runs until shutdown with the given arguments.
    pub fn run(self, args: &WorkerArgs) -> Result<(), WorkerError> {
        let names = Names::new(&args.service_name);
        let span = info_span!("denoiser", index = args.worker_index);
        let _e = span.enter();
        let ports = WorkerPorts::open(names.chain_wake(args.worker_index)?, args)?;
        let service = chain_service(&ports.node, &names.chain_jobs(args.worker_index)?, false)?;
        let server = service
            .server_builder()
            .initial_max_slice_len(1024)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc_err("create denoiser server"))?;
        let mut scratch = ChainScratch::default();
        let mut cache = SpecCache {
            alphas: Vec::new(),
            timesteps: Vec::new(),
            spec: None,
            rows: Vec::new(),
        };
        let max = args.max_request_bytes;
        info!(
            x_dim = self.denoiser.x_dim(),
            cond_dim = self.denoiser.cond_dim(),
            "denoiser ready"
        );
        ports.run(|| {
            let mut served = 0;
            while let Some(req) = server.receive().map_err(ipc_err("receive job"))? {
                self.serve(&req, &mut scratch, &mut cache, max)?;
                served += 1;
            }
            Ok(Drained {
                served,
                stop: false,
            })
        })
    }

    fn serve(
        &self,
        req: &ActiveRequest<ShmService, [u8], ChainJobHeader, [f32], ReplyHeader>,
        scratch: &mut ChainScratch,
        cache: &mut SpecCache,
        max_bytes: usize,
    ) -> Result<(), IpcError> {
        let clock = JobClock::start();
        let h = *req.user_header();
        let fail = |status, msg: String| reply_error(req, h.job_id, status, &msg);
        let (xd, cd) = (self.denoiser.x_dim(), self.denoiser.cond_dim());
        let job = match check_chain_job(&h, req.payload(), xd, cd, max_bytes) {
            Ok(j) => j,
            Err(e) => return fail(ReplyStatus::Rejected, e.to_string()),
        };
        if job.kind == JobKind::Info {
            let mut resp = req.loan_slice(0).map_err(ipc_err("loan info reply"))?;
            let r = resp.user_header_mut();
            r.job_id = h.job_id;
            r.x_dim = xd as u64;
            r.cond_dim = cd as u64;
            let s = self.denoiser.train_schedule();
            r.train_steps = s.train_steps() as u64;
            r.flops_per_row = self.denoiser.flops_per_row().unwrap_or(0.0);
            ScheduleCode::encode(s.kind(), r);
            return resp.send().map_err(ipc_err("send info reply"));
        }
        let _span = debug_span!(
            "chain_job",
            job = h.job_id,
            step = h.step,
            particle = h.particle,
            chains = h.chain_count
        )
        .entered();
        if cache.spec.is_none() || cache.alphas != job.alphas || cache.timesteps != job.timesteps {
            match chain_schedule(&job) {
                Ok(schedule) => {
                    cache.alphas = job.alphas.to_vec();
                    cache.timesteps = job.timesteps.to_vec();
                    cache.spec = Some(ChainSpec {
                        schedule,
                        substeps: h.substeps as usize,
                        estimator: job.estimator,
                        eta: h.eta,
                        stride: h.stride as usize,
                        clip: None,
                        noise_scale: 1.0,
                    });
                }
                Err(e) => return fail(ReplyStatus::Rejected, e.to_string()),
            }
        }
        let Some(spec) = cache.spec.as_mut() else {
            return fail(ReplyStatus::Failed, "no spec".into());
        };
        spec.estimator = job.estimator;
        spec.substeps = h.substeps as usize;
        spec.eta = h.eta;
        spec.noise_scale = h.noise_scale;
        spec.stride = h.stride as usize;
        spec.clip = (h.has_clip != 0).then_some(h.clip);
        let (rows, x_start, cond) = (job.rows, job.x_start, job.cond);
        let mut resp = req
            .loan_slice(rows.count * xd)
            .map_err(ipc_err("loan x̂0 reply"))?;
        let work = &mut cache.rows;
        work.clear();
        work.resize(rows.count * xd, 0.0);
        match run_chain_rows(&*self.denoiser, spec, &rows, x_start, cond, work, scratch) {
            Ok(()) => {
                resp.payload_mut().copy_from_slice(work);
                let r = resp.user_header_mut();
                r.job_id = h.job_id;
                clock.stamp(r);
                resp.send().map_err(ipc_err("send x̂0 rows"))
            }
            Err(e) => {
                drop(resp);
                fail(ReplyStatus::Failed, e.to_string())
            }
        }
    }
}
