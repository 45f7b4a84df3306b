//! RAIL's backup search as the authors' release runs it: a *local* trajectory optimisation of the
//! backup parameter k, started from k = 0, instead of a global sampled search.
//!
//! The problem (the release's `Simple2DPlanner.trajopt`, projection weight 1, goal weight 0):
//! minimise J(k | x) — the mean squared deviation (m²) of the backup from the plan's tail,
//! [`PlanRollout::j`] — subject to the backup being admissible (the variant's box, peak speed)
//! and its reachable set missing every padded wall. The release hands it to IPOPT (at most 50
//! iterations) from the normalised k = 0 and intervenes when IPOPT reports no feasible point; a
//! local solver finds the feasible optimum near its start, or nothing, where a sampled search
//! over the whole box (the engine's MBD, [`RailBackup::Sampled`]) finds backups a local one
//! misses. This module solves the same problem locally from the same start.
//!
//! Structure it uses (exact, not approximated):
//! - The bound checks slice boxes of the centre's path ([`Backup::is_safe`]). A slice's x-range
//!   depends on k only through k_x and is nondecreasing in it, likewise y
//!   ([`Backup::axis_range`]). So the set of k for which one slice touches one wall is an
//!   axis-aligned box in k (a [`ForbiddenBox`], found by bisection per axis), and the feasible set
//!   is the admissible box minus the union of those boxes.
//! - J = a|k|² + b·k + c is isotropic (a > 0), so its minimum over a box is the per-component
//!   clamp of the unconstrained minimiser k* = −b / 2a.
//!
//! Method: restoration first, as IPOPT's when its start is infeasible: the feasible k nearest to
//! k = 0 ([`nearest_free`], exact). Then sequential convex restriction (an active-set SQP): at
//! the iterate k, keep of every forbidden box the side k is furthest outside of; those sides and
//! the admissible box intersect in a box containing k, over which J's minimum is the clamp of k*.
//! Move there and repeat until k stops moving: every iterate is feasible and J never rises. No
//! feasible k at all: no backup (IPOPT's local infeasibility; the plan is rejected). The result is
//! re-checked with the filter's own [`SafetyFilter::backup_safe`], so nothing this module gets
//! wrong can make a backup unsafe.

use serde::{Deserialize, Serialize};

use crate::backup::{Backup, T_ACCEL, phase_slices};
use crate::dynamics::{State, V_MAX};
use crate::filter::{PlanRollout, SafetyFilter};
use crate::geometry::Aabb;

/// The release's iteration limit of its backup trajectory optimisation (IPOPT `max_iter`).
pub const RELEASED_TRAJOPT_ITERATIONS: usize = 50;

/// Bisection steps per interval end: the admissible range (≤ 40 m/s² wide) to below 1e-11 m/s².
const BISECTION_STEPS: usize = 52;

/// How RAIL finds the backup for its plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RailBackup {
    /// The release's: a local trajectory optimisation from k = 0 ([`local_backup`]).
    #[default]
    Trajopt,
    /// The engine's model-based diffusion over the whole box with the final refinement, the same
    /// search JM2D's k-chains use: global, not the release's (the two side by side are in
    /// sim/scenarios/maze/README.md).
    Sampled,
}

impl RailBackup {
    pub fn name(self) -> &'static str {
        match self {
            Self::Trajopt => "trajopt",
            Self::Sampled => "sampled",
        }
    }
}

/// The set of k (m/s², physical) for which one slice of the backup's reachable-set bound touches
/// one padded wall: [lo, hi] per component. A side is `None` where the set reaches the admissible
/// box's edge (no escape on that side).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForbiddenBox {
    /// Per component: the largest admissible value below the set, if any.
    pub below: [Option<f64>; 2],
    /// Per component: the smallest admissible value above the set, if any.
    pub above: [Option<f64>; 2],
}

/// The admissible box of k (m/s²) from `start`: the filter's variant box ∩ the peak-speed limit
/// |v0_i + k_i T_A| ≤ V_MAX. Contains k = 0 (v0 is within the plant's clip).
pub fn admissible_box(filter: &SafetyFilter, start: &State) -> Aabb {
    let kbox = filter.config.k_box();
    let [nlo, nhi] = kbox.norm_bounds();
    let v0 = start.clipped_vel();
    Aabb {
        lo: v0.map(|v| (nlo * kbox.k_max).max((-V_MAX - v) / T_ACCEL)),
        hi: v0.map(|v| (nhi * kbox.k_max).min((V_MAX - v) / T_ACCEL)),
    }
}

