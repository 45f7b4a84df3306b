//! JM2D's Avoiding potential as plain data, for a potential evaluator in another process: the
//! scenario's constraints, the plan normalisation and the weights' constants. The sim wraps it in
//! its versioned service context (`jm2d_sim::service_ctx::SimContext::Avoiding`); this crate knows
//! nothing about IPC.

use jm2d_shared::{Potential, PotentialError};
use serde::{Deserialize, Serialize};

use crate::methods::{AvoidingPotential, ViolationWeights};
use crate::plan::{PlanCodec, X_DIM};
use crate::scenario::Scenario;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AvoidingContext {
    pub scenario: Scenario,
    /// Per-dimension raw limits of the plan normalisation (48 values each).
    pub codec_min: Vec<f32>,
    pub codec_max: Vec<f32>,
    pub weights: ViolationWeights,
}

impl AvoidingContext {
    /// The potential it describes; errors name the refused field.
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
            if v.iter().any(|x| !x.is_finite()) {
                return Err(PotentialError::Context(format!(
                    "avoiding {field} has a non-finite value"
                )));
            }
        }
        self.weights
            .validate()
            .map_err(|e| PotentialError::Context(format!("avoiding weights: {e}")))?;
        Ok(OwnedAvoidingPotential {
            codec: PlanCodec::from_min_max(&self.codec_min, &self.codec_max),
            scenario: self.scenario,
            weights: self.weights,
        })
    }
}

/// The Avoiding potential owning its scenario and codec (what an evaluator holds per request).
#[derive(Debug)]
pub struct OwnedAvoidingPotential {
    pub scenario: Scenario,
    pub codec: PlanCodec,
    pub weights: ViolationWeights,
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
            weights: self.weights,
        }
        .log_weights(xs, nx, ks, nk, out)
    }
}
