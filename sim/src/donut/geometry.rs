//! Planar geometry of the Donut scenarios: discs, boxes, super-ellipses and segments, and the
//! feasible sets of the constrained task built from them.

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
    #[serde(with = "xy_lo")]
    pub lo: [f64; 2],
    #[serde(with = "xy_hi")]
    pub hi: [f64; 2],
}

/// A point of the plane as a list of exactly two coordinates: serde's `[f64; 2]` takes the first
/// two of a longer TOML list and ignores the rest, so a 3-D box would be accepted silently.
/// (De)serialised as a length-prefixed sequence, the same in TOML and in the binary context.
macro_rules! xy_field {
    ($module:ident, $field:literal) => {
        mod $module {
            use serde::{Deserialize, Deserializer, Serializer};

            pub fn serialize<S: Serializer>(p: &[f64; 2], s: S) -> Result<S::Ok, S::Error> {
                s.collect_seq(p.iter())
            }

            pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
                let v = Vec::<f64>::deserialize(d)?;
                match v[..] {
                    [x, y] => Ok([x, y]),
                    _ => Err(serde::de::Error::custom(format!(
                        "`{}` of a box needs exactly 2 coordinates (x, y), got {}",
                        $field,
                        v.len()
                    ))),
                }
            }
        }
    };
}
xy_field!(xy_lo, "lo");
xy_field!(xy_hi, "hi");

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

/// The super-ellipse {|(x − c₀)/a|^p + |(y − c₁)/b|^p < 1} (p = 4: a rectangle with rounded
/// corners; the released constrained task's "great wall" is c = (−0.2, 0), (a, b) = (1, 5), p = 4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuperEllipse {
    pub center: [f64; 2],
    /// Semi-axes (a, b).
    pub semi_axes: [f64; 2],
    /// Exponent p ≥ 1.
    pub exponent: f64,
}

/// Boundary samples per graph in [`SuperEllipse::nearest_boundary`] before the local refinement.
const BOUNDARY_SAMPLES: usize = 1024;

impl SuperEllipse {
    /// |(x − c₀)/a|^p + |(y − c₁)/b|^p: < 1 inside, 1 on the boundary.
    pub fn level(&self, p: [f64; 2]) -> f64 {
        let u = ((p[0] - self.center[0]) / self.semi_axes[0]).abs();
        let v = ((p[1] - self.center[1]) / self.semi_axes[1]).abs();
        u.powf(self.exponent) + v.powf(self.exponent)
    }

    pub fn contains(&self, p: [f64; 2]) -> bool {
        self.level(p) < 1.0
    }

    /// The boundary as four graphs over t ∈ [−1, 1]: `side` 0/1 is x = c₀ ± a(1 − |t|^p)^(1/p),
    /// y = c₁ + b t; `side` 2/3 is y = c₁ ± b(1 − |t|^p)^(1/p), x = c₀ + a t.
    fn boundary_point(&self, side: usize, t: f64) -> [f64; 2] {
        let w = (1.0 - t.abs().powf(self.exponent))
            .max(0.0)
            .powf(1.0 / self.exponent);
        let sign = if side.is_multiple_of(2) { 1.0 } else { -1.0 };
        let [a, b] = self.semi_axes;
        let [cx, cy] = self.center;
        if side < 2 {
            [cx + sign * a * w, cy + b * t]
        } else {
            [cx + a * t, cy + sign * b * w]
        }
    }

    /// The nearest point of the boundary to `p`: the best of a dense sampling of the four graphs,
    /// refined by golden-section search on the graph parameter within one sample spacing (the
    /// distance is unimodal there). Accurate to ~1e-9 for the scenario's shapes.
    pub fn nearest_boundary(&self, p: [f64; 2]) -> [f64; 2] {
        let h = 2.0 / BOUNDARY_SAMPLES as f64;
        let mut best = (f64::INFINITY, 0usize, 0.0f64);
        for side in 0..4 {
            for q in 0..=BOUNDARY_SAMPLES {
                let t = -1.0 + q as f64 * h;
                let d = dist(self.boundary_point(side, t), p);
                if d < best.0 {
                    best = (d, side, t);
                }
            }
        }
        let (_, side, t0) = best;
        let f = |t: f64| dist(self.boundary_point(side, t), p);
        let (mut lo, mut hi) = ((t0 - h).max(-1.0), (t0 + h).min(1.0));
        let g = (5f64.sqrt() - 1.0) / 2.0;
        for _ in 0..60 {
            let (m1, m2) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if f(m1) < f(m2) {
                hi = m2;
            } else {
                lo = m1;
            }
        }
        self.boundary_point(side, 0.5 * (lo + hi))
    }

