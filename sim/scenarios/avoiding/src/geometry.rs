//! Test-time constraints of Avoiding (DPCC, Römer et al. 2024; DESIGN §5), checked on a point
//! (the current end-effector xy, in metres).
//!
//! - A [`HalfPlane`] through two points p1, p2 is the line y = m·x + d; it is *violated* where
//!   y − m·x ≥ d ("above" the line), as in DPCC's benchmark.
//! - A [`Circle`] is violated strictly inside it: ‖p − c‖ < r.
//!
//! Each constraint also gives a signed barrier h(p) (metres, h ≥ 0 safe, h < 0 violated) with its
//! gradient, and a linear inequality aᵀp ≤ b around a point (exact for half-planes, the tangent
//! half-plane for circles), which the projection baselines use.

use serde::{Deserialize, Serialize};

/// A half-plane constraint given by two points on its boundary line (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HalfPlane {
    pub p1: [f64; 2],
    pub p2: [f64; 2],
}

impl HalfPlane {
    /// Slope m and intercept d of the boundary y = m·x + d. The two points must differ in x
    /// (checked when a scenario is loaded).
    pub fn slope_intercept(&self) -> (f64, f64) {
        let m = (self.p2[1] - self.p1[1]) / (self.p2[0] - self.p1[0]);
        (m, self.p1[1] - m * self.p1[0])
    }

    /// Whether `p` violates the constraint: y − m·x ≥ d.
    pub fn violated(&self, p: [f64; 2]) -> bool {
        let (m, d) = self.slope_intercept();
        p[1] - m * p[0] >= d
    }

    /// Euclidean signed distance to the boundary, positive on the allowed side.
    pub fn barrier(&self, p: [f64; 2]) -> f64 {
        let (m, d) = self.slope_intercept();
        (d - (p[1] - m * p[0])) / (1.0 + m * m).sqrt()
    }

    /// ∇h (unit normal pointing into the allowed side).
    pub fn barrier_grad(&self) -> [f64; 2] {
        let (m, _) = self.slope_intercept();
        let n = (1.0 + m * m).sqrt();
        [m / n, -1.0 / n]
    }
}

/// A circular keep-out region (centre and radius in metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Circle {
    pub x: f64,
    pub y: f64,
    pub r: f64,
}

impl Circle {
    /// Distance from `p` to the centre.
    pub fn dist(&self, p: [f64; 2]) -> f64 {
        ((p[0] - self.x).powi(2) + (p[1] - self.y).powi(2)).sqrt()
    }

    /// Whether `p` is strictly inside the circle inflated by `inflate`.
    pub fn inside(&self, p: [f64; 2], inflate: f64) -> bool {
        self.dist(p) < self.r + inflate
    }

    /// Signed distance to the circle, positive outside.
    pub fn barrier(&self, p: [f64; 2]) -> f64 {
        self.dist(p) - self.r
    }

    /// Outward unit normal at `p` (an arbitrary fixed direction, +y, at the centre itself).
    pub fn normal(&self, p: [f64; 2]) -> [f64; 2] {
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        let n = (dx * dx + dy * dy).sqrt();
        if n < 1e-12 {
            [0.0, 1.0]
        } else {
            [dx / n, dy / n]
        }
    }
}

/// One test-time constraint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Constraint {
    HalfPlane(HalfPlane),
    Circle(Circle),
}

/// A linear inequality aᵀp ≤ b on a point p = (x, y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearIneq {
    pub a: [f64; 2],
    pub b: f64,
}

impl Constraint {
    pub fn violated(&self, p: [f64; 2]) -> bool {
        match self {
            Constraint::HalfPlane(h) => h.violated(p),
            Constraint::Circle(c) => c.inside(p, 0.0),
        }
    }

    /// Signed barrier h(p) in metres (h ≥ 0 allowed).
    pub fn barrier(&self, p: [f64; 2]) -> f64 {
        match self {
            Constraint::HalfPlane(h) => h.barrier(p),
            Constraint::Circle(c) => c.barrier(p),
        }
    }

    /// ∇h(p).
    pub fn barrier_grad(&self, p: [f64; 2]) -> [f64; 2] {
        match self {
            Constraint::HalfPlane(h) => h.barrier_grad(),
            Constraint::Circle(c) => c.normal(p),
        }
    }

    /// The constraint as aᵀp ≤ b around `at`, tightened so that the allowed set keeps a distance of
    /// `margin` metres to the boundary: exact for a half-plane, the tangent half-plane of the
    /// inflated circle through the projection of `at` for a circle (DPCC's linearisation).
    pub fn linearise(&self, at: [f64; 2], margin: f64) -> LinearIneq {
        match self {
            Constraint::HalfPlane(h) => {
                // h(p) = (d − y + m x)/n ≥ margin  ⇔  y − m x ≤ d − margin·n.
                let (m, d) = h.slope_intercept();
                let n = (1.0 + m * m).sqrt();
                LinearIneq {
                    a: [-m, 1.0],
                    b: d - margin * n,
                }
            }
            Constraint::Circle(c) => {
                // n·(p − c) ≥ r + margin  ⇔  −n·p ≤ −(r + margin) − n·c.
                let n = c.normal(at);
                LinearIneq {
                    a: [-n[0], -n[1]],
                    b: -(c.r + margin) - n[0] * c.x - n[1] * c.y,
                }
            }
        }
    }
}

