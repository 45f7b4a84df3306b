//! Planar geometry of the Donut scenarios: discs, boxes and segments.

use serde::{Deserialize, Serialize};

/// A disc obstacle (centre, radius), normalised units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disc {
    pub center: [f64; 2],
    pub radius: f64,
}

impl Disc {
    pub fn contains(&self, p: [f64; 2]) -> bool {
        dist(p, self.center) <= self.radius
    }

    /// Whether the segment a–b touches the disc (closest point of the segment within the radius).
    pub fn hits_segment(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        segment_point_distance(a, b, self.center) <= self.radius
    }
}

/// An axis-aligned box [lo, hi].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aabb {
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl Aabb {
    pub fn contains(&self, p: [f64; 2]) -> bool {
        (0..2).all(|d| p[d] >= self.lo[d] && p[d] <= self.hi[d])
    }

    /// Euclidean projection onto the box.
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        [
            p[0].clamp(self.lo[0], self.hi[0]),
            p[1].clamp(self.lo[1], self.hi[1]),
        ]
    }
}

/// A union of boxes: feasible if inside any of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct BoxUnion(pub Vec<Aabb>);

impl BoxUnion {
    pub fn contains(&self, p: [f64; 2]) -> bool {
        self.0.iter().any(|b| b.contains(p))
    }

    /// Euclidean projection onto the union: the nearest of the per-box projections.
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        self.0
            .iter()
            .map(|b| b.project(p))
            .min_by(|a, b| dist(*a, p).total_cmp(&dist(*b, p)))
            .unwrap_or(p)
    }
}

pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Distance from point p to the segment a–b.
pub fn segment_point_distance(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist([a[0] + t * ab[0], a[1] + t * ab[1]], p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_distance_closed_forms() {
        assert!((segment_point_distance([0.0, 0.0], [2.0, 0.0], [1.0, 1.0]) - 1.0).abs() < 1e-12);
        // Beyond the end point the distance is to the end point.
        assert!((segment_point_distance([0.0, 0.0], [2.0, 0.0], [3.0, 0.0]) - 1.0).abs() < 1e-12);
        let d = Disc {
            center: [1.0, 0.5],
            radius: 0.4,
        };
        assert!(!d.hits_segment([0.0, 0.0], [2.0, 0.0]));
        assert!(d.hits_segment([0.0, 0.2], [2.0, 0.2]));
    }

    #[test]
    fn union_projection_picks_the_nearest_box() {
        let u = BoxUnion(vec![
            Aabb {
                lo: [0.3, 0.3],
                hi: [1.0, 1.0],
            },
            Aabb {
                lo: [-0.15, -0.15],
                hi: [0.15, 0.15],
            },
        ]);
        assert_eq!(u.project([-0.6, 0.0]), [-0.15, 0.0]);
        assert_eq!(u.project([0.6, 0.2]), [0.6, 0.3]);
        assert!(u.contains([0.0, 0.0]) && !u.contains([0.2, 0.2]));
    }

    #[test]
    fn box_projection_is_idempotent_and_inside() {
        let b = Aabb {
            lo: [0.3, 0.3],
            hi: [1.0, 1.0],
        };
        let p = b.project([-0.6, 0.5]);
        assert_eq!(p, [0.3, 0.5]);
        assert!(b.contains(p));
        assert_eq!(b.project(p), p);
    }
}
