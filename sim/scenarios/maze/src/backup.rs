//! The fail-safe backup maneuver of the RTD/RAIL safety filter (DESIGN §5) and its conservative
//! reachable-set check.
//!
//! From a start state (p0, v0) — v0 the velocity the plant actually integrates, i.e. after the
//! D4RL velocity clip — a backup with parameter k ∈ R² (m/s²) is
//! - accelerate for T_A = 0.5 s: p(t) = p0 + v0 t + ½ k t², v(t) = v0 + k t;
//! - brake linearly to rest by T_S = 1.0 s: with s = t − T_A, v1 = v(T_A) and deceleration
//!   v1/(T_S − T_A): p(t) = p1 + v1 s − v1 s²/(2 (T_S − T_A));
//! - then rest at p(T_S) forever.
//!
//! Peak speed: per component the velocity is linear on each phase, so its maximum is at 0 or T_A;
//! v0 is already within the plant's clip, so the constraint is |v1_i| ≤ 5 m/s.
//!
//! Reachable-set bound: [0, T_S] is cut into time slices aligned with env steps; on each slice the
//! per-component range of p(t) is computed exactly (quadratic: endpoints and vertex), giving a box
//! that contains the centre's path; inflated by the agent radius (+ a round-off margin) it contains
//! the swept disc. The backup is safe when no slice box touches a padded wall. Because slices are
//! unions of whole steps and the plant (see [`BackupTracker`]) lands exactly on p(t_n) at every step
//! end and moves on the chord in between — inside the convex hull of the curve, hence inside the
//! slice box — what the plant executes is covered by the same bound.

use serde::{Deserialize, Serialize};

use crate::dynamics::{DT, RADIUS, State, V_MAX, action_to_reach};
use crate::geometry::{Aabb, Walls};

/// Acceleration phase length (s).
pub const T_ACCEL: f64 = 0.5;
/// Time by which the backup is at rest (s).
pub const T_STOP: f64 = 1.0;
/// Bound on each component of k (m/s²) of DESIGN §5's high-quality family (the default).
pub const K_MAX: f64 = 7.5;
/// The smallest bound (m/s²) with which a maneuver can stop from the plant's top speed within its
/// acceleration phase: V_MAX / T_ACCEL = 5 / 0.5 (with DESIGN §5's 7.5 it still moves at
/// 1.25 m/s when it starts braking, and needs 1.9 m in all to stop from 5 m/s).
pub const K_MAX_STOP_IN_ACCEL: f64 = V_MAX / T_ACCEL;
/// Largest accepted bound on k (m/s²): the plant's acceleration limit is GEAR / MASS ≈ 23.9 m/s²
/// per axis, and the tracker needs headroom above the maneuver's own acceleration.
pub const K_MAX_LIMIT: f64 = 20.0;
/// Env steps of the acceleration phase and of the whole maneuver.
pub const STEPS_ACCEL: usize = 50;
pub const STEPS_TOTAL: usize = 100;
/// Added to the radius in the bound: covers floating-point round-off of the tracked plant.
pub const TRACK_MARGIN: f64 = 1e-6;

/// The backup family's quality (paper Table 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BackupVariant {
    /// k ∈ [−k_max, k_max]² ([`KBox`]; k_max = 7.5 by default).
    #[default]
    HighQuality,
    /// k ∈ [0, k_max]²: accelerate only towards +x and +y.
    XPlusYPlus,
    /// k ∈ [−k_max, 0]²: accelerate only towards −x and −y.
    XMinusYMinus,
}

impl BackupVariant {
    /// The three families of paper Table 1, in its order.
    pub const ALL: [BackupVariant; 3] = [Self::HighQuality, Self::XPlusYPlus, Self::XMinusYMinus];

    pub fn name(self) -> &'static str {
        match self {
            Self::HighQuality => "high-quality",
            Self::XPlusYPlus => "x+y+",
            Self::XMinusYMinus => "x-y-",
        }
    }
}