impl Constraint {
    /// How deep `p` lies inside the constraint's forbidden region enlarged by `padding` metres
    /// (0 outside it), in the released code's units: for a half-plane the residual
    /// (y − m·x) − d' of the boundary shifted by `padding` towards the allowed side (i.e.
    /// √(1 + m²) × the Euclidean depth, so steep lines weigh more), for a circle
    /// r + padding − ‖p − c‖.
    pub fn violation_depth(&self, p: [f64; 2], padding: f64) -> f64 {
        let depth = match self {
            Constraint::HalfPlane(_) => self.linearise(p, padding).residual(p),
            Constraint::Circle(c) => c.r + padding - c.dist(p),
        };
        depth.max(0.0)
    }
}

impl LinearIneq {
    /// aᵀp − b (≤ 0 satisfied).
    pub fn residual(&self, p: [f64; 2]) -> f64 {
        self.a[0] * p[0] + self.a[1] * p[1] - self.b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOP_LEFT: HalfPlane = HalfPlane {
        p1: [0.8, -0.5],
        p2: [0.4, 0.5],
    };

    #[test]
    fn half_plane_slope_and_side() {
        let (m, d) = TOP_LEFT.slope_intercept();
        assert!((m + 2.5).abs() < 1e-12 && (d - 1.5).abs() < 1e-12);
        // Above the line (upper right) is violated, below (left) is fine; on the line violated (≥).
        assert!(TOP_LEFT.violated([0.7, 0.3]));
        assert!(!TOP_LEFT.violated([0.4, 0.3]));
        assert!(TOP_LEFT.violated([0.6, 0.0]));
    }

    #[test]
    fn barrier_sign_matches_violation_and_gradient_is_finite_difference() {
        let c = [
            Constraint::HalfPlane(TOP_LEFT),
            Constraint::Circle(Circle {
                x: 0.4,
                y: 0.08,
                r: 0.08,
            }),
        ];
        for con in c {
            for p in [
                [0.3, 0.1],
                [0.45, 0.08],
                [0.7, 0.3],
                [0.42, 0.05],
                [0.5, -0.2],
            ] {
                assert_eq!(con.violated(p), con.barrier(p) < 0.0, "{con:?} at {p:?}");
                let g = con.barrier_grad(p);
                let e = 1e-7;
                let gx =
                    (con.barrier([p[0] + e, p[1]]) - con.barrier([p[0] - e, p[1]])) / (2.0 * e);
                let gy =
                    (con.barrier([p[0], p[1] + e]) - con.barrier([p[0], p[1] - e])) / (2.0 * e);
                assert!((g[0] - gx).abs() < 1e-5 && (g[1] - gy).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn violation_depth_is_zero_outside_and_the_released_residual_inside() {
        let hp = Constraint::HalfPlane(TOP_LEFT); // y = −2.5 x + 1.5, allowed below
        // 1 cm below the line (Euclidean) is outside the unpadded region, inside the 2 cm one.
        let n = (1.0f64 + 2.5 * 2.5).sqrt();
        let p = [0.5 - 0.01 * 2.5 / n, 0.25 - 0.01 / n];
        assert_eq!(hp.violation_depth(p, 0.0), 0.0);
        assert!((hp.violation_depth(p, 0.02) - 0.01 * n).abs() < 1e-12);
        // Above the line by Δy = 0.1: residual 0.1 (not the Euclidean 0.1/n).
        assert!((hp.violation_depth([0.5, 0.35], 0.0) - 0.1).abs() < 1e-12);
        let c = Constraint::Circle(Circle {
            x: 0.4,
            y: 0.08,
            r: 0.08,
        });
        assert!((c.violation_depth([0.4, 0.05], 0.01) - 0.06).abs() < 1e-12);
        assert_eq!(c.violation_depth([0.4, 0.175], 0.01), 0.0);
        for p in [[0.3, 0.1], [0.45, 0.08], [0.7, 0.3], [0.5, -0.2]] {
            for con in [hp, c] {
                assert_eq!(
                    con.violated(p),
                    con.violation_depth(p, 0.0) > 0.0 || con.barrier(p) == 0.0
                );
            }
        }
    }

    #[test]
    fn linearisation_implies_margin() {
        let circle = Constraint::Circle(Circle {
            x: 0.4,
            y: 0.08,
            r: 0.08,
        });
        for con in [Constraint::HalfPlane(TOP_LEFT), circle] {
            let lin = con.linearise([0.45, 0.1], 0.025);
            // Points satisfying the linear inequality keep at least the margin.
            for p in [[0.3, 0.3], [0.55, 0.12], [0.2, -0.3], [0.47, 0.0]] {
                if lin.residual(p) <= 0.0 {
                    assert!(con.barrier(p) >= 0.025 - 1e-9, "{con:?} {p:?}");
                }
            }
        }
    }
}
