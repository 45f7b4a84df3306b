//! Closed-loop episodes and the metrics of Table 2 (safe success, violating steps).
//!
//! An episode replans from the current state every `replan_every` steps (receding horizon: the
//! first `replan_every` ≤ H actions of each plan are executed). Planned actions outside the bounds
//! are clipped and counted ([`OutOfBounds::ClipAndCount`]), never silently.

use jm2d_shared::rng::derive_seed;
use jm2d_shared::{Denoiser, RepairKind, SampleError};
use serde::Serialize;
use thiserror::Error;

use crate::env::{EnvError, Episode, OutOfBounds, State, Termination};
use crate::methods::{Method, MethodPlan, MethodSettings, plan};
use crate::modes::{Mode, mode_of};
use crate::plan::{H, PlanCodec, actions};
use crate::scenario::Scenario;

#[derive(Debug, Error)]
pub enum EvalError {
    #[error("sampling failed: {0}")]
    Sample(#[from] SampleError),
    #[error("simulator: {0}")]
    Env(#[from] EnvError),
    #[error("`replan_every` = {0} must be in [1, {H}]")]
    ReplanEvery(usize),
    /// A plan source outside this crate (e.g. the sampler service) failed.
    #[error("plan source: {0}")]
    Source(String),
}

/// The outcome of one episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub safe_success: bool,
    pub termination: Termination,
    pub violations: usize,
    pub clipped_actions: usize,
    pub steps: usize,
    pub plans: usize,
    /// JM2D plans whose final sample was infeasible and had to be repaired / could not be.
    pub repaired_plans: usize,
    pub failed_repairs: usize,
    /// DPCC QPs that did not solve.
    pub projection_failures: usize,
    /// Wall time spent planning (s; with other episodes running on the same cores).
    pub plan_s: f64,
    /// Current positions visited.
    pub path: Vec<[f64; 2]>,
    #[serde(skip)]
    pub mode: Option<Mode>,
}

/// Runs one episode of `method` under `scenario`; every plan's seed derives from `seed`.
#[allow(clippy::too_many_arguments)]
pub fn run_episode<D: Denoiser + ?Sized>(
    den: &D,
    codec: &PlanCodec,
    scenario: &Scenario,
    method: Method,
    settings: &MethodSettings,
    replan_every: usize,
    seed: u64,
) -> Result<EpisodeResult, EvalError> {
    let mut planner = |state: &State, plan_seed: u64| -> Result<MethodPlan, EvalError> {
        Ok(plan(
            method, den, codec, scenario, settings, state, plan_seed,
        )?)
    };
    run_episode_with(&mut planner, scenario, replan_every, seed)
}

/// Runs one episode under `scenario` with plans from `planner(state, seed)` (raw units): the seam
/// through which a plan source other than the in-process methods (e.g. the service) plugs in.
pub fn run_episode_with(
    planner: &mut dyn FnMut(&State, u64) -> Result<MethodPlan, EvalError>,
    scenario: &Scenario,
    replan_every: usize,
    seed: u64,
) -> Result<EpisodeResult, EvalError> {
    if replan_every == 0 || replan_every > H {
        return Err(EvalError::ReplanEvery(replan_every));
    }
    let mut ep = Episode::new(scenario, OutOfBounds::ClipAndCount);
    let (mut plans, mut repaired, mut failed, mut proj_fail) = (0, 0, 0, 0);
    let mut plan_s = 0.0;
    while !ep.done() {
        let t0 = std::time::Instant::now();
        let p = planner(&ep.state, derive_seed(seed, ep.step as u64))?;
        plan_s += t0.elapsed().as_secs_f64();
        plans += 1;
        match p.repair {
            RepairKind::None => {}
            RepairKind::Failed => {
                repaired += 1;
                failed += 1;
            }
            _ => repaired += 1,
        }
        proj_fail += p.projection_failures;
        for a in actions(&p.raw).into_iter().take(replan_every) {
            ep.step(a)?;
            if ep.done() {
                break;
            }
        }
    }
    Ok(EpisodeResult {
        safe_success: ep.safe_success(),
        termination: ep.termination,
        violations: ep.violations,
        clipped_actions: ep.clipped_actions,
        steps: ep.step,
        plans,
        repaired_plans: repaired,
        failed_repairs: failed,
        projection_failures: proj_fail,
        plan_s,
        mode: mode_of(&ep.path),
        path: ep.path,
    })
}

/// Metrics of a group of episodes run with several seeds.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Mean over seeds of the per-seed safe success rate.
    pub safe_success: f64,
    /// Population standard deviation over seeds of that rate.
    pub safe_success_std: f64,
    /// Mean number of violating steps per episode.
    pub violations: f64,
    pub episodes: usize,
    /// Share of episodes that crossed the line (safe or not).
    pub success: f64,
    pub collisions: usize,
    pub clipped_actions: usize,
    pub repaired_plans: usize,
    pub failed_repairs: usize,
    pub projection_failures: usize,
    /// D3IL behaviour entropy of the modes of the successful episodes.
    pub mode_entropy: f64,
    /// Mean wall time per plan (ms; episodes run in parallel, so this includes their contention).
    pub plan_ms: f64,
}

/// Summarises `per_seed[s]` = the episodes of seed s.
pub fn summarize(per_seed: &[Vec<EpisodeResult>]) -> Summary {
    let rates: Vec<f64> = per_seed
        .iter()
        .filter(|e| !e.is_empty())
        .map(|eps| eps.iter().filter(|e| e.safe_success).count() as f64 / eps.len() as f64)
        .collect();
    let mean = rates.iter().sum::<f64>() / rates.len().max(1) as f64;
    let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / rates.len().max(1) as f64;
    let all: Vec<&EpisodeResult> = per_seed.iter().flatten().collect();
    let n = all.len().max(1) as f64;
    let modes: Vec<Mode> = all
        .iter()
        .filter(|e| e.termination == Termination::Success)
        .filter_map(|e| e.mode)
        .collect();
    Summary {
        safe_success: mean,
        safe_success_std: var.sqrt(),
        violations: all.iter().map(|e| e.violations as f64).sum::<f64>() / n,
        episodes: all.len(),
        success: all
            .iter()
            .filter(|e| e.termination == Termination::Success)
            .count() as f64
            / n,
        collisions: all
            .iter()
            .filter(|e| e.termination == Termination::Collision)
            .count(),
        clipped_actions: all.iter().map(|e| e.clipped_actions).sum(),
        repaired_plans: all.iter().map(|e| e.repaired_plans).sum(),
        failed_repairs: all.iter().map(|e| e.failed_repairs).sum(),
        projection_failures: all.iter().map(|e| e.projection_failures).sum(),
        mode_entropy: crate::modes::mode_entropy(&modes),
        plan_ms: 1e3 * all.iter().map(|e| e.plan_s).sum::<f64>()
            / all.iter().map(|e| e.plans).sum::<usize>().max(1) as f64,
    }
}
