//! The built-in demonstration potential behind `jm2d-service demo-evaluator` (used by the
//! benchmark and as the default evaluator). A real scenario brings its own evaluator binary.
//! It lives in the client crate so that every client (the Rust one and the Python package
//! `jm2d`, built on this crate) encodes [`DemoContext`] with the same code.
//!
//! ℓ(x, k) = −‖x − t·1‖² / (2λ) − ‖k − m(x)‖² / 2 − ‖k‖²/2 for feasible pairs, −∞ otherwise,
//! with m(x) = (mean of x) · 1 (couples k to x) and feasibility ‖k‖∞ ≤ k_max and mean(x) ≤ x_limit.

use crate::proto::{WireError, decode_context, encode_context};
use jm2d_shared::potential::check_pair_shapes;
use jm2d_shared::{Potential, PotentialError};
use serde::{Deserialize, Serialize};

/// Schema version of [`DemoContext`].
pub const DEMO_CONTEXT_VERSION: u32 = 1;

/// The scenario context of the demo potential.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoContext {
    pub x_dim: usize,
    pub k_dim: usize,
    /// Target value t of every plan coordinate.
    pub target: f32,
    /// Temperature λ (> 0).
    pub lambda: f64,
    /// Box bound on k.
    pub k_max: f32,
    /// Upper bound on the mean of x.
    pub x_limit: f32,
}

/// The demo potential bound to one context.
#[derive(Debug, Clone)]
pub struct DemoPotential {
    pub ctx: DemoContext,
}

impl DemoContext {
    /// The context bytes a plan order carries ([`encode_context`] of version
    /// [`DEMO_CONTEXT_VERSION`]).
    pub fn encode(&self) -> Result<Vec<u8>, WireError> {
        encode_context(DEMO_CONTEXT_VERSION, self)
    }
}

impl DemoPotential {
    pub fn from_context(bytes: &[u8]) -> Result<Self, PotentialError> {
        let ctx: DemoContext = decode_context(DEMO_CONTEXT_VERSION, bytes)?;
        if !(ctx.lambda.is_finite() && ctx.lambda > 0.0) {
            return Err(PotentialError::Context(format!(
                "`lambda` = {} must be finite and > 0",
                ctx.lambda
            )));
        }
        Ok(Self { ctx })
    }
}

impl Potential for DemoPotential {
    fn x_dim(&self) -> usize {
        self.ctx.x_dim
    }
    fn k_dim(&self) -> usize {
        self.ctx.k_dim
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
        let (xd, kd) = (self.ctx.x_dim, self.ctx.k_dim);
        let c = &self.ctx;
        for j in 0..nx {
            let x = &xs[j * xd..(j + 1) * xd];
            let mean = if xd == 0 {
                0.0
            } else {
                x.iter().map(|v| *v as f64).sum::<f64>() / xd as f64
            };
            let fit: f64 = x
                .iter()
                .map(|v| (*v as f64 - c.target as f64).powi(2))
                .sum::<f64>()
                / (2.0 * c.lambda);
            let x_ok = mean <= c.x_limit as f64;
            for l in 0..nk {
                let k = &ks[l * kd..(l + 1) * kd];
                let k_ok = k.iter().all(|v| v.abs() <= c.k_max);
                out[j * nk + l] = if x_ok && k_ok {
                    let couple: f64 = k.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>();
                    let prior: f64 = k.iter().map(|v| (*v as f64).powi(2)).sum::<f64>();
                    -fit - 0.5 * couple - 0.5 * prior
                } else {
                    f64::NEG_INFINITY
                };
            }
        }
        Ok(())
    }
}

/// The factory `demo-evaluator` serves.
pub fn demo_factory(ctx: &[u8]) -> Result<Box<dyn Potential>, PotentialError> {
    Ok(Box::new(DemoPotential::from_context(ctx)?))
}
