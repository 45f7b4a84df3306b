//! The IPC overhead sweep of `jm2d-service bench`: one job round trip over the service's own job
//! path (a loaned request on a worker's job service, its wake event, the worker's loaned reply and
//! its done event on the sampler's event service), with payloads from 64 B to 4 MiB, against an
//! echo worker process (`jm2d-service ipc-echo`) that answers every job with an empty reply.
//!
//! Measured per job: `p50_us`/`p99_us` from `send` to the reply in hand (the round trip the
//! dispatcher pays per job) and, separately, `fill_p50_us`: loaning the request and writing the
//! payload into shared memory (the copy the job's data costs once, in place).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use jm2d_client::ipc::ShmService;
use jm2d_client::ipc::{
    EVENT_SHUTDOWN, EVENT_WAKE, IpcError, Names, PairJobHeader, SpinPoll, event_create, event_open,
    ipc_err, pair_service, worker_event_id,
};
use serde::Serialize;
use thiserror::Error;
use tracing::info;

/// Why the sweep (or the echo worker) could not run.
#[derive(Debug, Error)]
pub enum IpcBenchError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("starting the echo worker {program}: {source}")]
    Spawn {
        program: String,
        source: std::io::Error,
    },
    #[error("the echo worker did not answer within {0:?}")]
    Timeout(Duration),
    #[error("the bench service `{0}` does not exist")]
    NoService(String),
    #[error("histogram: {0}")]
    Histogram(String),
}

/// One payload size of the sweep.
#[derive(Debug, Clone, Serialize)]
pub struct IpcRow {
    pub payload_bytes: usize,
    pub round_trips: usize,
    /// `send` → reply received, µs.
    pub p50_us: f64,
    pub p99_us: f64,
    /// Loan + writing the payload into shared memory, µs.
    pub fill_p50_us: f64,
}

/// Payload sizes of the sweep: 64 B, 1 KiB, 16 KiB, 256 KiB, 1 MiB, 4 MiB.
pub const SWEEP_BYTES: [usize; 6] = [64, 1 << 10, 16 << 10, 256 << 10, 1 << 20, 4 << 20];

/// The echo worker: answers every job on evaluator slot 0 of `service_name` with an empty reply
/// carrying the job id, until the shutdown event, a signal, or its parent is gone.
pub fn echo_worker(service_name: &str, spin: SpinPoll) -> Result<(), IpcBenchError> {
    let names = Names::new(service_name);
    let node = jm2d_client::ipc::create_node(
        "create echo node",
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let missing = || IpcBenchError::NoService(service_name.to_string());
    let server = pair_service(&node, &names.pair_jobs(0)?, false)?
        .server_builder()
        .initial_max_slice_len(8)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(ipc_err("create echo server"))?;
    let wake = event_open(&node, &names.pair_wake(0)?)?
        .ok_or_else(missing)?
        .listener_builder()
        .create()
        .map_err(ipc_err("create echo wake listener"))?;
    let done = event_open(&node, &names.sampler_events()?)?
        .ok_or_else(missing)?
        .notifier_builder()
        .create()
        .map_err(ipc_err("create echo done notifier"))?;
    let id = EventId::new(worker_event_id(0));
    let waitset = WaitSetBuilder::new()
        .create::<ShmService>()
        .map_err(ipc_err("create waitset"))?;
    let _guard = waitset
        .attach_notification(&wake)
        .map_err(ipc_err("attach wake listener"))?;
    let parent = std::os::unix::process::parent_id();
    done.notify_with_custom_event_id(id)
        .map_err(ipc_err("notify ready"))?;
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
            return Ok(());
        }
        let mut stop = false;
        wake.try_wait(|e| stop |= e.id.as_value() == EVENT_SHUTDOWN)
            .map_err(ipc_err("read wake events"))?;
        let serve = || -> Result<usize, IpcBenchError> {
            let mut served = 0;
            while let Some(req) = server.receive().map_err(ipc_err("receive job"))? {
                let job_id = req.user_header().job_id;
                let mut resp = req.loan_slice(0).map_err(ipc_err("loan reply"))?;
                resp.user_header_mut().job_id = job_id;
                resp.send().map_err(ipc_err("send reply"))?;
                served += 1;
            }
            if served > 0 {
                done.notify_with_custom_event_id(id)
                    .map_err(ipc_err("notify done"))?;
            }
            Ok(served)
        };
        // As a real worker: after a job, poll for the next one before sleeping.
        if serve()? > 0 {
            while spin
                .until(|| serve().map(|n| (n > 0).then_some(())))?
                .is_some()
            {}
        }
        if stop || std::os::unix::process::parent_id() != parent {
            return Ok(());
        }
    }
}

/// Kills and reaps the echo worker if the sweep ends early.
struct EchoChild(Child);

impl Drop for EchoChild {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
        }
        let _ = self.0.wait();
    }
}