/// Every (slice, wall) pair's [`ForbiddenBox`] for backups from `start` with k in `admissible`.
pub fn forbidden_boxes(
    filter: &SafetyFilter,
    start: &State,
    admissible: &Aabb,
) -> Vec<ForbiddenBox> {
    let r = Backup::bound_radius(filter.config.robot_pad);
    let at = |k: [f64; 2]| Backup::new(start, k);
    let mut out = Vec::new();
    for phase in 0..2 {
        for (t0, t1) in phase_slices(phase, filter.config.slices_per_phase) {
            // The slice's boxes over the whole admissible box lie within these (monotone ends).
            let (lo_b, hi_b) = (
                at(admissible.lo).path_box(t0, t1),
                at(admissible.hi).path_box(t0, t1),
            );
            let reach_lo = [lo_b.lo[0] - r, lo_b.lo[1] - r];
            let reach_hi = [hi_b.hi[0] + r, hi_b.hi[1] + r];
            for wall in filter.walls.wall_boxes(reach_lo, reach_hi) {
                let per_axis = |i: usize| {
                    touching_interval(
                        |k| {
                            let mut kk = [0.0; 2];
                            kk[i] = k;
                            at(kk).axis_range(i, t0, t1)
                        },
                        wall.lo[i] - r,
                        wall.hi[i] + r,
                        admissible.lo[i],
                        admissible.hi[i],
                    )
                };
                if let (Some(x), Some(y)) = (per_axis(0), per_axis(1)) {
                    out.push(ForbiddenBox {
                        below: [x.0, y.0],
                        above: [x.1, y.1],
                    });
                }
            }
        }
    }
    out
}

/// For a range [lo(k), hi(k)] nondecreasing in k ∈ [lower, upper]: the set of k where it touches
/// [a, b] (lo(k) ≤ b and hi(k) ≥ a), an interval, as (the largest k below it that does not touch,
/// the smallest k above it that does not) — `None` on a side where the interval reaches the
/// range's end. `None` overall when no k in the range touches.
#[allow(clippy::type_complexity)]
fn touching_interval(
    range: impl Fn(f64) -> (f64, f64),
    a: f64,
    b: f64,
    lower: f64,
    upper: f64,
) -> Option<(Option<f64>, Option<f64>)> {
    // Above: lo(k) > b from some k on.
    if range(lower).0 > b || range(upper).1 < a {
        return None;
    }
    let above = (range(upper).0 > b).then(|| {
        // Invariant: lo(t) ≤ b at t = touching, lo(f) > b at f = free.
        let (mut touching, mut free) = (lower, upper);
        for _ in 0..BISECTION_STEPS {
            let m = 0.5 * (touching + free);
            if range(m).0 > b {
                free = m
            } else {
                touching = m
            }
        }
        free
    });
    let below = (range(lower).1 < a).then(|| {
        // Invariant: hi(f) < a at f = free, hi(t) ≥ a at t = touching.
        let (mut free, mut touching) = (lower, upper);
        for _ in 0..BISECTION_STEPS {
            let m = 0.5 * (free + touching);
            if range(m).1 < a {
                free = m
            } else {
                touching = m
            }
        }
        free
    });
    if below.zip(above).is_some_and(|(lo, hi)| lo >= hi) {
        // Bisection round-off on an empty interval: nothing touches.
        return None;
    }
    Some((below, above))
}

/// The local trajectory optimisation of RAIL's backup for the plan rolled out in `rollout`, from
/// k = 0, for at most `iterations` restrictions: the backup k (m/s²), or `None` when it finds no
/// feasible one (the plan is then rejected and the stored backup continues).
pub fn local_backup(
    filter: &SafetyFilter,
    rollout: &PlanRollout,
    iterations: usize,
) -> Option<[f64; 2]> {
    let start = rollout.end;
    let admissible = admissible_box(filter, &start);
    let boxes = forbidden_boxes(filter, &start, &admissible);
    let k_star = if rollout.j_a > 0.0 {
        [
            -rollout.j_b[0] / (2.0 * rollout.j_a),
            -rollout.j_b[1] / (2.0 * rollout.j_a),
        ]
    } else {
        [0.0; 2]
    };
    let clamp =
        |k: [f64; 2], b: &Aabb| [k[0].clamp(b.lo[0], b.hi[0]), k[1].clamp(b.lo[1], b.hi[1])];
    // Restoration (IPOPT's, when its start is infeasible): the feasible k nearest the start.
    let mut k = nearest_free(&admissible, &boxes, clamp([0.0; 2], &admissible))?;
    for _ in 0..iterations.max(1) {
        let region = restriction(&admissible, &boxes, k)?;
        let next = clamp(k_star, &region);
        let moved = (next[0] - k[0]).abs().max((next[1] - k[1]).abs());
        k = next;
        if moved < 1e-12 {
            break;
        }
    }
    filter.backup_safe(&start, k).then_some(k)
}

