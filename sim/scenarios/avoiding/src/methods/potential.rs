//! JM2D's interaction potential for Avoiding as conditional generation (paper Cor. 1; k has width 0):
//!
//!   V(x) = 1(no test-time constraint is violated by the current xy of s_1..s_{H−1}) · exp(−J(x)/λ),
//!   J(x) = −(y_{H−1} − y_0) (metres of progress towards the goal line along the plan),
//!
//! so among feasible plans JM2D mildly prefers those that make progress (λ = 0.05 m by default:
//! one step of 0.01 m changes the weight by e^0.2). s_0 is the current state (inpainted), which
//! the plan cannot change, so it is not checked.

use jm2d_shared::Potential;
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::check_pair_shapes;

use crate::plan::{H, PlanCodec, X_DIM, current_xy};
use crate::scenario::Scenario;

#[derive(Debug, Clone)]
pub struct AvoidingPotential<'a> {
    pub scenario: &'a Scenario,
    pub codec: &'a PlanCodec,
    /// Temperature λ of the progress objective (metres); must be > 0.
    pub lambda: f64,
}

impl AvoidingPotential<'_> {
    /// log V of one raw plan (−∞ when a state violates a constraint).
    pub fn log_v_raw(&self, raw: &[f64]) -> f64 {
        if (1..H).any(|t| self.scenario.violated(current_xy(raw, t))) {
            return f64::NEG_INFINITY;
        }
        let progress = current_xy(raw, H - 1)[1] - current_xy(raw, 0)[1];
        progress / self.lambda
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
