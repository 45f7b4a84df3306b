//! Clean-candidate estimators (paper Alg. 2 and Table 3) and the nested denoising chains.
//!
//! At outer level i, each particle's noisy plan x_i is turned into N clean candidates x̂0 by one of:
//! - [`CleanEstimator::FullChain`]: N independent stochastic reverse chains from level i to 0
//!   (the paper's choice; with `stride` > 1 the chains take ⌈i/stride⌉ strided steps instead of i);
//! - [`CleanEstimator::UStepTweedie`]: u stochastic steps, then the Tweedie estimate;
//! - [`CleanEstimator::Tweedie`]: the Tweedie estimate at level i (deterministic);
//! - [`CleanEstimator::Noisy`]: the noisy sample itself.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::denoiser::{Denoiser, NoiseLevel};
use crate::error::DenoiseError;
use crate::reverse::{ddim_sigma, ddim_update, eps_from_x0, tweedie};
use crate::rng::{Lane, fill_normal, stream};
use crate::schedule::SamplingSchedule;

/// How clean candidates x̂0 are estimated from a noisy sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CleanEstimator {
    FullChain,
    UStepTweedie { u: usize },
    Tweedie,
    Noisy,
}

impl CleanEstimator {
    /// Whether candidates of one particle can differ (otherwise N > 1 only repeats work).
    pub fn is_stochastic(self) -> bool {
        matches!(self, Self::FullChain) || matches!(self, Self::UStepTweedie { u } if u > 0)
    }
}

/// Everything a chain runner needs besides the rows: the planner's sampling levels, the estimator
/// and the inner chains' η, stride and clipping. Sent once per request to denoiser workers.
///
/// The inner chains may walk a finer grid than the outer loop: `schedule` has I·`substeps` levels
/// and outer level i is inner level i·`substeps` (with trailing spacing both land on the same
/// training timestep). Coarse DDPM chains under-disperse multi-modal posteriors at low noise
/// (measured on the Donut ring); substeps trade compute for better candidates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainSpec {
    /// Inner levels (I·substeps of them).
    pub schedule: SamplingSchedule,
    /// Inner levels per outer level (1 = the paper: chains walk the outer levels).
    pub substeps: usize,
    pub estimator: CleanEstimator,
    /// η of the inner chains (1 = DDPM, stochastic as Alg. 2 requires).
    pub eta: f64,
    /// Inner levels skipped per inner step (1 = every level).
    pub stride: usize,
    /// Clip clean estimates to [−c, c] (the planner's data is min-max normalised to [−1, 1]).
    pub clip: Option<f32>,
    /// Scale s of each step's noise: x ← mean + s σ z ([`crate::Jm2dConfig::noise_scale`]).
    pub noise_scale: f64,
}

/// A block of chains of one particle at one outer step: chains `chain_begin .. chain_begin + chain_count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChainJob {
    pub seed: u64,
    /// Outer level i the chains start from (1 ≤ i ≤ I).
    pub step: usize,
    pub particle: usize,
    pub chain_begin: usize,
    pub chain_count: usize,
}

/// A hook run after every reverse step with (level reached, rows); projection baselines use it.
pub type AfterStep<'a> = &'a mut dyn FnMut(usize, &mut [f32]) -> Result<(), DenoiseError>;

/// Scratch rows for [`denoise_rows`], reused across calls of one job.
#[derive(Debug, Default)]
pub struct ChainScratch {
    eps: Vec<f32>,
    x0: Vec<f32>,
    z: Vec<f32>,
    cond: Vec<f32>,
    /// ε̂ of the particles' x_i (particles × x_dim) for a shared first step.
    particle_eps: Vec<f32>,
}

/// Runs the chains of `job` from the particle's noisy row `x_start` (x_dim) with condition `cond`
/// (cond_dim, the same for every chain) and writes the clean candidates into `out`
/// (chain_count × x_dim). Chain j draws only from stream (seed, step, particle, Chain(j)), so the
/// result does not depend on how chains are grouped into jobs.
pub fn run_chain_job<D: Denoiser + ?Sized>(
    denoiser: &D,
    spec: &ChainSpec,
    job: &ChainJob,
    x_start: &[f32],
    cond: &[f32],
    out: &mut [f32],
    scratch: &mut ChainScratch,
) -> Result<(), DenoiseError> {
    // One particle: any chain count per particle past the block's end gives the same rows.
    let n = job.chain_begin + job.chain_count;
    let rows = ChainRows {
        seed: job.seed,
        step: job.step,
        n_chains: n.max(1),
        first: job.particle * n + job.chain_begin,
        count: job.chain_count,
    };
    run_chain_rows(denoiser, spec, &rows, x_start, cond, out, scratch)
}

/// A run of rows of one step's B × N chain matrix, particle-major (row r is chain r mod N of
/// particle ⌊r / N⌋): the batch of one forward may span particles, since all chains of a step
/// start at the same level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChainRows {
    pub seed: u64,
    /// Outer level i the chains start from (1 ≤ i ≤ I).
    pub step: usize,
    /// Chains per particle N.
    pub n_chains: usize,
    /// First row (particle · N + chain).
    pub first: usize,
    pub count: usize,
}