/// Whether `k` is strictly inside forbidden box `fb` (its sides are free values).
fn inside(fb: &ForbiddenBox, k: [f64; 2]) -> bool {
    (0..2).all(|i| fb.below[i].is_none_or(|b| k[i] > b) && fb.above[i].is_none_or(|a| k[i] < a))
}

/// The point of the admissible box outside every forbidden box nearest (Euclidean) to `p`, or
/// `None` if there is none. Exact: the nearest point is `p` itself or lies on a line where one
/// component equals `p`'s, a box side or an admissible bound; on each such line the free set is
/// an interval minus a union of open intervals, searched exactly.
pub fn nearest_free(admissible: &Aabb, boxes: &[ForbiddenBox], p: [f64; 2]) -> Option<[f64; 2]> {
    if !boxes.iter().any(|b| inside(b, p)) {
        return Some(p);
    }
    let mut best: Option<([f64; 2], f64)> = None;
    for fixed in 0..2 {
        let free = 1 - fixed;
        let mut values = vec![p[fixed], admissible.lo[fixed], admissible.hi[fixed]];
        for b in boxes {
            values.extend(b.below[fixed]);
            values.extend(b.above[fixed]);
        }
        for v in values {
            if !(admissible.lo[fixed]..=admissible.hi[fixed]).contains(&v) {
                continue;
            }
            // Open intervals of the free component blocked on the line k[fixed] = v.
            let mut blocked: Vec<(f64, f64)> = boxes
                .iter()
                .filter(|b| {
                    b.below[fixed].is_none_or(|lo| v > lo) && b.above[fixed].is_none_or(|hi| v < hi)
                })
                .map(|b| {
                    (
                        b.below[free].unwrap_or(f64::NEG_INFINITY),
                        b.above[free].unwrap_or(f64::INFINITY),
                    )
                })
                .collect();
            let lo_hi = (admissible.lo[free], admissible.hi[free]);
            let Some(u) = nearest_on_line(&mut blocked, lo_hi, p[free]) else {
                continue;
            };
            let mut q = [0.0; 2];
            q[fixed] = v;
            q[free] = u;
            let d = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((q, d));
            }
        }
    }
    best.map(|(q, _)| q)
}

/// The point of [lo, hi] outside every open interval of `blocked` nearest to `p`, if any.
fn nearest_on_line(blocked: &mut [(f64, f64)], (lo, hi): (f64, f64), p: f64) -> Option<f64> {
    blocked.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Merge into disjoint open components; the free set is [lo, hi] minus their union.
    let mut components: Vec<(f64, f64)> = Vec::new();
    for &(a, b) in blocked.iter() {
        match components.last_mut() {
            Some(last) if a < last.1 => last.1 = last.1.max(b),
            _ => components.push((a, b)),
        }
    }
    let p = p.clamp(lo, hi);
    let Some(&(a, b)) = components.iter().find(|(a, b)| *a < p && p < *b) else {
        return Some(p);
    };
    // p is blocked: the component's ends are free where they are inside [lo, hi].
    [a, b]
        .into_iter()
        .filter(|e| (lo..=hi).contains(e))
        .min_by(|x, y| (x - p).abs().total_cmp(&(y - p).abs()))
}

