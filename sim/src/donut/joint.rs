//! Joint sampling on the donut (paper Fig. 2/3): the planner proposes x = (p1, p2) ∈ R⁴, two points
//! of the donut data; the model-based module chooses k ∈ [−1, 1]², mapped to a point q(k) of the
//! plane, so that both segments q–p1 and q–p2 avoid every disc obstacle, and it prefers long ones:
//!
//!   ℓ(x, k) = −J(k | x)/λ  if both segments are clear of every obstacle and k ∈ [−1, 1]², else −∞,
//!
//! with J = −(|q − p1| + |q − p2| + |p1 − p2|) (the triangle's perimeter, the released task) or
//! J = −(|q − p1| + |q − p2|) (a two-segment path via q, the project's earlier variant). A segment
//! "avoids" a disc when its closest point is outside it, so an end point inside a disc is
//! infeasible too. Many x have no compatible k at all, which is where sequential sampling wastes
//! samples and joint diffusion does not.

use jm2d_shared::baselines::{gibbs_per_step, sequential};
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::pairwise;
use jm2d_shared::{
    Denoiser, InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest, Potential, SampleError,
};
use serde::{Deserialize, Serialize};

use super::geometry::{Disc, dist};

/// How k ∈ [−1, 1]² becomes a point of the plane. Externally tagged (TOML `k_map = "identity"` or
/// `k_map = { polar = { radius = 0.6 } }`): it travels in the service's binary context encoding.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum KMap {
    /// q = k.
    Identity,
    /// q = |k₀| · radius · (cos 2πk₁, sin 2πk₁) (the released task: radius 0.6).
    Polar { radius: f64 },
}

impl KMap {
    pub fn point(self, k: [f64; 2]) -> [f64; 2] {
        match self {
            KMap::Identity => k,
            KMap::Polar { radius } => {
                let (r, t) = (k[0].abs() * radius, std::f64::consts::TAU * k[1]);
                [r * t.cos(), r * t.sin()]
            }
        }
    }
}

/// What the module maximises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// |q − p1| + |q − p2| + |p1 − p2|.
    Perimeter,
    /// |q − p1| + |q − p2|.
    PathLength,
}

/// The model-based module of the joint experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointPotential {
    pub obstacles: Vec<Disc>,
    /// Temperature λ of exp(−J/λ).
    pub lambda: f64,
    pub k_map: KMap,
    pub objective: Objective,
}

impl JointPotential {
    /// ℓ of one pair: −∞ if infeasible, else −J/λ (log p0(k) = 0 inside the box).
    pub fn log_weight(&self, x: [f64; 4], k: [f64; 2]) -> f64 {
        if !(k[0].abs() <= 1.0 && k[1].abs() <= 1.0) {
            return f64::NEG_INFINITY;
        }
        let q = self.k_map.point(k);
        let (p1, p2) = ([x[0], x[1]], [x[2], x[3]]);
        if self
            .obstacles
            .iter()
            .any(|o| o.hits_segment(q, p1) || o.hits_segment(q, p2))
        {
            return f64::NEG_INFINITY;
        }
        let legs = dist(q, p1) + dist(q, p2);
        match self.objective {
            Objective::Perimeter => (legs + dist(p1, p2)) / self.lambda,
            Objective::PathLength => legs / self.lambda,
        }
    }

    /// Whether some k on a `grid` × `grid` lattice of [−1, 1]² makes x compatible: tells a plan
    /// no module could serve from a module that missed its k.
    pub fn admissible(&self, x: [f64; 4], grid: usize) -> bool {
        let at = |q: usize| -1.0 + 2.0 * q as f64 / (grid.max(2) - 1) as f64;
        (0..grid).any(|a| (0..grid).any(|b| self.log_weight(x, [at(a), at(b)]).is_finite()))
    }
}

impl Potential for JointPotential {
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
        pairwise(self, xs, nx, ks, nk, out, |x, k| {
            self.log_weight(
                [x[0] as f64, x[1] as f64, x[2] as f64, x[3] as f64],
                [k[0] as f64, k[1] as f64],
            )
        })
    }
}

