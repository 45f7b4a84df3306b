//! Avoiding through the JM2D service: JM2D's potential travels as an `AvoidingContext`; the
//! planner's inpainting runs inside a denoiser worker (`jm2d-sim denoiser-worker --inpaint-avoiding`),
//! and [`ServicePlanner`] plugs into the episode loop (`jm2d_avoiding::eval::run_episode_with`).

use std::time::{Duration, Instant};

use jm2d_avoiding::context::AvoidingContext;
use jm2d_avoiding::env::State;
use jm2d_avoiding::eval::EvalError;
use jm2d_avoiding::methods::MethodPlan;
use jm2d_avoiding::plan::{PlanCodec, X_DIM};
use jm2d_client::{Client, PlanOrder};
use jm2d_shared::{Jm2dConfig, PlanRequest};

use crate::service_ctx::SimContext;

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
