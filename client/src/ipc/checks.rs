//! The checks a worker runs on a received job before it touches the payload: every header field
//! comes from another process, so each one is validated (and a refusal names it) before any size
//! is computed from it. Pure functions of (header, payload bytes, limits), fuzzed in
//! `client/tests/job_headers_fuzz.rs`.

use jm2d_shared::SamplingSchedule;
use jm2d_shared::chain::{ChainRows, CleanEstimator};
use thiserror::Error;

use super::headers::{ChainJobHeader, EstimatorCode, JobKind, PairJobHeader};
use super::layout::{ChainLayout, PairLayout, PayloadError, cast};

/// A job refused because of one header field (or payload section): which, and why.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("job header field `{field}`: {detail}")]
pub struct JobFieldError {
    pub field: &'static str,
    pub detail: String,
}

impl JobFieldError {
    fn new(field: &'static str, detail: impl Into<String>) -> Self {
        Self {
            field,
            detail: detail.into(),
        }
    }
}

impl From<PayloadError> for JobFieldError {
    fn from(e: PayloadError) -> Self {
        let field = match &e {
            PayloadError::Field { field, .. } | PayloadError::TooLarge { field, .. } => field,
            PayloadError::Length { .. } | PayloadError::Align(_) => "payload",
        };
        Self::new(field, e.to_string())
    }
}

/// A denoiser chain job, checked, with its payload sections viewed in place.
#[derive(Debug)]
pub struct ChainJobView<'a> {
    pub kind: JobKind,
    pub rows: ChainRows,
    pub estimator: CleanEstimator,
    pub alphas: &'a [f64],
    pub timesteps: &'a [u64],
    pub x_start: &'a [f32],
    pub cond: &'a [f32],
}

/// Checks a chain job's header against the payload, the denoiser's dimensions and the request
/// size limit. An [`JobKind::Info`] job carries nothing else and is returned with empty sections.
pub fn check_chain_job<'a>(
    h: &ChainJobHeader,
    bytes: &'a [u8],
    x_dim: usize,
    cond_dim: usize,
    max_bytes: usize,
) -> Result<ChainJobView<'a>, JobFieldError> {
    let kind = JobKind::decode(h.kind)
        .ok_or_else(|| JobFieldError::new("kind", format!("unknown job kind {}", h.kind)))?;
    let empty = ChainRows {
        seed: 0,
        step: 0,
        n_chains: 1,
        first: 0,
        count: 0,
    };
    if kind == JobKind::Info {
        return Ok(ChainJobView {
            kind,
            rows: empty,
            estimator: CleanEstimator::FullChain,
            alphas: &[],
            timesteps: &[],
            x_start: &[],
            cond: &[],
        });
    }
    check_request_size(bytes, max_bytes)?;
    let max_values = (max_bytes / 4) as u64;
    let layout = ChainLayout::checked(
        h.levels,
        h.x_rows,
        h.x_dim,
        h.cond_dim,
        max_values,
        max_values,
        bytes.len(),
    )?;
    if h.x_dim != x_dim as u64 {
        return Err(JobFieldError::new(
            "x_dim",
            format!("job has {}, this denoiser has {x_dim}", h.x_dim),
        ));
    }
    if h.cond_dim != cond_dim as u64 {
        return Err(JobFieldError::new(
            "cond_dim",
            format!("job has {}, this denoiser has {cond_dim}", h.cond_dim),
        ));
    }
    if h.chain_count.saturating_mul(h.x_dim) > max_values {
        return Err(JobFieldError::new(
            "chain_count",
            format!(
                "{} × x_dim {} is over the reply limit",
                h.chain_count, h.x_dim
            ),
        ));
    }
    let estimator = EstimatorCode::decode(h.estimator, h.u).ok_or_else(|| {
        JobFieldError::new(
            "estimator",
            format!("unknown estimator code {}", h.estimator),
        )
    })?;
    if !(h.noise_scale.is_finite() && h.noise_scale > 0.0 && h.noise_scale <= 1.0) {
        return Err(JobFieldError::new(
            "noise_scale",
            format!("{} is outside (0, 1]", h.noise_scale),
        ));
    }
    if !(h.eta.is_finite() && h.eta >= 0.0) {
        return Err(JobFieldError::new(
            "eta",
            format!("{} is not a finite η ≥ 0", h.eta),
        ));
    }
    if h.has_clip > 1 || (h.has_clip == 1 && h.clip.is_nan()) {
        return Err(JobFieldError::new(
            "clip",
            format!("has_clip {} / clip {}", h.has_clip, h.clip),
        ));
    }
    // 0 means 1 (the chain runner takes max(1)); more inner levels per outer one than the
    // schedule has levels is no schedule of this job (and would overflow level arithmetic).
    if h.substeps > h.levels.max(1) {
        return Err(JobFieldError::new(
            "substeps",
            format!("{} is over the {} levels", h.substeps, h.levels),
        ));
    }
    if h.n_chains == 0 || h.n_chains > max_values {
        return Err(JobFieldError::new(
            "n_chains",
            format!("{} is not in 1..={max_values}", h.n_chains),
        ));
    }
    if h.chain_begin >= h.n_chains {
        return Err(JobFieldError::new(
            "chain_begin",
            format!(
                "{} is not a chain of the {} per particle",
                h.chain_begin, h.n_chains
            ),
        ));
    }
    let n = h.n_chains as usize;
    let first = usize::try_from(h.particle)
        .ok()
        .and_then(|p| p.checked_mul(n))
        .and_then(|f| f.checked_add(h.chain_begin as usize))
        .filter(|f| f.checked_add(h.chain_count as usize).is_some())
        .ok_or_else(|| JobFieldError::new("particle", format!("{} is out of range", h.particle)))?;
    let step = usize::try_from(h.step)
        .ok()
        .filter(|s| (*s as u64) < h.levels.max(1))
        .ok_or_else(|| {
            JobFieldError::new(
                "step",
                format!("{} is not a level of the {}", h.step, h.levels),
            )
        })?;
    let rows = ChainRows {
        seed: h.seed,
        step,
        n_chains: n,
        first,
        count: h.chain_count as usize,
    };
    if rows.particles().max(1) as u64 != h.x_rows.max(1) {
        return Err(JobFieldError::new(
            "x_rows",
            format!(
                "{}: the job's rows touch {} particles",
                h.x_rows,
                rows.particles()
            ),
        ));
    }
    Ok(ChainJobView {
        kind,
        rows,
        estimator,
        alphas: cast::<f64>(&bytes[layout.alphas.clone()])?,
        timesteps: cast::<u64>(&bytes[layout.timesteps.clone()])?,
        x_start: cast::<f32>(&bytes[layout.x_start.clone()])?,
        cond: cast::<f32>(&bytes[layout.cond.clone()])?,
    })
}

