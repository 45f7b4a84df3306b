//! MPD (Carvalho et al. 2023, "Motion Planning Diffusion"): cost-gradient guidance of the *noisy*
//! sample during the last quarter of the denoising steps (levels ≤ K/4).
//!
//! The cost is a squared hinge on each planned current position t ≥ 1,
//!   C(x) = Σ_t Σ_i max(0, m − h_i(c_t))²,
//! with h_i the signed distance of constraint i and margin m; after each such step the sample takes
//! `iters` gradient steps c_t ← c_t − η ∇_{c_t} C, evaluated on the noisy sample itself (not on a
//! clean estimate), in metres on the positions (a diagonal preconditioner of the normalised-space
//! gradient). Only the positions carry cost, so only they move.

use jm2d_shared::baselines::Projection;

use crate::plan::{H, PlanCodec, X_DIM, s_idx};
use crate::scenario::Scenario;

#[derive(Debug)]
pub struct MpdGuidance<'a> {
    pub scenario: &'a Scenario,
    pub codec: &'a PlanCodec,
    /// Guide at levels ≤ this (K/4).
    pub max_level: usize,
    /// Step size η.
    pub step: f64,
    /// Gradient steps per denoising step.
    pub iters: usize,
    /// Hinge margin m (metres).
    pub margin: f64,
}

impl MpdGuidance<'_> {
    /// ∇_c C at a position c.
    pub fn grad(&self, c: [f64; 2]) -> [f64; 2] {
        let mut g = [0.0, 0.0];
        for con in &self.scenario.constraints {
            let short = self.margin - con.barrier(c);
            if short > 0.0 {
                let gh = con.barrier_grad(c);
                g[0] -= 2.0 * short * gh[0];
                g[1] -= 2.0 * short * gh[1];
            }
        }
        g
    }
}

impl Projection for MpdGuidance<'_> {
    fn project(&self, level: usize, x: &mut [f32]) {
        if level > self.max_level {
            return;
        }
        let mut raw = [0.0f64; X_DIM];
        self.codec.denormalize(x, &mut raw);
        for _ in 0..self.iters {
            for t in 1..H {
                let c = [raw[s_idx(t, 2)], raw[s_idx(t, 3)]];
                let g = self.grad(c);
                raw[s_idx(t, 2)] -= self.step * g[0];
                raw[s_idx(t, 3)] -= self.step * g[1];
            }
        }
        self.codec.normalize(&raw, x);
    }
}
