//! Avoiding through the JM2D service: JM2D's potential travels as an [`AvoidingContext`]; the
//! planner's inpainting runs inside a denoiser worker (`jm2d-sim denoiser-worker --inpaint-avoiding`),
//! and [`ServicePlanner`] plugs into the episode loop (`jm2d_avoiding::eval::run_episode_with`).

use std::time::{Duration, Instant};

use jm2d_avoiding::env::State;
use jm2d_avoiding::eval::EvalError;
use jm2d_avoiding::methods::{AvoidingPotential, MethodPlan};
use jm2d_avoiding::plan::{PlanCodec, X_DIM};
use jm2d_avoiding::scenario::Scenario;
use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{Jm2dConfig, PlanRequest, Potential, PotentialError};
use serde::{Deserialize, Serialize};

use crate::service_ctx::SimContext;

/// JM2D's Avoiding potential as plain data: the constraints, the plan normalisation, λ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AvoidingContext {
    pub scenario: Scenario,
    /// Per-dimension raw limits of the plan normalisation (48 values each).
    pub codec_min: Vec<f32>,
    pub codec_max: Vec<f32>,
    /// Temperature of the progress objective (m).
    pub lambda: f64,
}

impl AvoidingContext {
    pub fn potential(self) -> Result<OwnedAvoidingPotential, PotentialError> {
        for (field, v) in [
            ("codec_min", &self.codec_min),
            ("codec_max", &self.codec_max),
        ] {
            if v.len() != X_DIM {
                return Err(PotentialError::Context(format!(
                    "avoiding {field} has {} values, expected {X_DIM}",
                    v.len()
                )));
            }
        }
        if !(self.lambda.is_finite() && self.lambda > 0.0) {
            return Err(PotentialError::Context(format!(
                "avoiding lambda must be > 0, got {}",
                self.lambda
            )));
        }
        Ok(OwnedAvoidingPotential {
            codec: PlanCodec::from_min_max(&self.codec_min, &self.codec_max),
            scenario: self.scenario,
            lambda: self.lambda,
        })
    }
}

/// The Avoiding potential owning its scenario and codec (what an evaluator holds per request).
#[derive(Debug)]
pub struct OwnedAvoidingPotential {
    pub scenario: Scenario,
    pub codec: PlanCodec,
    pub lambda: f64,
}

impl Potential for OwnedAvoidingPotential {
    fn x_dim(&self) -> usize {
        X_DIM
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
        AvoidingPotential {
            scenario: &self.scenario,
            codec: &self.codec,
            lambda: self.lambda,
        }
        .log_weights(xs, nx, ks, nk, out)
    }
}

/// JM2D plans for Avoiding from the service (connects on first use).
#[derive(Debug)]
pub struct ServicePlanner {
    pub service: String,
    pub client: Option<Client>,
    pub codec: PlanCodec,
    /// Encoded [`SimContext::Avoiding`] of the episode's scenario.
    pub context: Vec<u8>,
    pub config: Jm2dConfig,
    pub timeout: Duration,
}

impl ServicePlanner {
    pub fn new(
        service: &str,
        context: &AvoidingContext,
        config: Jm2dConfig,
        timeout: Duration,
    ) -> Result<Self, EvalError> {
        let bytes = SimContext::Avoiding(Box::new(context.clone()))
            .encode()
            .map_err(|e| EvalError::Source(e.to_string()))?;
        Ok(Self {
            service: service.into(),
            client: None,
            codec: PlanCodec::from_min_max(&context.codec_min, &context.codec_max),
            context: bytes,
            config,
            timeout,
        })
    }

    /// One JM2D plan (raw units) for `state`.
    pub fn plan(&mut self, state: &State, seed: u64) -> Result<MethodPlan, EvalError> {
        let err = |e: &dyn std::fmt::Display| EvalError::Source(format!("jm2d via service: {e}"));
        if self.client.is_none() {
            self.client = Some(Client::connect(&self.service).map_err(|e| err(&e))?);
        }
        let client = self.client.as_mut().ok_or_else(|| err(&"not connected"))?;
        let order = PlanOrder {
            request: PlanRequest {
                seed,
                particles: 1,
                cond: self.codec.cond(state),
            },
            config: Some(self.config.clone()),
            k_dim: 0,
            context: self.context.clone(),
            deadline_unix_ms: None,
        };
        let plan = client
            .plan(order, Instant::now() + self.timeout)
            .map_err(|e| err(&e))?;
        let mut raw = vec![0.0f64; X_DIM];
        self.codec.denormalize(&plan.x, &mut raw);
        Ok(MethodPlan {
            raw,
            repair: plan.repair[0],
            projection_failures: 0,
        })
    }
}
