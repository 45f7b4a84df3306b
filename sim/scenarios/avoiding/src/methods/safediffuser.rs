//! SafeDiffuser (Xiao et al. 2023): after *every* denoising step, each planned state is made to
//! satisfy the constraints on its own by a control-barrier-function projection, without regard
//! to the dynamics that links the states (hence its "trap" behaviour).
//!
//! Per state t ≥ 1 the current xy c is replaced by the solution of
//!   min ‖c' − c‖²  s.t.  h_i(c) + ∇h_i(c)·(c' − c) ≥ 0  for every constraint i,
//! the CBF condition with the barrier linearised at c (exact for half-planes), solved by cyclic
//! projections onto the half-planes (they are few, and the iteration is exact when they do not
//! interact). Only the positions are changed: actions and desired positions keep their denoised
//! values, as the per-state method does not model how they relate.

use jm2d_shared::baselines::Projection;

use crate::plan::{H, PlanCodec, X_DIM, s_idx};
use crate::scenario::Scenario;

#[derive(Debug)]
pub struct SafeDiffuserProjection<'a> {
    pub scenario: &'a Scenario,
    pub codec: &'a PlanCodec,
    /// Sweeps of the cyclic projection.
    pub sweeps: usize,
}

impl SafeDiffuserProjection<'_> {
    /// Projects one point onto the (linearised) safe set.
    pub fn project_point(&self, c: [f64; 2]) -> [f64; 2] {
        let lins: Vec<_> = self
            .scenario
            .constraints
            .iter()
            .map(|con| con.linearise(c, 0.0))
            .collect();
        let mut p = c;
        for _ in 0..self.sweeps {
            let mut moved = false;
            for lin in &lins {
                let r = lin.residual(p);
                if r > 0.0 {
                    let nn = lin.a[0] * lin.a[0] + lin.a[1] * lin.a[1];
                    // Land a hair inside, so the strict checks agree with the projection.
                    let k = (r + 1e-9) / nn;
                    p = [p[0] - k * lin.a[0], p[1] - k * lin.a[1]];
                    moved = true;
                }
            }
            if !moved {
                break;
            }
        }
        p
    }
}

impl Projection for SafeDiffuserProjection<'_> {
    fn project(&self, _level: usize, x: &mut [f32]) {
        let mut raw = [0.0f64; X_DIM];
        self.codec.denormalize(x, &mut raw);
        for t in 1..H {
            let c = [raw[s_idx(t, 2)], raw[s_idx(t, 3)]];
            let p = self.project_point(c);
            raw[s_idx(t, 2)] = p[0];
            raw[s_idx(t, 3)] = p[1];
        }
        self.codec.normalize(&raw, x);
    }
}
