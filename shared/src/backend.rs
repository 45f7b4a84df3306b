//! The seam the sampler is generic over: who produces a step's candidates and log-weights.
//!
//! [`InProcessBackend`] runs chain blocks and their pair evaluations with rayon; the IPC service
//! implements the same trait by dispatching the same chain row blocks ([`row_blocks`]) to denoiser-worker processes and
//! pair blocks to potential-evaluator processes. Same sampler code, so same results.

use rayon::prelude::*;

use crate::chain::{ChainRows, ChainScratch, ChainSpec, run_chain_rows};
use crate::denoiser::Denoiser;
use crate::error::{PotentialError, SampleError};
use crate::potential::Potential;
use crate::rows::{rows as rows_of, rows_mut};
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

/// Rayon backend: a step's B × N chains are cut into row blocks ([`row_blocks`]: at most
/// `chain_block` rows each, one block per rayon thread while each keeps [`min_split_rows`]); a
/// block may span particles, so each block is one batched forward per level. Each task runs its
/// block's chains and at once scores the block's pairs, so denoising and evaluation overlap.
#[derive(Debug)]
pub struct InProcessBackend<'a, D: ?Sized, P: ?Sized> {
    pub denoiser: &'a D,
    pub potential: &'a P,
    /// Largest rows per forward batch. Results do not depend on it (each chain has its own
    /// random stream and the denoiser is row-independent).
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

/// Forward work (multiply-add FLOPs per level) a row block keeps before a step's rows are spread
/// over one more worker: 32 rows of the PointMaze MLP (0.86 MFLOP a row; at 16 such rows one
/// thread beat two in `jm2d-service bench`: below it a forward's per-row cost grows faster than a
/// second core saves). The large-maze U-Net (3.68 MFLOP a row) reaches it at 8 rows, so its 16
/// plan candidates run on two cores (one JM2D replan, `jm2d-sim maze bench-replan --maze large`:
/// p50 52–55 ms on two threads vs 71–74 ms when blocks kept 32 rows, i.e. one thread).
pub const MIN_SPLIT_FLOPS: f64 = 27.5e6;

/// Rows a block keeps when the denoiser does not know its cost per row (closed forms, KDEs).
pub const MIN_SPLIT_ROWS: usize = 32;

/// The fewest rows a block keeps before a split: ⌈[`MIN_SPLIT_FLOPS`] / `flops_per_row`⌉ (at
/// least 1), or [`MIN_SPLIT_ROWS`] without a usable figure ([`Denoiser::flops_per_row`]).
///
/// [`Denoiser::flops_per_row`]: crate::denoiser::Denoiser::flops_per_row
pub fn min_split_rows(flops_per_row: Option<f64>) -> usize {
    match flops_per_row {
        Some(f) if f.is_finite() && f > 0.0 => ((MIN_SPLIT_FLOPS / f).ceil() as usize).max(1),
        _ => MIN_SPLIT_ROWS,
    }
}

