//! [`ServiceBackend`]: the [`StepBackend`] the sampler threads run `Jm2dSampler` over. Every step's
//! chain blocks and pair blocks go to the dispatcher, which runs them on the worker processes.
//! Same sampler code as in-process, same [`ChainJob`](jm2d_shared::ChainJob)s, so the same plan.

use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::time::{Duration, Instant};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use jm2d_client::ipc::{EVENT_WAKE, ShmService, SpinPoll, fnv1a};
use jm2d_shared::backend::{StepBackend, StepInput};
use jm2d_shared::chain::ChainSpec;
use jm2d_shared::{NoiseSchedule, SampleError};
use thiserror::Error;

use crate::dispatch::messages::{
    EvalWork, JobFailure, ModelInfo, StepOutcome, StepWork, ToDispatcher, WorkStages,
};

/// Why the service backend could not produce a step (carried in [`SampleError::Backend`]).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum BackendError {
    #[error("deadline passed")]
    Deadline,
    #[error("{0}")]
    Rejected(String),
    #[error("{0}")]
    Failed(String),
    #[error("the dispatcher is gone (service shutting down)")]
    Disconnected,
    #[error("the request was cancelled (its client is gone)")]
    Cancelled,
}

/// How a [`ServiceBackend`] hands its works to the dispatcher and waits for their outcomes.
///
/// Two implementations: [`ThreadLink`] for a sampler thread (a channel plus the event that wakes
/// the dispatcher thread) and the dispatcher's own inline link, which runs one request on the
/// dispatcher thread itself and turns the event loop while it waits (two hand-offs per step
/// fewer, and one polling thread fewer on the cores).
pub trait WorkLink: std::fmt::Debug {
    /// Hands a work to the dispatcher.
    fn send(&mut self, msg: ToDispatcher) -> Result<(), BackendError>;
    /// Waits for the outcome of the work last sent (arriving on `rx`) until `deadline`.
    fn wait(
        &mut self,
        rx: &Receiver<StepOutcome>,
        deadline: Option<Instant>,
    ) -> Result<StepOutcome, BackendError>;
}

/// A sampler thread's link: the channel to the dispatcher plus the event that wakes it.
pub struct ThreadLink {
    pub tx: Sender<ToDispatcher>,
    pub wake: Notifier<ShmService>,
    /// Polling for a work's outcome before blocking on it.
    pub spin: SpinPoll,
}

impl std::fmt::Debug for ThreadLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ThreadLink")
    }
}

impl WorkLink for ThreadLink {
    fn send(&mut self, msg: ToDispatcher) -> Result<(), BackendError> {
        self.tx.send(msg).map_err(|_| BackendError::Disconnected)?;
        self.wake
            .notify_with_custom_event_id(EventId::new(EVENT_WAKE))
            .map_err(|_| BackendError::Disconnected)?;
        Ok(())
    }

    fn wait(
        &mut self,
        rx: &Receiver<StepOutcome>,
        deadline: Option<Instant>,
    ) -> Result<StepOutcome, BackendError> {
        // A step's outcome is often due within the poll window: wait for it awake.
        let early = self.spin.until(|| match rx.try_recv() {
            Ok(o) => Ok(Some(o)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(BackendError::Disconnected),
        })?;
        match (early, deadline) {
            (Some(o), _) => Ok(o),
            (None, Some(d)) => rx
                .recv_timeout(d.saturating_duration_since(Instant::now()))
                .map_err(|e| match e {
                    RecvTimeoutError::Timeout => BackendError::Deadline,
                    RecvTimeoutError::Disconnected => BackendError::Disconnected,
                }),
            (None, None) => rx.recv().map_err(|_| BackendError::Disconnected),
        }
    }
}

/// The IPC step backend of one request.
#[derive(Debug)]
pub struct ServiceBackend<'a, L: WorkLink> {
    link: &'a mut L,
    request_id: u64,
    x_dim: usize,
    k_dim: usize,
    cond_dim: usize,
    schedule: NoiseSchedule,
    chain_block: usize,
    context: Arc<Vec<u8>>,
    context_hash: u64,
    deadline: Option<Instant>,
    cond: Option<Arc<Vec<f32>>>,
    buffers: (Vec<f32>, Vec<f64>),
    /// Time spent waiting on works, and the dispatcher's stages of them.
    waited: Duration,
    stages: WorkStages,
}

fn backend_err(e: BackendError) -> SampleError {
    SampleError::Backend(Box::new(e))
}