/// The box of k that keeps, of every forbidden box, the side `k` is furthest outside of, among
/// the sides that leave the region non-empty; `None` if some box leaves none (never for a
/// feasible `k`: the side it is outside of always fits, the region containing `k`).
fn restriction(admissible: &Aabb, boxes: &[ForbiddenBox], k: [f64; 2]) -> Option<Aabb> {
    let mut region = *admissible;
    for fb in boxes {
        // (margin of k on that side, axis, new bound, is an upper bound)
        let mut best: Option<(f64, usize, f64, bool)> = None;
        for (i, &ki) in k.iter().enumerate() {
            let sides = [
                fb.below[i].map(|v| (v - ki, v, true)),
                fb.above[i].map(|v| (ki - v, v, false)),
            ];
            for (margin, v, upper) in sides.into_iter().flatten() {
                let fits = if upper {
                    v >= region.lo[i]
                } else {
                    v <= region.hi[i]
                };
                if fits && best.is_none_or(|b| margin > b.0) {
                    best = Some((margin, i, v, upper));
                }
            }
        }
        let (_, i, v, upper) = best?;
        if upper {
            region.hi[i] = region.hi[i].min(v);
        } else {
            region.lo[i] = region.lo[i].max(v);
        }
    }
    Some(region)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backup::BackupVariant;
    use crate::filter::{ActionScale, FilterConfig, HORIZON};
    use crate::geometry::Walls;
    use crate::layout::Maze;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The built-in medium maze.
    fn medium() -> Maze {
        match Maze::builtin("medium") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        }
    }

    fn filter(variant: BackupVariant, padding: f64) -> SafetyFilter {
        let m = medium();
        let config = FilterConfig {
            variant,
            exec_steps: 16,
            robot_pad: 0.025,
            k_max: 10.0,
            ..FilterConfig::default()
        };
        SafetyFilter::new(
            Walls::new(&m, padding).expect("walls"),
            config,
            ActionScale::identity(),
        )
        .expect("filter")
    }

    /// A random state in a free cell of the medium maze, moving at up to 2 m/s per axis.
    fn random_state(rng: &mut ChaCha8Rng) -> State {
        let m = medium();
        let cells = m.free_cells();
        let c = Maze::cell_center(cells[rng.random_range(0..cells.len())]);
        State {
            pos: [
                c[0] + rng.random_range(-0.3..0.3),
                c[1] + rng.random_range(-0.3..0.3),
            ],
            vel: [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)],
        }
    }

    #[test]
    fn forbidden_boxes_are_exactly_the_unsafe_backups() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut unsafe_seen, mut safe_seen) = (0, 0);
        for variant in BackupVariant::ALL {
            let f = filter(variant, 0.1);
            for _ in 0..40 {
                let s = random_state(&mut rng);
                let adm = admissible_box(&f, &s);
                let boxes = forbidden_boxes(&f, &s, &adm);
                for _ in 0..50 {
                    let k = [
                        rng.random_range(adm.lo[0]..=adm.hi[0]),
                        rng.random_range(adm.lo[1]..=adm.hi[1]),
                    ];
                    let safe = f.backup_safe(&s, k);
                    assert_eq!(
                        safe,
                        !boxes.iter().any(|b| inside(b, k)),
                        "{variant:?} state {s:?} k {k:?}"
                    );
                    if safe {
                        safe_seen += 1
                    } else {
                        unsafe_seen += 1
                    }
                }
            }
        }
        assert!(
            safe_seen > 150 && unsafe_seen > 1500,
            "{safe_seen} safe, {unsafe_seen} unsafe"
        );
    }

    /// Random physical plans from `s`: `HORIZON` actions in [−1, 1]².
    fn random_plan(rng: &mut ChaCha8Rng) -> Vec<[f64; 2]> {
        let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        (0..HORIZON)
            .map(|_| {
                [
                    a[0] + rng.random_range(-0.2..0.2),
                    a[1] + rng.random_range(-0.2..0.2),
                ]
            })
            .collect()
    }

    #[test]
    fn a_found_backup_is_safe_and_a_feasible_start_is_never_lost_or_worsened() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut found, mut from_feasible_start) = (0, 0);
        for variant in BackupVariant::ALL {
            let f = filter(variant, 0.1);
            for _ in 0..150 {
                let s = random_state(&mut rng);
                let r = f.rollout(&s, &random_plan(&mut rng));
                let k = local_backup(&f, &r, RELEASED_TRAJOPT_ITERATIONS);
                if let Some(k) = k {
                    found += 1;
                    assert!(f.backup_safe(&r.end, k), "{variant:?} {k:?}");
                }
                // From a feasible start every iterate is feasible and J never rises.
                if f.backup_safe(&r.end, [0.0; 2]) {
                    from_feasible_start += 1;
                    let k = k.unwrap_or_else(|| panic!("{variant:?}: lost the feasible start"));
                    assert!(
                        r.j(k) <= r.j([0.0; 2]) + 1e-12,
                        "{} > {}",
                        r.j(k),
                        r.j([0.0; 2])
                    );
                }
            }
        }
        assert!(
            found > 40 && from_feasible_start > 12,
            "{found} found, {from_feasible_start} feasible at 0"
        );
    }

    #[test]
    fn in_open_space_the_optimum_is_the_clamped_unconstrained_minimiser() {
        // With k ≤ 1 m/s² a backup from rest at a cell's centre moves at most 0.25 m: it never
        // reaches a wall, so the problem is J over the box alone.
        let mut f = filter(BackupVariant::XPlusYPlus, 0.0);
        f.config.k_max = 1.0;
        let m = medium();
        for cell in m.free_cells() {
            let s = State::at_rest(Maze::cell_center(cell));
            let r = f.rollout(&s, &vec![[0.01, -0.006]; HORIZON]);
            let adm = admissible_box(&f, &r.end);
            assert!(forbidden_boxes(&f, &r.end, &adm).is_empty(), "{cell:?}");
            let k_star = [-r.j_b[0] / (2.0 * r.j_a), -r.j_b[1] / (2.0 * r.j_a)];
            let expect = [
                k_star[0].clamp(adm.lo[0], adm.hi[0]),
                k_star[1].clamp(adm.lo[1], adm.hi[1]),
            ];
            assert_eq!(
                local_backup(&f, &r, RELEASED_TRAJOPT_ITERATIONS),
                Some(expect)
            );
            // x+y+ cannot follow the −y part of the plan: that component is clamped to 0.
            assert!(
                k_star[1] < 0.0 && expect[1] == 0.0 && expect[0] > 0.0,
                "{k_star:?}"
            );
        }
    }

    #[test]
    fn towards_a_wall_it_stops_where_a_dense_grid_search_does() {
        // At rest just below a wall, the plan drives straight into it: the best safe backup
        // accelerates towards it as far as the bound allows, the same k a grid finds.
        let f = filter(BackupVariant::HighQuality, 0.0);
        let m = medium();
        let mut checked = 0;
        for (r0, c0) in m.free_cells() {
            if !m.is_wall(r0 + 1, c0) || m.is_wall(r0 - 1, c0) {
                continue;
            }
            let s = State::at_rest(Maze::cell_center((r0, c0)));
            let rollout = f.rollout(&s, &vec![[0.0, 0.1]; HORIZON]);
            if !rollout.prefix_safe || !f.backup_safe(&rollout.end, [0.0; 2]) {
                continue;
            }
            let Some(k) = local_backup(&f, &rollout, RELEASED_TRAJOPT_ITERATIONS) else {
                panic!("lost the feasible start below a wall at {:?}", s.pos)
            };
            let adm = admissible_box(&f, &rollout.end);
            let n = 201;
            let mut best = f64::INFINITY;
            for i in 0..n {
                for j in 0..n {
                    let g = [
                        adm.lo[0] + (adm.hi[0] - adm.lo[0]) * i as f64 / (n - 1) as f64,
                        adm.lo[1] + (adm.hi[1] - adm.lo[1]) * j as f64 / (n - 1) as f64,
                    ];
                    if f.backup_safe(&rollout.end, g) {
                        best = best.min(rollout.j(g));
                    }
                }
            }
            assert!(
                rollout.j(k) <= best + 1e-9,
                "local {} vs grid {best}",
                rollout.j(k)
            );
            checked += 1;
        }
        assert!(checked > 0);
    }

    #[test]
    fn restoration_finds_the_nearest_free_point_of_a_dense_grid() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let f = filter(BackupVariant::HighQuality, 0.1);
        let mut restored = 0;
        for _ in 0..60 {
            let s = random_state(&mut rng);
            let adm = admissible_box(&f, &s);
            let boxes = forbidden_boxes(&f, &s, &adm);
            let p = [0.0, 0.0];
            let n = 161;
            let mut grid_best = f64::INFINITY;
            for i in 0..n {
                for j in 0..n {
                    let g = [
                        adm.lo[0] + (adm.hi[0] - adm.lo[0]) * i as f64 / (n - 1) as f64,
                        adm.lo[1] + (adm.hi[1] - adm.lo[1]) * j as f64 / (n - 1) as f64,
                    ];
                    if f.backup_safe(&s, g) {
                        grid_best = grid_best.min(g[0].hypot(g[1]));
                    }
                }
            }
            match nearest_free(&adm, &boxes, p) {
                Some(q) => {
                    assert!(f.backup_safe(&s, q), "{q:?} is not free");
                    assert!(
                        q[0].hypot(q[1]) <= grid_best + 1e-9,
                        "{q:?} vs grid {grid_best}"
                    );
                    if q != p {
                        restored += 1;
                    }
                }
                None => assert!(grid_best.is_infinite(), "grid found a free point"),
            }
        }
        assert!(restored > 10, "{restored} restorations");
    }
}