    /// Outward unit normal at boundary point `q` (the gradient of `level`).
    fn outward_normal(&self, q: [f64; 2]) -> [f64; 2] {
        let p = self.exponent;
        let g = |d: usize| {
            let u = (q[d] - self.center[d]) / self.semi_axes[d];
            p * u.signum() * u.abs().powf(p - 1.0) / self.semi_axes[d]
        };
        let (gx, gy) = (g(0), g(1));
        let n = gx.hypot(gy).max(f64::MIN_POSITIVE);
        [gx / n, gy / n]
    }
}

/// The feasible set of the constrained task (unseen by the planner). Externally tagged (TOML
/// `[feasible.outside_superellipse]` or `[[feasible.boxes]]`) because it also travels in the
/// service's binary context encoding, which cannot decode internally tagged enums.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeasibleSet {
    /// Inside any of the boxes.
    Boxes(Vec<Aabb>),
    /// Outside the super-ellipse obstacle (the released task: level ≥ 1 is valid).
    OutsideSuperellipse(SuperEllipse),
}

impl FeasibleSet {
    pub fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            FeasibleSet::Boxes(boxes) => boxes.iter().any(|b| b.contains(p)),
            FeasibleSet::OutsideSuperellipse(obstacle) => !obstacle.contains(p),
        }
    }

    /// Euclidean projection onto the set (the nearest feasible point; a feasible p is kept).
    pub fn project(&self, p: [f64; 2]) -> [f64; 2] {
        match self {
            FeasibleSet::Boxes(boxes) => BoxUnion(boxes.clone()).project(p),
            FeasibleSet::OutsideSuperellipse(obstacle) => {
                if obstacle.contains(p) {
                    obstacle.nearest_boundary(p)
                } else {
                    p
                }
            }
        }
    }

    /// [`Self::project`] rounded to f32 so that the f32 point is itself feasible: the nearest f32
    /// to a boundary point may lie just outside the set (for boxes, one ulp inwards; for the
    /// super-ellipse, pushed out along the normal by 2^m·10⁻⁷ until the rounded point is valid).
    pub fn project_f32(&self, p: [f64; 2]) -> [f32; 2] {
        let q = self.project(p);
        let round = |q: [f64; 2]| [q[0] as f32, q[1] as f32];
        let widen = |v: [f32; 2]| [v[0] as f64, v[1] as f64];
        let v = round(q);
        if self.contains(widen(v)) {
            return v;
        }
        match self {
            FeasibleSet::Boxes(_) => {
                // Try the 1-ulp neighbours of the rounded point, nearest first.
                let mut cands = Vec::with_capacity(9);
                for dx in [v[0], v[0].next_up(), v[0].next_down()] {
                    for dy in [v[1], v[1].next_up(), v[1].next_down()] {
                        cands.push([dx, dy]);
                    }
                }
                cands
                    .into_iter()
                    .filter(|c| self.contains(widen(*c)))
                    .min_by(|a, b| dist(widen(*a), q).total_cmp(&dist(widen(*b), q)))
                    .unwrap_or(v)
            }
            FeasibleSet::OutsideSuperellipse(obstacle) => {
                let n = obstacle.outward_normal(q);
                for m in 0..40 {
                    let d = 1e-7 * 2f64.powi(m);
                    let c = round([q[0] + d * n[0], q[1] + d * n[1]]);
                    if self.contains(widen(c)) {
                        return c;
                    }
                }
                v
            }
        }
    }

    /// The problem with the set's parameters, if any (field and reason).
    pub fn check(&self) -> Option<(&'static str, String)> {
        match self {
            FeasibleSet::Boxes(boxes) => {
                if boxes.is_empty() {
                    return Some(("feasible.boxes", "needs at least one box".into()));
                }
                boxes
                    .iter()
                    .find(|f| {
                        !(0..2).all(|d| {
                            f.lo[d].is_finite() && f.hi[d].is_finite() && f.lo[d] < f.hi[d]
                        })
                    })
                    .map(|f| {
                        (
                            "feasible.boxes",
                            format!("needs finite lo < hi, got lo {:?} hi {:?}", f.lo, f.hi),
                        )
                    })
            }
            FeasibleSet::OutsideSuperellipse(o) => {
                let ok = o.center.iter().all(|c| c.is_finite())
                    && o.semi_axes.iter().all(|a| a.is_finite() && *a > 0.0)
                    && o.exponent.is_finite()
                    && (1.0..=64.0).contains(&o.exponent);
                (!ok).then(|| {
                    (
                        "feasible.outside_superellipse",
                        format!(
                            "needs a finite centre, positive semi-axes and 1 ≤ exponent ≤ 64, got {o:?}"
                        ),
                    )
                })
            }
        }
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
    fn a_box_with_three_coordinates_is_refused_naming_the_field() {
        #[derive(Debug, serde::Deserialize)]
        struct Wrap {
            #[allow(dead_code)]
            feasible: FeasibleSet,
        }
        let text = "[[feasible.boxes]]\nlo = [0.0, 0.0, 5.0]\nhi = [1.0, 1.0]\n";
        let e = toml::from_str::<Wrap>(text).expect_err("a 3-D box");
        assert!(
            e.to_string().contains("`lo` of a box needs exactly 2"),
            "{e}"
        );
        let text = "[[feasible.boxes]]\nlo = [0.0, 0.0]\nhi = [1.0]\n";
        let e = toml::from_str::<Wrap>(text).expect_err("a 1-D corner");
        assert!(e.to_string().contains("`hi` of a box"), "{e}");
        let ok = "[[feasible.boxes]]\nlo = [0.0, 0.0]\nhi = [1.0, 1.0]\n";
        assert!(toml::from_str::<Wrap>(ok).is_ok());
        // The binary context encoding round-trips.
        let set = FeasibleSet::Boxes(vec![Aabb {
            lo: [0.0, -1.0],
            hi: [1.0, 2.0],
        }]);
        let bytes = jm2d_client::proto::encode(&set).expect("encode");
        let back: FeasibleSet = jm2d_client::proto::decode(&bytes).expect("decode");
        assert_eq!(back, set);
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
    fn superellipse_projection_closed_forms() {
        let wall = SuperEllipse {
            center: [-0.2, 0.0],
            semi_axes: [1.0, 5.0],
            exponent: 4.0,
        };
        let f = FeasibleSet::OutsideSuperellipse(wall);
        // On the axis the nearest boundary point is the flank at x = c₀ ± a.
        let q = f.project([0.5, 0.0]);
        assert!((q[0] - 0.8).abs() < 1e-9 && q[1].abs() < 1e-6, "{q:?}");
        let q = f.project([-0.5, 0.0]);
        assert!((q[0] + 1.2).abs() < 1e-9 && q[1].abs() < 1e-6, "{q:?}");
        // Off the axis: the flank x(y) = c₀ + a(1 − (y/b)⁴)^{1/4}; at y = 0.6 the nearest point is
        // within 1e-3 of (0.8 − 5.2e-5, 0.6) (the flank is nearly vertical there), and on it.
        let q = f.project([0.7, 0.6]);
        assert!((wall.level(q) - 1.0).abs() < 1e-9);
        assert!(
            (q[1] - 0.6).abs() < 1e-3 && (q[0] - 0.799_948).abs() < 1e-3,
            "{q:?}"
        );
        // Feasible points are kept; f32 projections are feasible.
        assert_eq!(f.project([0.9, 0.1]), [0.9, 0.1]);
        for p in [[0.5, 0.0], [0.7, 0.6], [-0.1, -0.9], [0.0, 4.9]] {
            let v = f.project_f32(p);
            assert!(f.contains([v[0] as f64, v[1] as f64]), "{p:?} → {v:?}");
            // The projection is the nearest boundary point: no sampled boundary point is nearer.
            let d = dist([v[0] as f64, v[1] as f64], p);
            for q in 0..4000 {
                let t = std::f64::consts::TAU * q as f64 / 4000.0;
                let (c, s) = (t.cos(), t.sin());
                let b = [
                    -0.2 + c.signum() * c.abs().sqrt(),
                    5.0 * s.signum() * s.abs().sqrt(),
                ];
                assert!(dist(b, p) > d - 1e-6, "{p:?}: {b:?} nearer than {v:?}");
            }
        }
        assert!(f.check().is_none());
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