impl ChainRows {
    /// The first particle the rows touch.
    pub fn first_particle(&self) -> usize {
        self.first / self.n_chains.max(1)
    }
    /// How many particles the rows touch (0 for no rows).
    pub fn particles(&self) -> usize {
        if self.count == 0 {
            return 0;
        }
        let n = self.n_chains.max(1);
        (self.first + self.count - 1) / n - self.first / n + 1
    }
    /// The particle of the rows' `r`-th row, counted from [`ChainRows::first_particle`].
    pub fn particle_of(&self, r: usize) -> usize {
        let n = self.n_chains.max(1);
        (self.first + r) / n - self.first / n
    }
    /// Splits the rows at particle boundaries: (particle, first row, count) of each run.
    pub fn segments(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let n = self.n_chains.max(1);
        let end = self.first + self.count;
        let mut at = self.first;
        std::iter::from_fn(move || {
            if at >= end {
                return None;
            }
            let p = at / n;
            let stop = ((p + 1) * n).min(end);
            let seg = (p, at, stop - at);
            at = stop;
            Some(seg)
        })
    }
}

/// Runs the chains of `rows` and writes their clean candidates into `out` (count × x_dim).
/// `x_starts` holds the noisy rows x_i of the particles the rows touch, from
/// [`ChainRows::first_particle`] on ([`ChainRows::particles`] × x_dim); `cond` (cond_dim) is the
/// same for every chain. Chain j of particle b draws only from stream (seed, step, b, Chain(j)),
/// and the denoiser is row-independent, so the result does not depend on how rows are batched.
pub fn run_chain_rows<D: Denoiser + ?Sized>(
    denoiser: &D,
    spec: &ChainSpec,
    rows: &ChainRows,
    x_starts: &[f32],
    cond: &[f32],
    out: &mut [f32],
    scratch: &mut ChainScratch,
) -> Result<(), DenoiseError> {
    let dim = denoiser.x_dim();
    let count = rows.count;
    if out.len() != count * dim {
        return Err(DenoiseError::Shape {
            field: "out",
            expected: count * dim,
            got: out.len(),
        });
    }
    if x_starts.len() != rows.particles().max(1) * dim {
        return Err(DenoiseError::Shape {
            field: "x_start",
            expected: rows.particles().max(1) * dim,
            got: x_starts.len(),
        });
    }
    if dim == 0 || count == 0 {
        return Ok(());
    }
    let n = rows.n_chains.max(1);
    for (r, row) in out.chunks_exact_mut(dim).enumerate() {
        let p = rows.particle_of(r);
        row.copy_from_slice(&x_starts[p * dim..(p + 1) * dim]);
    }
    scratch.cond.clear();
    for _ in 0..count {
        scratch.cond.extend_from_slice(cond);
    }
    let sub = spec.substeps.max(1);
    let i = rows.step * sub;
    if i > spec.schedule.steps() {
        return Err(DenoiseError::Other(format!(
            "chain job starts at outer level {} but the spec has only {} inner levels ({} per outer level)",
            rows.step,
            spec.schedule.steps(),
            sub
        )));
    }
    // u counts outer levels, like the paper's u-step ablation.
    let (stop_level, stride, tweedie_at_end) = match spec.estimator {
        CleanEstimator::Noisy => return Ok(()),
        CleanEstimator::Tweedie => (i, 1, true),
        CleanEstimator::UStepTweedie { u } => (i.saturating_sub(u * sub), 1, true),
        CleanEstimator::FullChain => (0, spec.stride.max(1), false),
    };
    let mut rngs: Vec<ChaCha8Rng> = (rows.first..rows.first + count)
        .map(|r| stream(rows.seed, rows.step, r / n, Lane::Chain((r % n) as u32)))
        .collect();
    scratch.eps.resize(out.len(), 0.0);
    scratch.x0.resize(out.len(), 0.0);
    if stop_level < i {
        // Every chain of a particle starts from the same x_i, so the first step's ε̂ is the same
        // for all of them: one forward row per particle instead of one per chain (N× fewer rows
        // for that step; bitwise the same ε̂, the denoiser being row-independent). Only the
        // noise of the step differs between the chains.
        shared_eps(denoiser, spec, i, rows, x_starts, scratch)?;
        let next = i.saturating_sub(stride).max(stop_level);
        step_rows(spec, i, next, out, &mut rngs, scratch);
        let cond_rows = std::mem::take(&mut scratch.cond);
        let res = denoise_rows(
            denoiser,
            spec,
            next,
            stop_level,
            stride,
            out,
            &cond_rows,
            &mut rngs,
            scratch,
            &mut |_, _| Ok(()),
        );
        scratch.cond = cond_rows;
        res?;
    }
    if tweedie_at_end && stop_level > 0 {
        let level = NoiseLevel {
            timestep: spec.schedule.timestep(stop_level),
            alpha_bar: spec.schedule.alpha(stop_level),
        };
        if stop_level == i {
            // Tweedie at the start level: the rows are still the particles' x_i.
            shared_eps(denoiser, spec, i, rows, x_starts, scratch)?;
        } else {
            denoiser.predict_eps(level, out, &scratch.cond, &mut scratch.eps)?;
        }
        tweedie(
            out,
            &scratch.eps,
            level.alpha_bar,
            spec.clip,
            &mut scratch.x0,
        );
        out.copy_from_slice(&scratch.x0);
    }
    Ok(())
}