/// A joint method of Fig. 2/3.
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

/// Settings of the three joint methods.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSettings {
    /// JM2D's sampler (I, N, N_K, k schedule, clipping, own k per x, refinement, repair). The
    /// sequential baseline's k | x uses its I, N_K, k schedule and refinement.
    pub jm2d: Jm2dConfig,
    /// Gibbs: its sampler settings (N for x | k) and N_K of the k | x step.
    pub gibbs: Jm2dConfig,
    pub gibbs_n_k: usize,
}

/// Metrics of one joint method.
#[derive(Debug, Clone, Serialize)]
pub struct JointMetrics {
    /// Share of returned pairs with V > 0 as the method produced them, without any repair step.
    pub compatible: f64,
    /// Share of returned pairs that a final repair step made compatible (reported apart).
    pub repaired: f64,
    /// Share of plans with a point outside the data's support.
    pub ood: f64,
    /// Share of plans for which some k (on a 101 × 101 lattice) is compatible: the ceiling of
    /// `compatible` given the plans.
    pub admissible: f64,
    /// Share of (level, sample) steps in which every candidate pair was infeasible (JM2D; Gibbs:
    /// its x | k step; 0 for sequential, whose x ignores the module).
    pub fallback: f64,
    /// Mean objective −J over the compatible pairs without repair (triangle perimeter or path
    /// length; NaN if there is none).
    pub mean_objective: f64,
    #[serde(skip)]
    pub plan: Plan,
}

/// Runs `method` for `samples` joint samples; `is_ood` judges one point of the plane.
pub fn run<D: Denoiser + ?Sized>(
    method: JointMethod,
    denoiser: &D,
    potential: &JointPotential,
    settings: &JointSettings,
    samples: usize,
    seed: u64,
    is_ood: &dyn Fn([f64; 2]) -> bool,
) -> Result<JointMetrics, SampleError> {
    let req = PlanRequest {
        seed,
        particles: samples,
        cond: vec![],
    };
    let plan = match method {
        JointMethod::Sequential => sequential(denoiser, potential, &settings.jm2d, &req)?,
        JointMethod::Gibbs => gibbs_per_step(
            denoiser,
            potential,
            &settings.gibbs,
            &req,
            settings.gibbs_n_k,
        )?,
        JointMethod::Jm2d => {
            let backend = InProcessBackend::new(denoiser, potential, settings.jm2d.chain_block);
            Jm2dSampler::new(backend, settings.jm2d.clone())?.sample(&req)?
        }
    };
    let n = plan.particles().max(1) as f64;
    let ood = (0..plan.particles())
        .filter(|b| {
            let x = plan.x_row(*b);
            is_ood([x[0] as f64, x[1] as f64]) || is_ood([x[2] as f64, x[3] as f64])
        })
        .count() as f64
        / n;
    let admissible = (0..plan.particles())
        .filter(|b| {
            let x = plan.x_row(*b);
            potential.admissible([0, 1, 2, 3].map(|d| x[d] as f64), 101)
        })
        .count() as f64
        / n;
    let clean: Vec<usize> = (0..plan.particles())
        .filter(|b| plan.feasible(*b) && plan.repair[*b] == jm2d_shared::RepairKind::None)
        .collect();
    let lambda = potential.lambda;
    let mean_objective = if clean.is_empty() {
        f64::NAN
    } else {
        clean
            .iter()
            .map(|b| plan.log_weight[*b] * lambda)
            .sum::<f64>()
            / clean.len() as f64
    };
    let fallback = plan
        .steps
        .iter()
        .map(|s| s.fallback_particles)
        .sum::<usize>() as f64
        / (plan.steps.len() * plan.particles()).max(1) as f64;
    Ok(JointMetrics {
        fallback,
        compatible: plan.feasible_unrepaired_share(),
        repaired: plan.repaired_share(),
        ood,
        admissible,
        mean_objective,
        plan,
    })
}
