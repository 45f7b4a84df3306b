//! The seam the sampler is generic over: who produces a step's candidates and log-weights.
//!
//! [`InProcessBackend`] runs chain blocks and their pair evaluations with rayon; the IPC service
//! implements the same trait by dispatching the same [`ChainJob`]s to denoiser-worker processes and
//! pair blocks to potential-evaluator processes. Same sampler code, so same results.

use rayon::prelude::*;

use crate::chain::{ChainJob, ChainScratch, ChainSpec, run_chain_job};
use crate::denoiser::Denoiser;
use crate::error::{PotentialError, SampleError};
use crate::potential::Potential;
use crate::rows::{rows, rows_mut};
use crate::schedule::NoiseSchedule;

/// The inputs of one outer step.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    pub seed: u64,
    /// Outer level i (1 ≤ i ≤ I).
    pub step: usize,
    /// Particles B.
    pub particles: usize,
    /// Chains per particle N.
    pub n_chains: usize,
    /// Model-based candidates per particle N_K.
    pub n_k: usize,
    /// Noisy plans x_i, B × x_dim.
    pub x_noisy: &'a [f32],
    /// The request's condition, cond_dim (the same for every particle).
    pub cond: &'a [f32],
    /// Model-based candidates k̂0: B × N_K × k_dim, shared by a particle's N plan candidates, or
    /// with `k_per_x` B × N × N_K × k_dim, row (b, j, l) paired with plan candidate j only.
    pub k_hat: &'a [f32],
    /// Whether each plan candidate has its own N_K model-based candidates (see `k_hat`).
    pub k_per_x: bool,
}

/// Produces clean candidates and pair log-weights for the sampler.
pub trait StepBackend {
    fn x_dim(&self) -> usize;
    fn k_dim(&self) -> usize;
    fn cond_dim(&self) -> usize;
    /// The planner's training schedule (the sampler strides it to I levels).
    fn train_schedule(&self) -> &NoiseSchedule;
    /// Fills `x_hat` (B × N × x_dim) with clean candidates and `log_w` (B × N × N_K) with
    /// ℓ(x̂0_j, k̂0_l) of each particle's pairs.
    fn candidates(
        &mut self,
        spec: &ChainSpec,
        input: &StepInput<'_>,
        x_hat: &mut [f32],
        log_w: &mut [f64],
    ) -> Result<(), SampleError>;
    /// Whether [`StepInput::k_per_x`] layouts are supported (the sampler refuses the setting
    /// otherwise, rather than have a backend pair the wrong rows).
    fn supports_k_per_x(&self) -> bool {
        false
    }
    /// ℓ for `nx` × `nk` pairs (final feasibility check, k refinement and repair).
    fn evaluate(
        &mut self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), SampleError>;
}

/// Rayon backend: one task per (particle, block of `chain_block` chains) runs the chains and at once
/// scores the block's pairs, so denoising and evaluation overlap across tasks.
#[derive(Debug)]
pub struct InProcessBackend<'a, D: ?Sized, P: ?Sized> {
    pub denoiser: &'a D,
    pub potential: &'a P,
    /// Chains per task. Results do not depend on it (each chain has its own random stream).
    pub chain_block: usize,
}

impl<'a, D: Denoiser + ?Sized, P: Potential + ?Sized> InProcessBackend<'a, D, P> {
    pub fn new(denoiser: &'a D, potential: &'a P, chain_block: usize) -> Self {
        Self {
            denoiser,
            potential,
            chain_block: chain_block.max(1),
        }
    }
}

/// Splits `buf` (particles × n rows of `width` values) into blocks of `block` rows, particle-major,
/// the last block of each particle possibly shorter. A zero-width buffer (x in MBD) gives empty
/// slices, so it still pairs block for block with its twin.
fn particle_blocks<T>(
    buf: &mut [T],
    particles: usize,
    n: usize,
    block: usize,
    width: usize,
) -> Vec<&mut [T]> {
    if width == 0 {
        return (0..particles * n.div_ceil(block))
            .map(|_| Default::default())
            .collect();
    }
    buf.chunks_mut(n * width)
        .flat_map(|p| p.chunks_mut(block * width))
        .collect()
}

/// Fails on NaN log-weights: a potential bug must not turn into silently skewed weights.
pub fn check_no_nan(log_w: &[f64], offset: usize) -> Result<(), PotentialError> {
    match log_w.iter().position(|v| v.is_nan()) {
        Some(p) => Err(PotentialError::NaN { pair: offset + p }),
        None => Ok(()),
    }
}

impl<D: Denoiser + ?Sized, P: Potential + ?Sized> StepBackend for InProcessBackend<'_, D, P> {
    fn x_dim(&self) -> usize {
        self.denoiser.x_dim()
    }
    fn k_dim(&self) -> usize {
        self.potential.k_dim()
    }
    fn cond_dim(&self) -> usize {
        self.denoiser.cond_dim()
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        self.denoiser.train_schedule()
    }

    fn supports_k_per_x(&self) -> bool {
        true
    }

    fn candidates(
        &mut self,
        spec: &ChainSpec,
        input: &StepInput<'_>,
        x_hat: &mut [f32],
        log_w: &mut [f64],
    ) -> Result<(), SampleError> {
        let xd = self.x_dim();
        let kd = self.k_dim();
        let (n, nk) = (input.n_chains, input.n_k);
        let block = self.chain_block;
        let denoiser = self.denoiser;
        let potential = self.potential;
        // One task per (particle, block of chains); blocks never straddle particles.
        let per_particle = n.div_ceil(block);
        let tasks: Vec<(usize, usize, &mut [f32], &mut [f64])> =
            particle_blocks(x_hat, input.particles, n, block, xd)
                .into_iter()
                .zip(particle_blocks(log_w, input.particles, n, block, nk))
                .enumerate()
                .map(|(t, (xb, lb))| (t / per_particle, (t % per_particle) * block, xb, lb))
                .collect();
        tasks.into_par_iter().try_for_each_init(
            ChainScratch::default,
            |scratch, (b, begin, xb, lb)| {
                let count = lb.len() / nk.max(1);
                let job = ChainJob {
                    seed: input.seed,
                    step: input.step,
                    particle: b,
                    chain_begin: begin,
                    chain_count: count,
                };
                let x_start = &input.x_noisy[b * xd..(b + 1) * xd];
                run_chain_job(denoiser, spec, &job, x_start, input.cond, xb, scratch)?;
                if input.k_per_x {
                    // Chain j meets only its own N_K rows of k̂0.
                    let first = (b * n + begin) * nk;
                    let ks = &input.k_hat[first * kd..(first + count * nk) * kd];
                    for ((x, k), l) in rows(xb, xd, count)
                        .zip(rows(ks, nk * kd, count))
                        .zip(rows_mut(lb, nk, count))
                    {
                        potential.log_weights(x, 1, k, nk, l)?;
                    }
                } else {
                    let ks = &input.k_hat[b * nk * kd..(b + 1) * nk * kd];
                    potential.log_weights(xb, count, ks, nk, lb)?;
                }
                check_no_nan(lb, (b * n + begin) * nk)?;
                Ok::<(), SampleError>(())
            },
        )
    }

    fn evaluate(
        &mut self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), SampleError> {
        self.potential.log_weights(xs, nx, ks, nk, out)?;
        check_no_nan(out, 0)?;
        Ok(())
    }
}
