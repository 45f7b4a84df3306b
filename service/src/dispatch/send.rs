//! Writing jobs in place into loaned shared-memory requests and waking their worker.

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::prelude::*;
use jm2d_client::ipc::ShmService;
use jm2d_client::ipc::{
    ChainJobHeader, ChainLayout, EVENT_WAKE, IpcError, JobKind, PairJobHeader, PairLayout,
    PayloadError, ReplyHeader, cast_mut, ipc_err,
};
use thiserror::Error;

use jm2d_shared::ChainRows;

use super::messages::{EvalWork, StepWork};
use super::pool::{Slot, TaskKind};

type Pending<H, T> = PendingResponse<ShmService, [u8], H, [T], ReplyHeader>;

/// A job that could not be written or its worker not woken (the task goes back to the queue).
#[derive(Debug, Error)]
pub enum SendError {
    /// An iceoryx2 call failed: loaning the request, sending it or waking the worker.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A payload section did not take its values (sizes are computed here: a bug).
    #[error("job payload: {0}")]
    Payload(#[from] PayloadError),
    /// The task is not of the kind this sender writes (a bug of the caller).
    #[error("task {task:?} is not a {expected} task")]
    WrongTask {
        task: TaskKind,
        expected: &'static str,
    },
}

fn wake<H: std::fmt::Debug + ZeroCopySend, T: std::fmt::Debug + ZeroCopySend + 'static>(
    slot: &Slot<H, T>,
) -> Result<(), SendError> {
    slot.wake
        .notify_with_custom_event_id(EventId::new(EVENT_WAKE))
        .map(|_| ())
        // The message is formatted only on failure: this runs for every job.
        .map_err(|e| ipc_err(&format!("wake {} {}", slot.pool, slot.index))(e))
        .map_err(SendError::from)
}

/// Asks a denoiser for its model info.
pub fn info(
    slot: &Slot<ChainJobHeader, f32>,
    job_id: u64,
) -> Result<Pending<ChainJobHeader, f32>, SendError> {
    let mut req = slot
        .client
        .loan_slice(0)
        .map_err(ipc_err("loan an info job"))?;
    *req.user_header_mut() = ChainJobHeader {
        job_id,
        kind: JobKind::Info as u32,
        ..Default::default()
    };
    let p = req.send().map_err(ipc_err("send a job"))?;
    wake(slot)?;
    Ok(p)
}

/// A chain block: the spec's schedule, the particle's noisy row and the condition.
pub fn chains(
    slot: &Slot<ChainJobHeader, f32>,
    s: &StepWork,
    kind: TaskKind,
    job_id: u64,
) -> Result<Pending<ChainJobHeader, f32>, SendError> {
    let TaskKind::Chains { first, count } = kind else {
        return Err(SendError::WrongTask {
            task: kind,
            expected: "chain",
        });
    };
    let rows = ChainRows {
        seed: s.seed,
        step: s.step,
        n_chains: s.n_chains,
        first,
        count,
    };
    let (p0, ps) = (rows.first_particle(), rows.particles());
    let levels = s.spec.schedule.steps() + 1;
    let (xd, cd) = (s.x_dim, s.cond.len());
    let layout = ChainLayout::new(levels, ps * xd, cd);
    let mut req = slot
        .client
        .loan_slice(layout.total)
        .map_err(|e| ipc_err(&format!("loan {} bytes", layout.total))(e))?;
    let h = req.user_header_mut();
    *h = ChainJobHeader {
        job_id,
        kind: JobKind::Chains as u32,
        seed: s.seed,
        step: s.step as u64,
        particle: p0 as u64,
        chain_begin: (first - p0 * s.n_chains) as u64,
        chain_count: count as u64,
        x_dim: xd as u64,
        cond_dim: cd as u64,
        n_chains: s.n_chains as u64,
        x_rows: ps as u64,
        ..Default::default()
    };
    h.set_spec(&s.spec);
    let p = req.payload_mut();
    for (i, a) in cast_mut::<f64>(&mut p[layout.alphas.clone()])?
        .iter_mut()
        .enumerate()
    {
        *a = s.spec.schedule.alpha(i);
    }
    for (i, t) in cast_mut::<u64>(&mut p[layout.timesteps.clone()])?
        .iter_mut()
        .enumerate()
    {
        *t = s.spec.schedule.timestep(i) as u64;
    }
    cast_mut::<f32>(&mut p[layout.x_start.clone()])?
        .copy_from_slice(&s.x_noisy[p0 * xd..(p0 + ps) * xd]);
    cast_mut::<f32>(&mut p[layout.cond.clone()])?.copy_from_slice(&s.cond);
    let pending = req.send().map_err(ipc_err("send a job"))?;
    wake(slot)?;
    Ok(pending)
}

fn pair_request(
    slot: &Slot<PairJobHeader, f64>,
    header: PairJobHeader,
    ctx: &[u8],
    xs: &[f32],
    ks: &[f32],
) -> Result<Pending<PairJobHeader, f64>, SendError> {
    let layout = PairLayout::new(ctx.len(), xs.len(), ks.len());
    let mut req = slot
        .client
        .loan_slice(layout.total)
        .map_err(|e| ipc_err(&format!("loan {} bytes", layout.total))(e))?;
    *req.user_header_mut() = header;
    let p = req.payload_mut();
    p[layout.ctx.clone()].copy_from_slice(ctx);
    cast_mut::<f32>(&mut p[layout.xs.clone()])?.copy_from_slice(xs);
    cast_mut::<f32>(&mut p[layout.ks.clone()])?.copy_from_slice(ks);
    let pending = req.send().map_err(ipc_err("send a job"))?;
    wake(slot)?;
    Ok(pending)
}

/// A pair block: the block's x̂0 rows (already back from a denoiser) × the particle's k̂0 rows.
pub fn pairs(
    slot: &Slot<PairJobHeader, f64>,
    s: &StepWork,
    kind: TaskKind,
    job_id: u64,
) -> Result<Pending<PairJobHeader, f64>, SendError> {
    let TaskKind::Pairs { b, begin, count } = kind else {
        return Err(SendError::WrongTask {
            task: kind,
            expected: "pair",
        });
    };
    let (xd, kd, n, nk) = (s.x_dim, s.k_dim, s.n_chains, s.n_k);
    let at = (b * n + begin) * xd;
    let xs = &s.x_hat[at..at + count * xd];
    let ks = &s.k_hat[b * nk * kd..(b + 1) * nk * kd];
    let header = PairJobHeader {
        job_id,
        nx: count as u64,
        nk: nk as u64,
        x_dim: xd as u64,
        k_dim: kd as u64,
        ctx_len: s.context.len() as u64,
        ctx_hash: s.context_hash,
    };
    pair_request(slot, header, &s.context, xs, ks)
}

/// A final-check / repair block.
pub fn eval(
    slot: &Slot<PairJobHeader, f64>,
    e: &EvalWork,
    job_id: u64,
) -> Result<Pending<PairJobHeader, f64>, SendError> {
    let header = PairJobHeader {
        job_id,
        nx: e.nx as u64,
        nk: e.nk as u64,
        x_dim: e.x_dim as u64,
        k_dim: e.k_dim as u64,
        ctx_len: e.context.len() as u64,
        ctx_hash: e.context_hash,
    };
    pair_request(slot, header, &e.context, &e.xs, &e.ks)
}