/// Cuts `rows` rows into contiguous blocks of at most `max_block` rows and at least
/// min(`workers`, ⌈`rows` / `min_rows`⌉) blocks ([`min_split_rows`]), as even as possible:
/// (first row, count) of each. The in-process backend (workers = rayon threads) and the service
/// (workers = denoiser processes) block alike.
pub fn row_blocks(
    rows: usize,
    max_block: usize,
    workers: usize,
    min_rows: usize,
) -> Vec<(usize, usize)> {
    if rows == 0 {
        return Vec::new();
    }
    let spread = workers.clamp(1, rows.div_ceil(min_rows.max(1)));
    let blocks = rows.div_ceil(max_block.max(1)).max(spread);
    let (base, extra) = (rows / blocks, rows % blocks);
    let mut at = 0;
    (0..blocks)
        .map(|k| {
            let count = base + usize::from(k < extra);
            let b = (at, count);
            at += count;
            b
        })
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
        let denoiser = self.denoiser;
        let potential = self.potential;
        let blocks = row_blocks(
            input.particles * n,
            self.chain_block,
            rayon::current_num_threads(),
            min_split_rows(denoiser.flops_per_row()),
        );
        // Each block's rows of x_hat and log_w, split off in order.
        let mut tasks = Vec::with_capacity(blocks.len());
        let (mut xr, mut lr) = (x_hat, log_w);
        for &(first, count) in &blocks {
            let (xb, xrest) = std::mem::take(&mut xr).split_at_mut(count * xd);
            let (lb, lrest) = std::mem::take(&mut lr).split_at_mut(count * nk);
            xr = xrest;
            lr = lrest;
            tasks.push((first, count, xb, lb));
        }
        tasks.into_par_iter().try_for_each_init(
            ChainScratch::default,
            |scratch, (first, count, xb, lb)| {
                let rows = ChainRows {
                    seed: input.seed,
                    step: input.step,
                    n_chains: n,
                    first,
                    count,
                };
                let p0 = rows.first_particle();
                let ps = rows.particles();
                let x_starts = &input.x_noisy[p0 * xd..(p0 + ps) * xd];
                run_chain_rows(denoiser, spec, &rows, x_starts, input.cond, xb, scratch)?;
                for (b, at, cnt) in rows.segments() {
                    let local = at - first;
                    let xs = &xb[local * xd..(local + cnt) * xd];
                    let ls = &mut lb[local * nk..(local + cnt) * nk];
                    if input.k_per_x {
                        // Chain row r (of the B × N matrix) meets only its own N_K rows of k̂0.
                        let ks = &input.k_hat[at * nk * kd..(at + cnt) * nk * kd];
                        for ((x, k), l) in rows_of(xs, xd, cnt)
                            .zip(rows_of(ks, nk * kd, cnt))
                            .zip(rows_mut(ls, nk, cnt))
                        {
                            potential.log_weights(x, 1, k, nk, l)?;
                        }
                    } else {
                        let ks = &input.k_hat[b * nk * kd..(b + 1) * nk * kd];
                        potential.log_weights(xs, cnt, ks, nk, ls)?;
                    }
                    check_no_nan(ls, at * nk)?;
                }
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

#[cfg(test)]
mod tests {
    use super::{MIN_SPLIT_FLOPS, MIN_SPLIT_ROWS, min_split_rows, row_blocks};

    #[test]
    fn blocks_keep_the_rows_that_make_a_split_pay() {
        assert_eq!(min_split_rows(None), MIN_SPLIT_ROWS);
        assert_eq!(min_split_rows(Some(0.0)), MIN_SPLIT_ROWS);
        assert_eq!(min_split_rows(Some(f64::NAN)), MIN_SPLIT_ROWS);
        // The PointMaze MLP keeps the rule it was measured with; 4x the work splits at a quarter.
        assert_eq!(min_split_rows(Some(0.86e6)), 32);
        assert_eq!(min_split_rows(Some(3.68e6)), 8);
        assert_eq!(min_split_rows(Some(1e12)), 1);
        assert_eq!(min_split_rows(Some(MIN_SPLIT_FLOPS / 2.5)), 3);
        // 16 U-Net rows go to two workers, 16 MLP rows stay on one.
        assert_eq!(row_blocks(16, 256, 2, 8), vec![(0, 8), (8, 8)]);
        assert_eq!(row_blocks(16, 256, 2, 32), vec![(0, 16)]);
        assert_eq!(row_blocks(16, 256, 4, 6), vec![(0, 6), (6, 5), (11, 5)]);
    }

    #[test]
    fn row_blocks_cover_the_rows_evenly_within_the_limits() {
        assert!(row_blocks(0, 16, 2, MIN_SPLIT_ROWS).is_empty());
        assert_eq!(
            row_blocks(128, 256, 2, MIN_SPLIT_ROWS),
            vec![(0, 64), (64, 64)]
        );
        assert_eq!(row_blocks(16, 256, 2, MIN_SPLIT_ROWS), vec![(0, 16)]);
        assert_eq!(
            row_blocks(64, 256, 2, MIN_SPLIT_ROWS),
            vec![(0, 32), (32, 32)]
        );
        assert_eq!(
            row_blocks(63, 256, 2, MIN_SPLIT_ROWS),
            vec![(0, 32), (32, 31)]
        );
        assert_eq!(row_blocks(16, 4, 2, MIN_SPLIT_ROWS).len(), 4);
        assert_eq!(row_blocks(1, 256, 4, MIN_SPLIT_ROWS), vec![(0, 1)]);
        assert_eq!(row_blocks(100, 16, 2, MIN_SPLIT_ROWS).len(), 7);
        for (rows, block, workers) in [(100, 16, 2), (1000, 256, 3), (7, 2, 1), (5, 256, 8)] {
            let b = row_blocks(rows, block, workers, MIN_SPLIT_ROWS);
            assert!(b.iter().all(|&(_, c)| c >= 1 && c <= block), "{b:?}");
            assert!(b.len() >= workers.min(rows.div_ceil(MIN_SPLIT_ROWS)));
            let mut at = 0;
            for &(first, count) in &b {
                assert_eq!(first, at);
                at += count;
            }
            assert_eq!(at, rows);
            let (lo, hi) = b
                .iter()
                .fold((usize::MAX, 0), |(l, h), &(_, c)| (l.min(c), h.max(c)));
            assert!(hi - lo <= 1, "{b:?}");
        }
    }
}