/// z ← s z (a no-op for the textbook s = 1, so those plans stay bit-identical).
pub(crate) fn scale_noise(z: &mut [f32], s: f64) {
    if s != 1.0 {
        z.iter_mut().for_each(|v| *v = (*v as f64 * s) as f32);
    }
}

/// Steps rows `x` (rows × x_dim) from level `from` down to level `to` with stride `stride`
/// (the last step lands exactly on `to`), row r drawing its noise from `rngs[r]`.
/// `after_step(level, x)` runs after every step (projection baselines hook in here).
#[allow(clippy::too_many_arguments)]
pub fn denoise_rows<D: Denoiser + ?Sized>(
    denoiser: &D,
    spec: &ChainSpec,
    from: usize,
    to: usize,
    stride: usize,
    x: &mut [f32],
    cond: &[f32],
    rngs: &mut [ChaCha8Rng],
    scratch: &mut ChainScratch,
    after_step: AfterStep<'_>,
) -> Result<(), DenoiseError> {
    let dim = denoiser.x_dim();
    if dim == 0 {
        return Ok(());
    }
    scratch.eps.resize(x.len(), 0.0);
    scratch.x0.resize(x.len(), 0.0);
    let mut m = from;
    while m > to {
        let next = m.saturating_sub(stride).max(to);
        let level = NoiseLevel {
            timestep: spec.schedule.timestep(m),
            alpha_bar: spec.schedule.alpha(m),
        };
        denoiser.predict_eps(level, x, cond, &mut scratch.eps)?;
        step_rows(spec, m, next, x, rngs, scratch);
        after_step(next, x)?;
        m = next;
    }
    Ok(())
}

/// Fills `scratch.eps` (rows.count × x_dim) with ε̂ at inner level `level` of the rows' particles'
/// noisy plans `x_starts`, evaluating one forward row per particle and copying it to each of the
/// particle's rows. `scratch.cond` holds the rows' conditions (the same for every row).
fn shared_eps<D: Denoiser + ?Sized>(
    denoiser: &D,
    spec: &ChainSpec,
    level: usize,
    rows: &ChainRows,
    x_starts: &[f32],
    scratch: &mut ChainScratch,
) -> Result<(), DenoiseError> {
    let (dim, cd) = (denoiser.x_dim(), denoiser.cond_dim());
    let ps = rows.particles();
    scratch.particle_eps.resize(ps * dim, 0.0);
    let level = NoiseLevel {
        timestep: spec.schedule.timestep(level),
        alpha_bar: spec.schedule.alpha(level),
    };
    denoiser.predict_eps(
        level,
        &x_starts[..ps * dim],
        &scratch.cond[..ps * cd],
        &mut scratch.particle_eps,
    )?;
    for (r, row) in scratch.eps[..rows.count * dim]
        .chunks_exact_mut(dim)
        .enumerate()
    {
        let p = rows.particle_of(r);
        row.copy_from_slice(&scratch.particle_eps[p * dim..(p + 1) * dim]);
    }
    Ok(())
}

/// One reverse step of rows `x` (rows × x_dim) from inner level `m` to `next`, given their ε̂ in
/// `scratch.eps`; row r draws its noise from `rngs[r]`.
fn step_rows(
    spec: &ChainSpec,
    m: usize,
    next: usize,
    x: &mut [f32],
    rngs: &mut [ChaCha8Rng],
    scratch: &mut ChainScratch,
) {
    let dim = x.len() / rngs.len().max(1);
    let alpha = spec.schedule.alpha(m);
    let alpha_prev = spec.schedule.alpha(next);
    scratch.z.resize(dim, 0.0);
    tweedie(x, &scratch.eps, alpha, spec.clip, &mut scratch.x0);
    if spec.clip.is_some() {
        // As diffusers does: the ε used for the direction term is the one implied by the
        // clipped x̂0, so the step stays consistent with the clean estimate.
        eps_from_x0(x, &scratch.x0, alpha, &mut scratch.eps);
    }
    let sigma = ddim_sigma(alpha, alpha_prev, spec.eta);
    for (r, rng) in rngs.iter_mut().enumerate() {
        let span = r * dim..(r + 1) * dim;
        if sigma > 0.0 {
            fill_normal(rng, &mut scratch.z);
            scale_noise(&mut scratch.z, spec.noise_scale);
        } else {
            scratch.z.iter_mut().for_each(|v| *v = 0.0);
        }
        ddim_update(
            &mut x[span.clone()],
            &scratch.x0[span.clone()],
            &scratch.eps[span],
            alpha_prev,
            sigma,
            &scratch.z,
        );
    }
}
