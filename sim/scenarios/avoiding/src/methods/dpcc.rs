//! DPCC (Römer et al. 2024, "Diffusion Predictive Control with Constraints"): after a denoising
//! step, the sample is projected onto the constraint set of the plan under a linear dynamics model,
//! with the state constraints tightened by 0.025 m, at the less noisy half of the steps (t ≤ K/2).
//!
//! The projection is the QP (solved with clarabel)
//!
//!   min_z Σ_i w_i (z_i − ẑ_i)²  (w_i = scale_i², the squared distance in normalised units)
//!   s.t.  s_0 = the current state;  s_{t+1} = s_t + [a_t; a_t] (t < H−1): DPCC's own model, a
//!         pure integrator of the action for the desired *and* the current position;
//!         |a_x| ≤ 0.012, 0 ≤ a_y ≤ 0.012;
//!         c_t ∈ tightened constraint set for t ≥ 1, each constraint linearised at ĉ_t
//!         (exact for half-planes, the tangent half-plane of the inflated circle for circles),
//!
//! with ẑ the denormalised sample (noisy for t > 0, as in DPCC; see [`DpccProjection::project_raw`]
//! for the linearisation points). DPCC's model is deliberately not the plant: the simulator's
//! current position lags the desired one (`env::LAG`), the model assumes it follows at once — the
//! model error that DPCC's 0.025 m tightening is meant to absorb on the real robot, kept here as
//! the released code runs it. A QP that fails (e.g. the tightened set is empty from the current state)
//! leaves the sample unchanged and is counted.

use std::sync::atomic::{AtomicUsize, Ordering};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
    ZeroConeT,
};
use jm2d_shared::baselines::Projection;

use crate::env::{MAX_DX, MAX_DY, State};
use crate::plan::{H, PlanCodec, X_DIM, a_idx, current_xy, s_idx};
use crate::scenario::Scenario;

/// The DPCC projection of one plan row, bound to an episode state.
#[derive(Debug)]
pub struct DpccProjection<'a> {
    pub scenario: &'a Scenario,
    pub codec: &'a PlanCodec,
    /// The current (raw) state s_0.
    pub state: State,
    /// Constraint tightening (m), DPCC's 0.025.
    pub tighten: f64,
    /// Project only at levels ≤ this (K/2).
    pub max_level: usize,
    /// QPs that did not solve (sample left as it was).
    pub failures: AtomicUsize,
    /// QPs solved.
    pub solved: AtomicUsize,
}

impl<'a> DpccProjection<'a> {
    pub fn new(
        scenario: &'a Scenario,
        codec: &'a PlanCodec,
        state: State,
        tighten: f64,
        steps: usize,
    ) -> Self {
        Self {
            scenario,
            codec,
            state,
            tighten,
            max_level: steps / 2,
            failures: AtomicUsize::new(0),
            solved: AtomicUsize::new(0),
        }
    }

    /// Projects a raw plan `z_hat` (48 values); None when the QP fails. Circles are linearised at
    /// the sample's own positions first; a noisy position on the far side of a circle gives a
    /// tangent half-plane the robot cannot reach within H steps (an infeasible QP), so on failure
    /// the circles are linearised once more at the current position c_0 (the robot-facing
    /// tangent), which is feasible whenever the robot is outside the tightened circles.
    pub fn project_raw(&self, z_hat: &[f64]) -> Option<Vec<f64>> {
        self.solve(z_hat, false).or_else(|| self.solve(z_hat, true))
    }

    fn solve(&self, z_hat: &[f64], at_current: bool) -> Option<Vec<f64>> {
        let n = X_DIM;
        let w: Vec<f64> = (0..n).map(|d| self.codec.scale(d).powi(2)).collect();
        // ½ zᵀ P z + qᵀ z with P = 2W, q = −2Wẑ.
        let p_rows: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| if i == j { 2.0 * w[i] } else { 0.0 })
                    .collect()
            })
            .collect();
        let q: Vec<f64> = (0..n).map(|i| -2.0 * w[i] * z_hat[i]).collect();
        let mut a_rows: Vec<Vec<f64>> = Vec::new();
        let mut b = Vec::new();
        let mut row = |entries: &[(usize, f64)], rhs: f64| {
            let mut r = vec![0.0; n];
            for (i, v) in entries {
                r[*i] += v;
            }
            a_rows.push(r);
            b.push(rhs);
        };
        // Equalities: s_0 fixed, then the dynamics.
        for c in 0..4 {
            row(&[(s_idx(0, c), 1.0)], self.state[c]);
        }
        for t in 0..H - 1 {
            for c in 0..2 {
                // desired' = desired + a
                row(
                    &[
                        (s_idx(t + 1, c), 1.0),
                        (s_idx(t, c), -1.0),
                        (a_idx(t, c), -1.0),
                    ],
                    0.0,
                );
                // current' = current + a (the integrator model, not the lagged plant)
                row(
                    &[
                        (s_idx(t + 1, 2 + c), 1.0),
                        (s_idx(t, 2 + c), -1.0),
                        (a_idx(t, c), -1.0),
                    ],
                    0.0,
                );
            }
        }
        // s_0 (4 rows) and the dynamics (4 rows per transition).
        let n_eq = 4 + 4 * (H - 1);
        // Inequalities A z ≤ b: action bounds, then the tightened state constraints.
        for t in 0..H {
            row(&[(a_idx(t, 0), 1.0)], MAX_DX);
            row(&[(a_idx(t, 0), -1.0)], MAX_DX);
            row(&[(a_idx(t, 1), 1.0)], MAX_DY);
            row(&[(a_idx(t, 1), -1.0)], 0.0);
        }
        for t in 1..H {
            let at = if at_current {
                [self.state[2], self.state[3]]
            } else {
                current_xy(z_hat, t)
            };
            for con in &self.scenario.constraints {
                let lin = con.linearise(at, self.tighten);
                row(&[(s_idx(t, 2), lin.a[0]), (s_idx(t, 3), lin.a[1])], lin.b);
            }
        }
        let n_ineq = b.len() - n_eq;
        let p = CscMatrix::from(&p_rows);
        let a = CscMatrix::from(&a_rows);
        let cones: [SupportedConeT<f64>; 2] = [ZeroConeT(n_eq), NonnegativeConeT(n_ineq)];
        let settings = DefaultSettings {
            verbose: false,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).ok()?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Some(solver.solution.x.clone()),
            other => {
                tracing::debug!(status = ?other, "DPCC projection QP did not solve");
                None
            }
        }
    }
}

impl Projection for DpccProjection<'_> {
    fn project(&self, level: usize, x: &mut [f32]) {
        if level > self.max_level {
            return;
        }
        let mut raw = [0.0f64; X_DIM];
        self.codec.denormalize(x, &mut raw);
        match self.project_raw(&raw) {
            Some(z) => {
                self.codec.normalize(&z, x);
                self.solved.fetch_add(1, Ordering::Relaxed);
            }
            None => {
                self.failures.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}
