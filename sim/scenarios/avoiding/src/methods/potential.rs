//! JM2D's interaction potential for Avoiding as conditional generation (paper Cor. 1; k has width 0),
//! with the released code's near-hard weights:
//!
//!   g(x) = Σ_{t=1}^{H−1} Σ_c depth_c(current xy of s_t; padding),
//!   log V(x) = −penalty · g(x) / temperature,
//!
//! where depth_c is the violation depth of constraint c enlarged by `padding`
//! ([`crate::geometry::Constraint::violation_depth`]). The released sampler normalises
//! softmax(−1000 (g − min g)/0.05) over the N candidates; subtracting min g is a constant shift
//! of the log-weights, which the self-normalised estimator cancels, so V itself needs no
//! knowledge of the other candidates. With penalty/temperature = 20 000 m⁻¹ a candidate 0.1 mm
//! deeper than the best one gets e⁻² of its weight: feasible candidates win whenever there is one,
//! and when none is feasible the least-violating ones do instead of an unweighted mean.
//! s_0 is the current state (inpainted), the same for every candidate, so it is not summed.

use jm2d_shared::Potential;
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::check_pair_shapes;
use serde::{Deserialize, Serialize};

use crate::plan::{H, PlanCodec, X_DIM, current_xy};
use crate::scenario::Scenario;

/// The weights' constants (TOML/serde; defaults = the released code).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViolationWeights {
    /// Penalty coefficient on the violation depth (released: 1000).
    pub penalty: f64,
    /// Softmax temperature (released: 0.05).
    pub temperature: f64,
    /// Enlargement of every constraint when g is computed (m; released: 0.01).
    pub padding: f64,
}

impl Default for ViolationWeights {
    fn default() -> Self {
        Self {
            penalty: 1000.0,
            temperature: 0.05,
            padding: 0.01,
        }
    }
}

impl ViolationWeights {
    /// Errors name the field: penalty and temperature must be finite and > 0, padding ≥ 0.
    pub fn validate(&self) -> Result<(), String> {
        for (field, v) in [("penalty", self.penalty), ("temperature", self.temperature)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("`{field}` = {v} must be finite and > 0"));
            }
        }
        if !(self.padding.is_finite() && self.padding >= 0.0) {
            return Err(format!(
                "`padding` = {} must be finite and ≥ 0",
                self.padding
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct AvoidingPotential<'a> {
    pub scenario: &'a Scenario,
    pub codec: &'a PlanCodec,
    pub weights: ViolationWeights,
}

impl AvoidingPotential<'_> {
    /// g of one raw plan (metres, see the module docs).
    pub fn violation_raw(&self, raw: &[f64]) -> f64 {
        (1..H)
            .map(|t| {
                let p = current_xy(raw, t);
                self.scenario
                    .constraints
                    .iter()
                    .map(|c| c.violation_depth(p, self.weights.padding))
                    .sum::<f64>()
            })
            .sum()
    }

    /// log V of one raw plan.
    pub fn log_v_raw(&self, raw: &[f64]) -> f64 {
        -self.weights.penalty * self.violation_raw(raw) / self.weights.temperature
    }
}

impl Potential for AvoidingPotential<'_> {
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
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        let mut raw = [0.0f64; X_DIM];
        for j in 0..nx {
            self.codec
                .denormalize(&xs[j * X_DIM..(j + 1) * X_DIM], &mut raw);
            let v = if raw.iter().all(|v| v.is_finite()) {
                self.log_v_raw(&raw)
            } else {
                f64::NEG_INFINITY
            };
            out[j * nk..(j + 1) * nk].iter_mut().for_each(|o| *o = v);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Circle, Constraint};

    #[test]
    fn weights_are_near_hard_and_rank_by_depth() {
        let scenario = Scenario {
            name: "disc".into(),
            description: String::new(),
            constraints: vec![Constraint::Circle(Circle {
                x: 0.5,
                y: 0.0,
                r: 0.05,
            })],
        };
        let codec = PlanCodec::from_min_max(&[0.0; X_DIM], &[0.0; X_DIM]); // identity map
        let pot = AvoidingPotential {
            scenario: &scenario,
            codec: &codec,
            weights: ViolationWeights::default(),
        };
        // Three straight plans along x = x0 through y ∈ [−0.1, 0.1].
        let plan = |x0: f64| -> Vec<f64> {
            let mut raw = vec![0.0; X_DIM];
            for t in 0..H {
                raw[crate::plan::s_idx(t, 2)] = x0;
                raw[crate::plan::s_idx(t, 3)] = -0.1 + 0.2 * t as f64 / (H - 1) as f64;
            }
            raw
        };
        let far = pot.log_v_raw(&plan(0.3));
        let grazing = pot.log_v_raw(&plan(0.555)); // inside the 1 cm padding only
        let through = pot.log_v_raw(&plan(0.5));
        assert_eq!(far, 0.0);
        assert!(
            grazing < far && through < grazing,
            "{far} {grazing} {through}"
        );
        // A 1 mm deeper total violation costs a factor e^20.
        let g = pot.violation_raw(&plan(0.555));
        assert!((grazing + 20_000.0 * g).abs() < 1e-9);
        assert!(
            ViolationWeights {
                temperature: 0.0,
                ..ViolationWeights::default()
            }
            .validate()
            .is_err()
        );
    }
}
