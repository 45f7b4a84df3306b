//! Joint sampling on the donut (paper Fig. 3): the planner proposes a start–goal pair
//! x = (s, g) ∈ R⁴ on the donut; the model-based module finds the longest collision-free two-segment
//! path s → v → g with via point k = v ∈ [−1, 1]², around inference-time disc obstacles.
//!
//! V(x, k) = exp(L(s, v, g)/λ) · 1(s and g outside every obstacle, both segments clear of them),
//! p0(k) uniform on [−1, 1]². Many x have no compatible k (an end point inside an obstacle), which
//! is where sequential sampling wastes samples and joint diffusion does not.

use jm2d_shared::baselines::{gibbs, sequential};
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::{
    Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest, Potential, RepairKind,
    SampleError,
};
use serde::{Deserialize, Serialize};

use super::geometry::{Disc, dist};

/// The model-based module of the joint experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathPotential {
    pub obstacles: Vec<Disc>,
    /// Temperature λ of exp(−J/λ) with J = −path length.
    pub lambda: f64,
}

impl PathPotential {
    /// ℓ of one pair: −∞ if infeasible, else L/λ (+ log p0(k) = 0 inside the box).
    pub fn log_weight(&self, x: [f64; 4], k: [f64; 2]) -> f64 {
        if !(k[0].abs() <= 1.0 && k[1].abs() <= 1.0) {
            return f64::NEG_INFINITY;
        }
        let (s, g) = ([x[0], x[1]], [x[2], x[3]]);
        for o in &self.obstacles {
            if o.contains(s) || o.contains(g) || o.hits_segment(s, k) || o.hits_segment(k, g) {
                return f64::NEG_INFINITY;
            }
        }
        (dist(s, k) + dist(k, g)) / self.lambda
    }
}

impl Potential for PathPotential {
    fn x_dim(&self) -> usize {
        4
    }
    fn k_dim(&self) -> usize {
        2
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
        for j in 0..nx {
            let x = [0, 1, 2, 3].map(|d| xs[4 * j + d] as f64);
            for l in 0..nk {
                out[j * nk + l] = self.log_weight(x, [ks[2 * l] as f64, ks[2 * l + 1] as f64]);
            }
        }
        Ok(())
    }
}

/// A joint method of Fig. 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointMethod {
    Sequential,
    Gibbs,
    Jm2d,
}

impl JointMethod {
    pub const ALL: [JointMethod; 3] = [
        JointMethod::Sequential,
        JointMethod::Gibbs,
        JointMethod::Jm2d,
    ];
    pub fn name(self) -> &'static str {
        match self {
            JointMethod::Sequential => "sequential",
            JointMethod::Gibbs => "gibbs",
            JointMethod::Jm2d => "jm2d",
        }
    }
}

/// Metrics of one joint method.
#[derive(Debug, Clone, Serialize)]
pub struct JointMetrics {
    /// Share of returned pairs with V > 0 (after each method's own final model-based step).
    pub compatible: f64,
    /// Share of returned pairs that were feasible without any repair step.
    pub compatible_unrepaired: f64,
    #[serde(skip)]
    pub plan: Plan,
}

/// Runs `method` for `samples` joint samples.
pub fn run<D: Denoiser + ?Sized>(
    method: JointMethod,
    denoiser: &D,
    potential: &PathPotential,
    config: &Jm2dConfig,
    gibbs_rounds: usize,
    samples: usize,
    seed: u64,
) -> Result<JointMetrics, SampleError> {
    let req = PlanRequest {
        seed,
        particles: samples,
        cond: vec![],
    };
    let plan = match method {
        JointMethod::Sequential => sequential(denoiser, potential, config, &req)?,
        JointMethod::Gibbs => gibbs(denoiser, potential, config, &req, gibbs_rounds)?,
        JointMethod::Jm2d => {
            let backend = InProcessBackend::new(denoiser, potential, config.chain_block);
            Jm2dSampler::new(backend, config.clone())?.sample(&req)?
        }
    };
    let n = plan.particles().max(1) as f64;
    let compatible = (0..plan.particles()).filter(|b| plan.feasible(*b)).count() as f64 / n;
    let compatible_unrepaired = (0..plan.particles())
        .filter(|b| plan.feasible(*b) && plan.repair[*b] == RepairKind::None)
        .count() as f64
        / n;
    Ok(JointMetrics {
        compatible,
        compatible_unrepaired,
        plan,
    })
}