/// The sampling schedule a chain job's payload carries (ᾱ and timesteps per level).
pub fn chain_schedule(v: &ChainJobView<'_>) -> Result<SamplingSchedule, JobFieldError> {
    let ts: Vec<usize> = v
        .timesteps
        .iter()
        .map(|t| usize::try_from(*t).unwrap_or(usize::MAX))
        .collect();
    SamplingSchedule::from_levels(ts, v.alphas.to_vec())
        .map_err(|e| JobFieldError::new("levels", format!("payload schedule: {e}")))
}

/// An evaluator job, checked, with its payload sections viewed in place.
#[derive(Debug)]
pub struct PairJobView<'a> {
    pub ctx: &'a [u8],
    pub xs: &'a [f32],
    pub ks: &'a [f32],
    pub nx: usize,
    pub nk: usize,
}

/// Refuses a job payload over the service's request size limit (`limits.max_request_bytes`).
fn check_request_size(bytes: &[u8], max_bytes: usize) -> Result<(), JobFieldError> {
    if bytes.len() > max_bytes {
        return Err(PayloadError::TooLarge {
            field: "limits.max_request_bytes",
            bytes: bytes.len(),
            limit: max_bytes,
        }
        .into());
    }
    Ok(())
}

/// Checks a pair job's header against the payload and the request size limit.
pub fn check_pair_job<'a>(
    h: &PairJobHeader,
    bytes: &'a [u8],
    max_bytes: usize,
) -> Result<PairJobView<'a>, JobFieldError> {
    check_request_size(bytes, max_bytes)?;
    let max_values = (max_bytes / 4) as u64;
    let layout = PairLayout::checked(
        h.ctx_len,
        h.nx,
        h.x_dim,
        h.nk,
        h.k_dim,
        max_bytes as u64,
        max_values,
        bytes.len(),
    )?;
    Ok(PairJobView {
        ctx: &bytes[layout.ctx.clone()],
        xs: cast::<f32>(&bytes[layout.xs.clone()])?,
        ks: cast::<f32>(&bytes[layout.ks.clone()])?,
        nx: h.nx as usize,
        nk: h.nk as usize,
    })
}