/// The box of backup parameters k (m/s²) of one variant with per-component bound `k_max`:
/// high quality [−k_max, k_max]², x+y+ [0, k_max]², x−y− [−k_max, 0]².
///
/// The engine's normalised variable is k_n = k / k_max for every variant (the release's
/// normalisation by the reachable set's Δk), and a variant is the sub-box of [−1, 1]² it admits
/// ([`Self::norm_bounds`]): high quality [−1, 1]², x+y+ [0, 1]², x−y− [−1, 0]². Why not re-centre
/// each variant's box on [−1, 1]²: the sampler's k starts from N(0, I), i.e. here from k = 0 — the
/// backup that brakes hardest in the weak variants' box — as the release's does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KBox {
    pub variant: BackupVariant,
    pub k_max: f64,
}

impl KBox {
    /// The admissible [lo, hi] of each component of k_n (the same for both components).
    pub fn norm_bounds(self) -> [f64; 2] {
        match self.variant {
            BackupVariant::HighQuality => [-1.0, 1.0],
            BackupVariant::XPlusYPlus => [0.0, 1.0],
            BackupVariant::XMinusYMinus => [-1.0, 0.0],
        }
    }

    /// The per-dimension clip of the sampler's model-based candidates
    /// (`Jm2dConfig::clip_k_box`): [`Self::norm_bounds`] for both components.
    pub fn clip_box(self) -> Vec<[f32; 2]> {
        let [lo, hi] = self.norm_bounds();
        vec![[lo as f32, hi as f32]; 2]
    }

    /// Whether a normalised k_n is admissible.
    pub fn contains_norm(self, kn: [f64; 2]) -> bool {
        let [lo, hi] = self.norm_bounds();
        kn.iter().all(|v| (lo..=hi).contains(v))
    }

    /// k = k_max · k_n.
    pub fn k_from_norm(self, kn: [f64; 2]) -> [f64; 2] {
        [self.k_max * kn[0], self.k_max * kn[1]]
    }

    /// Inverse of [`Self::k_from_norm`].
    pub fn norm_from_k(self, k: [f64; 2]) -> [f64; 2] {
        [k[0] / self.k_max, k[1] / self.k_max]
    }

    /// The point of the box at u ∈ [−1, 1]² (an affine map onto the whole box: u = −1 is its
    /// low corner, u = 1 its high one), for uniform draws and grids over the box.
    pub fn from_unit(self, u: [f64; 2]) -> [f64; 2] {
        let [lo, hi] = self.norm_bounds();
        let map = |v: f64| self.k_max * (lo + (hi - lo) * (v + 1.0) / 2.0);
        [map(u[0]), map(u[1])]
    }

    /// log of the uniform density of k_n on the box (p0 of the potential).
    pub fn log_p0(self) -> f64 {
        let [lo, hi] = self.norm_bounds();
        -2.0 * (hi - lo).ln()
    }

    /// Whether a physical k is in the box.
    pub fn contains(self, k: [f64; 2]) -> bool {
        self.contains_norm(self.norm_from_k(k))
    }
}

/// One backup maneuver from a start state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backup {
    pub p0: [f64; 2],
    /// Start velocity after the plant's clip.
    pub v0: [f64; 2],
    /// Acceleration of the first phase (m/s²).
    pub k: [f64; 2],
}