impl<'a, L: WorkLink> ServiceBackend<'a, L> {
    pub fn new(
        link: &'a mut L,
        request_id: u64,
        info: &ModelInfo,
        k_dim: usize,
        chain_block: usize,
        context: Vec<u8>,
        deadline: Option<Instant>,
    ) -> Self {
        let context_hash = fnv1a(&context);
        Self {
            link,
            request_id,
            x_dim: info.x_dim,
            k_dim,
            cond_dim: info.cond_dim,
            schedule: info.schedule.clone(),
            chain_block: chain_block.max(1),
            context: Arc::new(context),
            context_hash,
            deadline,
            cond: None,
            buffers: (Vec::new(), Vec::new()),
            waited: Duration::ZERO,
            stages: WorkStages::default(),
        }
    }

    /// Time spent waiting on works so far, and the dispatcher's stages of them.
    pub fn waited(&self) -> (Duration, WorkStages) {
        (self.waited, self.stages)
    }

    fn check_deadline(&self) -> Result<(), SampleError> {
        match self.deadline {
            Some(d) if Instant::now() >= d => Err(backend_err(BackendError::Deadline)),
            _ => Ok(()),
        }
    }

    /// Sends a work and waits until its outcome (or the deadline).
    fn round_trip(
        &mut self,
        make: impl FnOnce(Sender<StepOutcome>) -> ToDispatcher,
    ) -> Result<StepOutcome, SampleError> {
        self.check_deadline()?;
        let (tx, rx) = mpsc::channel();
        let start = Instant::now();
        self.link.send(make(tx)).map_err(backend_err)?;
        let outcome = self.link.wait(&rx, self.deadline).map_err(backend_err)?;
        self.waited += start.elapsed();
        self.stages.add(&outcome.stages);
        match &outcome.result {
            Ok(()) => Ok(outcome),
            Err(JobFailure::Deadline) => Err(backend_err(BackendError::Deadline)),
            Err(JobFailure::Cancelled) => Err(backend_err(BackendError::Cancelled)),
            Err(JobFailure::Rejected(m)) => Err(backend_err(BackendError::Rejected(m.clone()))),
            Err(JobFailure::Failed(m)) => Err(backend_err(BackendError::Failed(m.clone()))),
        }
    }
}

impl<L: WorkLink> StepBackend for ServiceBackend<'_, L> {
    fn x_dim(&self) -> usize {
        self.x_dim
    }
    fn k_dim(&self) -> usize {
        self.k_dim
    }
    fn cond_dim(&self) -> usize {
        self.cond_dim
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn candidates(
        &mut self,
        spec: &ChainSpec,
        input: &StepInput<'_>,
        x_hat: &mut [f32],
        log_w: &mut [f64],
    ) -> Result<(), SampleError> {
        let cond = match &self.cond {
            Some(c) if c.as_slice() == input.cond => c.clone(),
            _ => {
                let c = Arc::new(input.cond.to_vec());
                self.cond = Some(c.clone());
                c
            }
        };
        let (mut xb, mut lb) = std::mem::take(&mut self.buffers);
        xb.clear();
        xb.resize(x_hat.len(), 0.0);
        lb.clear();
        lb.resize(log_w.len(), 0.0);
        let work = StepWork {
            request_id: self.request_id,
            spec: Arc::new(spec.clone()),
            seed: input.seed,
            step: input.step,
            particles: input.particles,
            n_chains: input.n_chains,
            n_k: input.n_k,
            x_dim: self.x_dim,
            k_dim: self.k_dim,
            chain_block: self.chain_block,
            x_noisy: input.x_noisy.to_vec(),
            cond,
            k_hat: input.k_hat.to_vec(),
            context: self.context.clone(),
            context_hash: self.context_hash,
            deadline: self.deadline,
            x_hat: xb,
            log_w: lb,
            reply: mpsc::channel().0,
        };
        let out =
            self.round_trip(|tx| ToDispatcher::Step(Box::new(StepWork { reply: tx, ..work })))?;
        x_hat.copy_from_slice(&out.x_hat);
        log_w.copy_from_slice(&out.log_w);
        self.buffers = (out.x_hat, out.log_w);
        Ok(())
    }

    fn evaluate(
        &mut self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), SampleError> {
        let work = EvalWork {
            request_id: self.request_id,
            xs: xs.to_vec(),
            nx,
            ks: ks.to_vec(),
            nk,
            x_dim: self.x_dim,
            k_dim: self.k_dim,
            context: self.context.clone(),
            context_hash: self.context_hash,
            deadline: self.deadline,
            out: vec![0.0; nx * nk],
            reply: mpsc::channel().0,
        };
        let o =
            self.round_trip(|tx| ToDispatcher::Eval(Box::new(EvalWork { reply: tx, ..work })))?;
        out.copy_from_slice(&o.log_w);
        Ok(())
    }
}
