//! Constrained generation on the donut (paper Fig. 9 and App. D): x ∈ R² from the donut and a
//! tight constraint unseen by the planner. As in the paper's App. D, the feasible set has two
//! disjoint parts, only one of which overlaps the data (a small arc of the ring); the other sits in
//! the donut's hole, where projection sends samples that start nearer to it. JM2D runs as conditional
//! generation (Cor. 1: no k, V = 1(x feasible)); the baseline projects onto the box after every
//! denoising step (Christopher et al.).

use jm2d_shared::baselines::{PlainSettings, Projection, projected};
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::{Denoiser, Jm2dConfig, PlanRequest, Potential, SampleError};
use rand::SeedableRng;
use serde::Serialize;

use super::geometry::BoxUnion;
use super::metrics::{chamfer, ood_share};

/// V(x) = 1(x in the feasible union): log-weight 0 inside, −∞ outside; no model-based variable.
#[derive(Debug, Clone)]
pub struct BoxPotential {
    pub feasible: BoxUnion,
}

impl Potential for BoxPotential {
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
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        for (j, row) in out.chunks_mut(nk.max(1)).enumerate().take(nx) {
            let p = [xs[2 * j] as f64, xs[2 * j + 1] as f64];
            let v = if self.feasible.contains(p) {
                0.0
            } else {
                f64::NEG_INFINITY
            };
            row.iter_mut().for_each(|o| *o = v);
        }
        Ok(())
    }
}

/// Euclidean projection onto the feasible union, applied to every iterate.
#[derive(Debug, Clone)]
pub struct BoxProjection {
    pub feasible: BoxUnion,
}

impl Projection for BoxProjection {
    fn project(&self, _level: usize, x: &mut [f32]) {
        let p = self.feasible.project([x[0] as f64, x[1] as f64]);
        for d in 0..2 {
            // Rows are f32: round a point on a box face towards the inside, else the f32 nearest
            // to e.g. −0.15 lies just outside the face and the "projected" sample is infeasible.
            let mut v = p[d] as f32;
            if !self.feasible.contains(with(p, d, v as f64)) {
                let up = v.next_up();
                v = if self.feasible.contains(with(p, d, up as f64)) {
                    up
                } else {
                    v.next_down()
                };
            }
            x[d] = v;
        }
    }
}

fn with(mut p: [f64; 2], d: usize, v: f64) -> [f64; 2] {
    p[d] = v;
    p
}

/// Metrics of one method on the constrained experiment.
#[derive(Debug, Clone, Serialize)]
pub struct ConstrainedMetrics {
    /// Constraint alignment: share of feasible samples.
    pub ca: f64,
    /// Data fidelity: Chamfer distance between all samples and in-distribution feasible reference
    /// samples (rejection samples of the donut prior inside the feasible set). Lower is better.
    pub df: f64,
    /// Share of samples more than 3 stds off the ring.
    pub ood: f64,
    /// Samples that were repaired (JM2D only; the rest came out feasible on their own).
    pub repaired: usize,
    #[serde(skip)]
    pub samples: Vec<[f64; 2]>,
}

fn metrics(
    samples: Vec<[f64; 2]>,
    feasible: &BoxUnion,
    reference: &[[f64; 2]],
    repaired: usize,
) -> ConstrainedMetrics {
    let ca = samples.iter().filter(|p| feasible.contains(**p)).count() as f64
        / samples.len().max(1) as f64;
    ConstrainedMetrics {
        ca,
        df: chamfer(&samples, reference),
        ood: ood_share(&samples),
        repaired,
        samples,
    }
}

/// `count` samples of the donut prior that are feasible (rejection sampling, exact).
pub fn reference_samples(feasible: &BoxUnion, count: usize, seed: u64) -> Vec<[f64; 2]> {
    let prior = super::constrained_prior();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    // The feasible arc holds ~1/12 of the mass; cap the attempts so a bad box cannot loop forever.
    for _ in 0..count * 100_000 {
        if out.len() == count {
            break;
        }
        let s = prior.sample(&mut rng);
        let p = [s[0], s[1]];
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

/// Runs JM2D (conditional generation) with `config`.
pub fn run_jm2d<D: Denoiser + ?Sized>(
    denoiser: &D,
    feasible: &BoxUnion,
    reference: &[[f64; 2]],
    config: &Jm2dConfig,
    samples: usize,
    seed: u64,
) -> Result<ConstrainedMetrics, SampleError> {
    let potential = BoxPotential {
        feasible: feasible.clone(),
    };
    let req = PlanRequest {
        seed,
        particles: samples,
        cond: vec![],
    };
    let plan = jm2d_shared::baselines::conditional(denoiser, &potential, config, &req)?;
    let repaired = plan
        .repair
        .iter()
        .filter(|r| **r != jm2d_shared::RepairKind::None)
        .count();
    Ok(metrics(
        rows_to_points(&plan.x),
        feasible,
        reference,
        repaired,
    ))
}

/// Runs the projection baseline with the same I, η and clipping as `config`.
pub fn run_projection<D: Denoiser + ?Sized>(
    denoiser: &D,
    feasible: &BoxUnion,
    reference: &[[f64; 2]],
    config: &Jm2dConfig,
    samples: usize,
    seed: u64,
) -> Result<ConstrainedMetrics, SampleError> {
    let x = projected(
        denoiser,
        &BoxProjection {
            feasible: feasible.clone(),
        },
        PlainSettings::from(config),
        seed,
        samples,
        &[],
    )?;
    Ok(metrics(rows_to_points(&x), feasible, reference, 0))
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
