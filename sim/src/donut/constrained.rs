//! Constrained generation on the donut (paper Fig. 9, App. D): x ∈ R² from the donut data under a
//! constraint the planner never saw. The released task ("great_wall_rectangle"): the annulus data
//! must avoid a super-ellipse wall over x ∈ (−1.2, 0.8), which leaves only the cap x ≥ 0.8 (~7 % of
//! the data) valid. JM2D runs as conditional generation (Cor. 1: no k, V = 1(x feasible), so
//! infeasible candidates get weight 0); the baseline projects onto the feasible set after every
//! denoising step (Christopher et al.), which is always valid but leaves the data where the
//! nearest feasible point is off the donut.

use jm2d_shared::baselines::{PlainSettings, Projection, projected};
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::pairwise;
use jm2d_shared::{Denoiser, Jm2dConfig, PlanRequest, Potential, SampleError};
use rand::SeedableRng;
use serde::Serialize;

use super::data::DonutData;
use super::geometry::FeasibleSet;
use super::metrics::chamfer;

/// V(x) = 1(x feasible): log-weight 0 inside, −∞ outside; no model-based variable.
#[derive(Debug, Clone)]
pub struct FeasiblePotential {
    pub feasible: FeasibleSet,
}

impl Potential for FeasiblePotential {
    fn x_dim(&self) -> usize {
        2
    }
    fn k_dim(&self) -> usize {
        0
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        pairwise(self, xs, nx, ks, nk, out, |x, _| {
            if self.feasible.contains([x[0] as f64, x[1] as f64]) {
                0.0
            } else {
                f64::NEG_INFINITY
            }
        })
    }
}

/// Euclidean projection onto the feasible set, applied to every iterate.
#[derive(Debug, Clone)]
pub struct FeasibleProjection {
    pub feasible: FeasibleSet,
}

impl Projection for FeasibleProjection {
    fn project(&self, _level: usize, x: &mut [f32]) {
        // Rows are f32: `project_f32` returns a point that is feasible after rounding.
        let v = self.feasible.project_f32([x[0] as f64, x[1] as f64]);
        x[..2].copy_from_slice(&v);
    }
}

/// Metrics of one method on the constrained experiment.
#[derive(Debug, Clone, Serialize)]
pub struct ConstrainedMetrics {
    /// Constraint alignment: share of samples feasible as the method produced them (no repair).
    pub ca: f64,
    /// Share of samples a final repair step made feasible (JM2D only; reported apart from CA).
    pub repaired: f64,
    /// Data fidelity: Chamfer distance between the samples and feasible in-distribution
    /// reference samples (rejection samples of the data inside the feasible set). Lower is better.
    pub df: f64,
    /// Share of samples out of the data's support.
    pub ood: f64,
    /// Share of (level, sample) steps in which every candidate was infeasible, so the step fell
    /// back to the planner's own estimate (JM2D only).
    pub fallback: f64,
    #[serde(skip)]
    pub samples: Vec<[f64; 2]>,
}

fn metrics(
    samples: Vec<[f64; 2]>,
    unrepaired_feasible: usize,
    repaired: usize,
    data: &DonutData,
    reference: &[[f64; 2]],
) -> ConstrainedMetrics {
    let n = samples.len().max(1) as f64;
    ConstrainedMetrics {
        ca: unrepaired_feasible as f64 / n,
        repaired: repaired as f64 / n,
        df: chamfer(&samples, reference),
        ood: samples.iter().filter(|p| data.is_ood(**p)).count() as f64 / n,
        fallback: 0.0,
        samples,
    }
}

/// `count` draws of the data inside the feasible set (rejection sampling, exact); fewer if the
/// set holds less than 1/100,000 of the data.
pub fn reference_samples(
    data: &DonutData,
    feasible: &FeasibleSet,
    count: usize,
    seed: u64,
) -> Vec<[f64; 2]> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count.saturating_mul(100_000) {
        if out.len() == count {
            break;
        }
        let p = data.sample(&mut rng);
        if feasible.contains(p) {
            out.push(p);
        }
    }
    out
}

fn rows_to_points(x: &[f32]) -> Vec<[f64; 2]> {
    x.chunks_exact(2)
        .map(|r| [r[0] as f64, r[1] as f64])
        .collect()
}

/// The experiment's inputs besides the planner and the sampler settings.
#[derive(Debug, Clone, Copy)]
pub struct ConstrainedTask<'a> {
    pub data: &'a DonutData,
    pub feasible: &'a FeasibleSet,
    pub reference: &'a [[f64; 2]],
}

/// Runs JM2D (conditional generation) with `config` for `samples` samples.
pub fn run_jm2d<D: Denoiser + ?Sized>(
    denoiser: &D,
    task: ConstrainedTask<'_>,
    config: &Jm2dConfig,
    samples: usize,
    seed: u64,
) -> Result<ConstrainedMetrics, SampleError> {
    let potential = FeasiblePotential {
        feasible: task.feasible.clone(),
    };
    let req = PlanRequest {
        seed,
        particles: samples,
        cond: vec![],
    };
    let plan = jm2d_shared::baselines::conditional(denoiser, &potential, config, &req)?;
    let unrepaired = (plan.feasible_unrepaired_share() * samples as f64).round() as usize;
    let repaired = (plan.repaired_share() * samples as f64).round() as usize;
    let fallback = plan
        .steps
        .iter()
        .map(|s| s.fallback_particles)
        .sum::<usize>() as f64
        / (plan.steps.len() * samples).max(1) as f64;
    Ok(ConstrainedMetrics {
        fallback,
        ..metrics(
            rows_to_points(&plan.x),
            unrepaired,
            repaired,
            task.data,
            task.reference,
        )
    })
}

/// Runs the projection baseline with the same I, η and clipping as `config`.
pub fn run_projection<D: Denoiser + ?Sized>(
    denoiser: &D,
    task: ConstrainedTask<'_>,
    config: &Jm2dConfig,
    samples: usize,
    seed: u64,
) -> Result<ConstrainedMetrics, SampleError> {
    let x = projected(
        denoiser,
        &FeasibleProjection {
            feasible: task.feasible.clone(),
        },
        PlainSettings::from(config),
        seed,
        samples,
        &[],
    )?;
    let points = rows_to_points(&x);
    let feasible = points
        .iter()
        .filter(|p| task.feasible.contains(**p))
        .count();
    Ok(metrics(points, feasible, 0, task.data, task.reference))
}

/// Unconstrained samples of the planner (for the plot's background and as a sanity check).
pub fn run_planner<D: Denoiser + ?Sized>(
    denoiser: &D,
    config: &Jm2dConfig,
    samples: usize,
    seed: u64,
) -> Result<Vec<[f64; 2]>, SampleError> {
    let x = jm2d_shared::baselines::sample_planner(
        denoiser,
        PlainSettings::from(config),
        seed,
        samples,
        &[],
    )?;
    Ok(rows_to_points(&x))
}
