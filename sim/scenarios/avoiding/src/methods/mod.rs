//! The methods of Table 2, each producing one plan for the current state:
//! - [`Method::Planner`]: the Diffuser-style planner alone;
//! - [`Method::Jm2d`]: JM2D as conditional generation (Cor. 1) with [`AvoidingPotential`];
//! - [`Method::Dpcc`]: projection under the linear model after each step at t ≤ K/2 ([`dpcc`]);
//! - [`Method::SafeDiffuser`]: per-state CBF projection after every step ([`safediffuser`]);
//! - [`Method::Mpd`]: cost-gradient guidance of the noisy sample, last quarter of steps ([`mpd`]).

pub mod dpcc;
pub mod mpd;
pub mod potential;
pub mod safediffuser;

use jm2d_shared::baselines::{self, PlainSettings, Projection};
use jm2d_shared::{Denoiser, Jm2dConfig, PlanRequest, RepairKind, SampleError};
use serde::{Deserialize, Serialize};

use crate::env::State;
use crate::plan::{PlanCodec, X_DIM};
use crate::scenario::Scenario;
pub use dpcc::DpccProjection;
pub use mpd::MpdGuidance;
pub use potential::{AvoidingPotential, ViolationWeights};
pub use safediffuser::SafeDiffuserProjection;

/// A method of Table 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Planner,
    Jm2d,
    Dpcc,
    SafeDiffuser,
    Mpd,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::Planner,
        Method::Jm2d,
        Method::Dpcc,
        Method::SafeDiffuser,
        Method::Mpd,
    ];
    /// The name used in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Method::Planner => "planner",
            Method::Jm2d => "jm2d",
            Method::Dpcc => "dpcc",
            Method::SafeDiffuser => "safediffuser",
            Method::Mpd => "mpd",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }
}

/// Settings of all methods (TOML; unknown keys rejected, defaults explicit).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MethodSettings {
    /// JM2D's sampler; its `steps` (K), `clip_x`, `inner_eta` and `noise_scale` are also the
    /// baselines' sampler.
    pub jm2d: Jm2dConfig,
    /// JM2D's violation weights (penalty, temperature, padding).
    pub weights: ViolationWeights,
    /// DPCC's constraint tightening (m).
    pub dpcc_tighten: f64,
    /// MPD's step size η, gradient steps per denoising step and hinge margin (m).
    pub mpd_step: f64,
    pub mpd_iters: usize,
    pub mpd_margin: f64,
    /// SafeDiffuser's sweeps of the per-state projection.
    pub safediffuser_sweeps: usize,
}

impl Default for MethodSettings {
    fn default() -> Self {
        Self {
            // The released settings: K = 20 DDPM steps (η = 1, clipped x̂0) with every draw
            // scaled by 0.5, N = 100 full nested chains.
            jm2d: Jm2dConfig {
                steps: 20,
                n_chains: 100,
                n_k: 1,
                noise_scale: 0.5,
                ..Jm2dConfig::default()
            },
            weights: ViolationWeights::default(),
            dpcc_tighten: 0.025,
            mpd_step: 0.25,
            mpd_iters: 1,
            mpd_margin: 0.01,
            safediffuser_sweeps: 20,
        }
    }
}

/// One method's plan for the current state, in raw units.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodPlan {
    pub raw: Vec<f64>,
    /// JM2D only: how an infeasible final sample was handled.
    pub repair: RepairKind,
    /// DPCC only: QPs that failed during this plan.
    pub projection_failures: usize,
}

/// Plans with `method` from raw state `state` under `scenario`, with the inpainting denoiser `den`.
pub fn plan<D: Denoiser + ?Sized>(
    method: Method,
    den: &D,
    codec: &PlanCodec,
    scenario: &Scenario,
    settings: &MethodSettings,
    state: &State,
    seed: u64,
) -> Result<MethodPlan, SampleError> {
    let cond = codec.cond(state);
    let plain = PlainSettings {
        steps: settings.jm2d.steps,
        eta: settings.jm2d.inner_eta,
        clip: settings.jm2d.clip_x,
        noise_scale: settings.jm2d.noise_scale,
    };
    let k = settings.jm2d.steps;
    let run = |proj: &dyn Projection| -> Result<Vec<f32>, SampleError> {
        baselines::projected(den, proj, plain, seed, 1, &cond)
    };
    let mut failures = 0;
    let mut repair = RepairKind::None;
    let x: Vec<f32> = match method {
        Method::Planner => baselines::sample_planner(den, plain, seed, 1, &cond)?,
        Method::Jm2d => {
            let pot = AvoidingPotential {
                scenario,
                codec,
                weights: settings.weights,
            };
            let req = PlanRequest {
                seed,
                particles: 1,
                cond: cond.clone(),
            };
            let p = baselines::conditional(den, &pot, &settings.jm2d, &req)?;
            repair = p.repair[0];
            p.x
        }
        Method::Dpcc => {
            let proj = DpccProjection::new(scenario, codec, *state, settings.dpcc_tighten, k);
            let x = run(&proj)?;
            failures = proj.failures.load(std::sync::atomic::Ordering::Relaxed);
            x
        }
        Method::SafeDiffuser => run(&SafeDiffuserProjection {
            scenario,
            codec,
            sweeps: settings.safediffuser_sweeps,
        })?,
        Method::Mpd => run(&MpdGuidance {
            scenario,
            codec,
            max_level: k / 4,
            step: settings.mpd_step,
            iters: settings.mpd_iters,
            margin: settings.mpd_margin,
        })?,
    };
    let mut raw = vec![0.0f64; X_DIM];
    codec.denormalize(&x, &mut raw);
    Ok(MethodPlan {
        raw,
        repair,
        projection_failures: failures,
    })
}