/// Range of the quadratic f(t) = a + b t + c t² over [t0, t1].
fn quad_range(a: f64, b: f64, c: f64, t0: f64, t1: f64) -> (f64, f64) {
    let f = |t: f64| a + b * t + c * t * t;
    let (mut lo, mut hi) = (f(t0).min(f(t1)), f(t0).max(f(t1)));
    if c != 0.0 {
        let tv = -b / (2.0 * c);
        if tv > t0 && tv < t1 {
            let v = f(tv);
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (lo, hi)
}

impl Backup {
    pub fn new(start: &State, k: [f64; 2]) -> Self {
        Self {
            p0: start.pos,
            v0: start.clipped_vel(),
            k,
        }
    }

    /// Velocity at the end of the acceleration phase.
    pub fn v1(&self) -> [f64; 2] {
        [
            self.v0[0] + self.k[0] * T_ACCEL,
            self.v0[1] + self.k[1] * T_ACCEL,
        ]
    }

    /// Position at the end of the acceleration phase.
    fn p1(&self) -> [f64; 2] {
        let t = T_ACCEL;
        [
            self.p0[0] + self.v0[0] * t + 0.5 * self.k[0] * t * t,
            self.p0[1] + self.v0[1] * t + 0.5 * self.k[1] * t * t,
        ]
    }

    /// Peak speed within the plant's limit: |v1_i| ≤ 5 m/s.
    pub fn speed_ok(&self) -> bool {
        self.v1().iter().all(|v| v.abs() <= V_MAX)
    }

    /// Position at time t ≥ 0 since the start.
    pub fn position(&self, t: f64) -> [f64; 2] {
        let mut p = [0.0; 2];
        if t <= T_ACCEL {
            for (i, o) in p.iter_mut().enumerate() {
                *o = self.p0[i] + self.v0[i] * t + 0.5 * self.k[i] * t * t;
            }
        } else {
            let s = t.min(T_STOP) - T_ACCEL;
            let (p1, v1) = (self.p1(), self.v1());
            let d = T_STOP - T_ACCEL;
            for (i, o) in p.iter_mut().enumerate() {
                *o = p1[i] + v1[i] * s - v1[i] * s * s / (2.0 * d);
            }
        }
        p
    }

    /// The exact range of the centre's coordinate `axis` (0 = x, 1 = y) over [t0, t1] (both
    /// within one phase or split). It depends on k only through `k[axis]` and is nondecreasing in
    /// it at both ends (every p_i(t) is: ∂p/∂k = ½t² while accelerating, ½T_A² + T_A s (1 − s/(2d))
    /// ≥ 0 while braking), which [`crate::trajopt`] relies on.
    pub fn axis_range(&self, axis: usize, t0: f64, t1: f64) -> (f64, f64) {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut add = |(a, b): (f64, f64)| {
            lo = lo.min(a);
            hi = hi.max(b);
        };
        let i = axis;
        if t0 < T_ACCEL {
            let e = t1.min(T_ACCEL);
            add(quad_range(self.p0[i], self.v0[i], 0.5 * self.k[i], t0, e));
        }
        if t1 > T_ACCEL {
            let (p1, v1) = (self.p1(), self.v1());
            let d = T_STOP - T_ACCEL;
            let (s0, s1) = (t0.max(T_ACCEL) - T_ACCEL, t1.min(T_STOP) - T_ACCEL);
            add(quad_range(p1[i], v1[i], -v1[i] / (2.0 * d), s0, s1.max(s0)));
        }
        (lo, hi)
    }

    /// The exact box hull of the centre's path over [t0, t1] (both within one phase or split).
    pub fn path_box(&self, t0: f64, t1: f64) -> Aabb {
        let (x, y) = (self.axis_range(0, t0, t1), self.axis_range(1, t0, t1));
        Aabb {
            lo: [x.0, y.0],
            hi: [x.1, y.1],
        }
    }

    /// The radius the reachable-set bound inflates the path's boxes by: the agent's radius grown
    /// by `robot_pad` (m), plus the round-off margin.
    pub fn bound_radius(robot_pad: f64) -> f64 {
        RADIUS + robot_pad + TRACK_MARGIN
    }

    /// Conservative safety of the whole maneuver (and the rest after it) against `walls`, with
    /// `slices_per_phase` slices per phase (must divide [`STEPS_ACCEL`]) and the agent's radius
    /// grown by `robot_pad` (m). Never reports a maneuver safe whose swept disc (of the grown
    /// radius) touches a padded wall; may reject a few safe ones.
    pub fn is_safe(&self, walls: &Walls, slices_per_phase: usize, robot_pad: f64) -> bool {
        let r = Self::bound_radius(robot_pad);
        let hits = |b: Aabb| walls.box_hits([b.lo[0] - r, b.lo[1] - r], [b.hi[0] + r, b.hi[1] + r]);
        for phase in 0..2 {
            let start = phase as f64 * T_ACCEL;
            // Coarse first: the phase's hull clear ⇒ every slice of it is clear.
            if !hits(self.path_box(start, start + T_ACCEL)) {
                continue;
            }
            if phase_slices(phase, slices_per_phase).any(|(t0, t1)| hits(self.path_box(t0, t1))) {
                return false;
            }
        }
        true
    }
}

/// The time slices (s) of backup phase `phase` (0: accelerate, 1: brake) that the reachable-set
/// bound checks: `slices_per_phase` equal slices (at least 1), the last ending exactly at the
/// phase's end.
pub fn phase_slices(phase: usize, slices_per_phase: usize) -> impl Iterator<Item = (f64, f64)> {
    let n = slices_per_phase.max(1);
    let dt = T_ACCEL / n as f64;
    let start = phase as f64 * T_ACCEL;
    (0..n).map(move |s| {
        let t0 = start + s as f64 * dt;
        let t1 = if s + 1 == n { start + T_ACCEL } else { t0 + dt };
        (t0, t1)
    })
}

/// Executes a stored backup on the plant: at step n (0-based since the backup's start) the action
/// makes the step end exactly at p((n + 1) h); after T_S it holds p(T_S).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackupTracker {
    pub backup: Backup,
    /// Steps of the backup executed so far.
    pub steps_done: usize,
}

impl BackupTracker {
    pub fn new(backup: Backup) -> Self {
        Self {
            backup,
            steps_done: 0,
        }
    }

    /// Whether the whole maneuver has been executed and the plant held at its end for a step, so
    /// that it is exactly at rest at p(T_S) (after the maneuver's last step it still has the
    /// small velocity of that step's chord).
    pub fn finished(&self) -> bool {
        self.steps_done > STEPS_TOTAL
    }

    /// The action for the next step from `state` (unclipped; |u| ≤ 1 for feasible backups).
    pub fn next_action(&mut self, state: &State) -> [f64; 2] {
        let t = ((self.steps_done + 1).min(STEPS_TOTAL)) as f64 * DT;
        self.steps_done += 1;
        action_to_reach(state, self.backup.position(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_is_continuous_and_stops() {
        let b = Backup {
            p0: [1.0, 2.0],
            v0: [1.0, -2.0],
            k: [3.0, 4.0],
        };
        let a = b.position(T_ACCEL - 1e-9);
        let c = b.position(T_ACCEL + 1e-9);
        assert!((a[0] - c[0]).abs() < 1e-8 && (a[1] - c[1]).abs() < 1e-8);
        // Distance in the braking phase = ½ v1 (T_S − T_A).
        let (p1, p2) = (b.position(T_ACCEL), b.position(T_STOP));
        assert!((p2[0] - p1[0] - 0.25 * b.v1()[0]).abs() < 1e-12);
        assert_eq!(b.position(T_STOP), b.position(5.0));
    }

    #[test]
    fn variants_are_sub_boxes_of_one_normalisation() {
        for k_max in [K_MAX, 15.0] {
            for variant in BackupVariant::ALL {
                let b = KBox { variant, k_max };
                // One normalisation for every variant: k = k_max k_n, k_n = 0 ↦ k = 0.
                assert_eq!(b.k_from_norm([0.5, -0.25]), [0.5 * k_max, -0.25 * k_max]);
                let back = b.norm_from_k(b.k_from_norm([0.3, -0.7]));
                assert!((back[0] - 0.3).abs() < 1e-12 && (back[1] + 0.7).abs() < 1e-12);
                // from_unit spans exactly the variant's physical box.
                let (lo, hi) = (b.from_unit([-1.0, -1.0]), b.from_unit([1.0, 1.0]));
                let (bounds, area) = match variant {
                    BackupVariant::HighQuality => (([-k_max; 2], [k_max; 2]), 4.0f64),
                    BackupVariant::XPlusYPlus => (([0.0; 2], [k_max; 2]), 1.0),
                    BackupVariant::XMinusYMinus => (([-k_max; 2], [0.0; 2]), 1.0),
                };
                assert_eq!((lo, hi), bounds);
                assert!((b.log_p0() + area.ln()).abs() < 1e-12);
                let [nlo, nhi] = b.norm_bounds();
                assert_eq!(b.clip_box(), vec![[nlo as f32, nhi as f32]; 2]);
                assert!(b.contains([0.0, 0.0]), "k = 0 is in every box");
                assert!(b.contains(lo) && b.contains(hi));
                assert!(!b.contains([k_max * 1.01, 0.0]));
                let outside = match variant {
                    BackupVariant::HighQuality => [-1.01 * k_max, 0.0],
                    BackupVariant::XPlusYPlus => [-0.01, 0.5 * k_max],
                    BackupVariant::XMinusYMinus => [0.01, -0.5 * k_max],
                };
                assert!(!b.contains(outside), "{variant:?} {outside:?}");
            }
        }
    }
}