/// Runs the sweep: `rounds` round trips (after 20 warm-up ones) per size in `sizes`.
pub fn sweep(
    exe: &Path,
    sizes: &[usize],
    rounds: usize,
    spin: SpinPoll,
) -> Result<Vec<IpcRow>, IpcBenchError> {
    let service_name = format!("ipc-bench-{}", std::process::id());
    let names = Names::new(&service_name);
    let node = jm2d_client::ipc::create_node(
        "create bench node",
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let client = pair_service(&node, &names.pair_jobs(0)?, true)?
        .client_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(ipc_err("create bench client"))?;
    let wake_svc = event_create(&node, &names.pair_wake(0)?, 2, 2, 2)?;
    let wake = wake_svc
        .notifier_builder()
        .create()
        .map_err(ipc_err("create wake notifier"))?;
    let done_svc = event_create(
        &node,
        &names.sampler_events()?,
        4,
        2,
        worker_event_id(0) + 1,
    )?;
    let listener = done_svc
        .listener_builder()
        .create()
        .map_err(ipc_err("create done listener"))?;
    let program = exe.display().to_string();
    let child = Command::new(exe)
        .args(["ipc-echo", "--service-name", &service_name])
        .args(["--poll-spin-us", &spin.window().as_micros().to_string()])
        .stdin(Stdio::null())
        .spawn()
        .map_err(|source| IpcBenchError::Spawn {
            program: program.clone(),
            source,
        })?;
    let mut child = EchoChild(child);
    let waitset = WaitSetBuilder::new()
        .create::<ShmService>()
        .map_err(ipc_err("create waitset"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(ipc_err("attach done listener"))?;
    let wait_event = |limit: Duration| -> Result<(), IpcBenchError> {
        let start = Instant::now();
        loop {
            let mut got = false;
            listener
                .try_wait(|_| got = true)
                .map_err(ipc_err("read done events"))?;
            if got {
                return Ok(());
            }
            let left = limit.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(IpcBenchError::Timeout(limit));
            }
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, left)
                .map_err(ipc_err("wait"))?;
        }
    };
    wait_event(Duration::from_secs(20))?;
    info!("echo worker ready");
    let hist = || Histogram::<u64>::new(3).map_err(|e| IpcBenchError::Histogram(e.to_string()));
    let mut rows = Vec::with_capacity(sizes.len());
    let mut job_id = 0u64;
    for &bytes in sizes {
        let (mut rt, mut fill) = (hist()?, hist()?);
        for round in 0..rounds + 20 {
            job_id += 1;
            let t0 = Instant::now();
            let mut req = client
                .loan_slice_uninit(bytes)
                .map_err(ipc_err("loan request"))?;
            *req.user_header_mut() = PairJobHeader {
                job_id,
                ..Default::default()
            };
            // A payload as a job writes it: every byte, once.
            let byte = (job_id & 0xff) as u8;
            let req = req.write_from_fn(|_| byte);
            let t1 = Instant::now();
            let pending = req.send().map_err(ipc_err("send request"))?;
            wake.notify_with_custom_event_id(EventId::new(EVENT_WAKE))
                .map_err(ipc_err("wake echo worker"))?;
            // As the dispatcher: poll for the reply before sleeping on the done event.
            let early = spin.until(|| pending.receive().map_err(ipc_err("receive reply")))?;
            let reply = match early {
                Some(r) => r,
                None => loop {
                    if let Some(r) = pending.receive().map_err(ipc_err("receive reply"))? {
                        break r;
                    }
                    wait_event(Duration::from_secs(10))?;
                },
            };
            let t2 = Instant::now();
            if reply.user_header().job_id != job_id {
                return Err(IpcBenchError::Ipc(IpcError::protocol(
                    "echo reply",
                    format!("job id {} instead of {job_id}", reply.user_header().job_id),
                )));
            }
            drop(reply);
            // Consume the done event of this job so the next wait sleeps until the next reply.
            listener
                .try_wait(|_| ())
                .map_err(ipc_err("read done events"))?;
            if round >= 20 {
                let ns = |d: Duration| (d.as_nanos() as u64).max(1);
                rt.record(ns(t2 - t1))
                    .map_err(|e| IpcBenchError::Histogram(e.to_string()))?;
                fill.record(ns(t1 - t0))
                    .map_err(|e| IpcBenchError::Histogram(e.to_string()))?;
            }
        }
        let us = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
        rows.push(IpcRow {
            payload_bytes: bytes,
            round_trips: rounds,
            p50_us: us(&rt, 0.5),
            p99_us: us(&rt, 0.99),
            fill_p50_us: us(&fill, 0.5),
        });
    }
    let _ = wake.notify_with_custom_event_id(EventId::new(EVENT_SHUTDOWN));
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(3) {
        if matches!(child.0.try_wait(), Ok(Some(_))) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(child);
    crate::dispatch::clean_dead_nodes(&node);
    Ok(rows)
}
