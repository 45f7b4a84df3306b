//! Padded walls and the exact / conservative collision tests against them.
//!
//! Wall cell (r, c) padded by w is the box [c − ½ − w, c + ½ + w] × [r − ½ − w, r + ½ + w]
//! (the paper's "walls inflated by w"; the inflation keeps square corners). The agent is a disc of
//! radius [`RADIUS`](crate::dynamics::RADIUS); it *collides* when its distance to a padded box is
//! ≤ the radius (touching counts).

use crate::error::{MazeError, check_range};
use crate::layout::Maze;

/// Largest padding we accept: beyond ½ − radius every corridor of a unit maze is closed.
pub const MAX_PADDING: f64 = 0.4;

/// The walls of a maze inflated by `padding`.
#[derive(Debug, Clone, PartialEq)]
pub struct Walls {
    rows: i64,
    cols: i64,
    wall: Vec<bool>,
    pub padding: f64,
}

/// An axis-aligned box [lo, hi].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl Aabb {
    /// Euclidean distance from point p to the box (0 inside).
    pub fn distance(&self, p: [f64; 2]) -> f64 {
        let dx = (self.lo[0] - p[0]).max(0.0).max(p[0] - self.hi[0]);
        let dy = (self.lo[1] - p[1]).max(0.0).max(p[1] - self.hi[1]);
        dx.hypot(dy)
    }

    /// Whether the segment a → b meets the box (Liang–Barsky slab clipping).
    pub fn meets_segment(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for i in 0..2 {
            let d = b[i] - a[i];
            if d == 0.0 {
                if a[i] < self.lo[i] || a[i] > self.hi[i] {
                    return false;
                }
            } else {
                let (mut ta, mut tb) = ((self.lo[i] - a[i]) / d, (self.hi[i] - a[i]) / d);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                t0 = t0.max(ta);
                t1 = t1.min(tb);
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }

    /// Exact distance between the segment a → b and the box. For disjoint convex sets in the
    /// plane the minimum is attained at a vertex of one of them: the segment's endpoints or the
    /// box's corners.
    pub fn segment_distance(&self, a: [f64; 2], b: [f64; 2]) -> f64 {
        if self.meets_segment(a, b) {
            return 0.0;
        }
        let mut d = self.distance(a).min(self.distance(b));
        for corner in [
            self.lo,
            self.hi,
            [self.lo[0], self.hi[1]],
            [self.hi[0], self.lo[1]],
        ] {
            d = d.min(point_segment_distance(corner, a, b));
        }
        d
    }
}

/// Distance from p to the segment a → b.
pub fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a[0] + t * dx - p[0]).hypot(a[1] + t * dy - p[1])
}

impl Walls {
    /// The walls of `maze` inflated by `padding` ∈ [0, MAX_PADDING] metres.
    pub fn new(maze: &Maze, padding: f64) -> Result<Self, MazeError> {
        check_range("padding", padding, 0.0, MAX_PADDING)?;
        let mut wall = Vec::with_capacity(maze.rows * maze.cols);
        for r in 0..maze.rows {
            for c in 0..maze.cols {
                wall.push(maze.is_wall(r, c));
            }
        }
        Ok(Self {
            rows: maze.rows as i64,
            cols: maze.cols as i64,
            wall,
            padding,
        })
    }

    fn is_wall(&self, r: i64, c: i64) -> bool {
        r < 0
            || c < 0
            || r >= self.rows
            || c >= self.cols
            || self.wall[(r * self.cols + c) as usize]
    }

    /// The padded box of cell (r, c).
    pub fn cell_box(&self, r: i64, c: i64) -> Aabb {
        let h = 0.5 + self.padding;
        Aabb {
            lo: [c as f64 - h, r as f64 - h],
            hi: [c as f64 + h, r as f64 + h],
        }
    }

    /// Index range of cells whose padded box can come within `reach` of [lo, hi].
    fn cell_range(&self, lo: f64, hi: f64, reach: f64) -> (i64, i64) {
        let h = 0.5 + self.padding + reach;
        ((lo - h).ceil() as i64, (hi + h).floor() as i64)
    }

    /// Whether the closed box [lo, hi] overlaps (or touches) any padded wall box. This is the
    /// conservative test of the reachable-set bound: the caller inflates its box by the radius.
    pub fn box_hits(&self, lo: [f64; 2], hi: [f64; 2]) -> bool {
        let (c0, c1) = self.cell_range(lo[0], hi[0], 0.0);
        let (r0, r1) = self.cell_range(lo[1], hi[1], 0.0);
        for r in r0..=r1 {
            for c in c0..=c1 {
                if self.is_wall(r, c) {
                    return true;
                }
            }
        }
        false
    }

    /// The padded boxes of the wall cells overlapping (or touching) the closed box [lo, hi],
    /// cells outside the grid included (they are walls): what [`Self::box_hits`] tests, one box
    /// at a time.
    pub fn wall_boxes(&self, lo: [f64; 2], hi: [f64; 2]) -> Vec<Aabb> {
        let (c0, c1) = self.cell_range(lo[0], hi[0], 0.0);
        let (r0, r1) = self.cell_range(lo[1], hi[1], 0.0);
        let mut out = Vec::new();
        for r in r0..=r1 {
            for c in c0..=c1 {
                if self.is_wall(r, c) {
                    out.push(self.cell_box(r, c));
                }
            }
        }
        out
    }

    /// Exact clearance of a disc of radius `radius` at p: distance to the nearest padded wall
    /// minus the radius (≤ 0: collision). Searches cells within 2 m; returns that bound if none.
    pub fn clearance(&self, p: [f64; 2], radius: f64) -> f64 {
        let mut d = f64::INFINITY;
        let (c0, c1) = self.cell_range(p[0], p[0], 2.0);
        let (r0, r1) = self.cell_range(p[1], p[1], 2.0);
        for r in r0..=r1 {
            for c in c0..=c1 {
                if self.is_wall(r, c) {
                    d = d.min(self.cell_box(r, c).distance(p));
                }
            }
        }
        d.min(2.0) - radius
    }

    /// Exact swept test: whether a disc of radius `radius` moving on the segment a → b touches a
    /// padded wall anywhere on the way.
    pub fn segment_hits(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> bool {
        let (c0, c1) = self.cell_range(a[0].min(b[0]), a[0].max(b[0]), radius);
        let (r0, r1) = self.cell_range(a[1].min(b[1]), a[1].max(b[1]), radius);
        for r in r0..=r1 {
            for c in c0..=c1 {
                if self.is_wall(r, c) && self.cell_box(r, c).segment_distance(a, b) <= radius {
                    return true;
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn umaze(p: f64) -> Walls {
        let m = Maze::builtin("umaze").and_then(Result::ok);
        let Some(m) = m else { panic!("umaze") };
        let Ok(w) = Walls::new(&m, p) else {
            panic!("walls")
        };
        w
    }

    #[test]
    fn segment_distance_matches_dense_sampling() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = Aabb {
            lo: [0.0, 0.0],
            hi: [1.0, 0.5],
        };
        for _ in 0..2000 {
            let a = [rng.random_range(-2.0..3.0), rng.random_range(-2.0..3.0)];
            let c = [rng.random_range(-2.0..3.0), rng.random_range(-2.0..3.0)];
            let exact = b.segment_distance(a, c);
            let mut dense = f64::INFINITY;
            for s in 0..=4000 {
                let t = s as f64 / 4000.0;
                dense = dense.min(b.distance([a[0] + t * (c[0] - a[0]), a[1] + t * (c[1] - a[1])]));
            }
            assert!(
                exact <= dense + 1e-12,
                "exact {exact} above sampled {dense}"
            );
            assert!(
                dense - exact < 2e-3,
                "exact {exact} far below sampled {dense}"
            );
        }
    }

    #[test]
    fn padding_closes_and_opens_corridors() {
        // Cell (1, 2) of the U-maze is a free corridor cell between walls above and below.
        let centre = [2.0, 1.0];
        assert!((umaze(0.0).clearance(centre, 0.1) - 0.4).abs() < 1e-12);
        assert!((umaze(0.3).clearance(centre, 0.1) - 0.1).abs() < 1e-12);
        // A fast pass through the corridor centre is clear at w = 0.3, a wall-grazing one is not.
        assert!(!umaze(0.3).segment_hits([1.5, 1.0], [2.5, 1.0], 0.1));
        assert!(umaze(0.3).segment_hits([1.5, 1.0], [2.5, 1.15], 0.1));
        // The conservative box test: the disc's box at the centre is clear, one inflated past
        // the padded wall is not.
        assert!(!umaze(0.3).box_hits([1.9, 0.9], [2.1, 1.1]));
        assert!(umaze(0.3).box_hits([1.9, 0.9], [2.1, 1.21]));
    }
}
