//! What the closed loop does once a stored backup has run out: the robot has come to rest at the
//! end of a full fail-safe maneuver (or is at rest at an episode's start) and has no maneuver left
//! to fall back on.
//!
//! The authors' release restarts its safety filter there (`restart_and_setup_initial_backup_plan`):
//! it searches a *new* backup from the current state with no objective, the trajectory optimiser
//! started from a uniformly random k, and stores whatever feasible maneuver it finds. While the
//! planner's proposals keep being rejected, that maneuver is what executes — so a robot whose every
//! plan is unsafe from rest (e.g. full-throttle plans in a corridor too short to stop in at a large
//! padding) still moves, and plans from the states it reaches. Holding still instead (k = 0,
//! DESIGN §5's stored backup at the start) leaves such a robot at rest for the whole episode.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::dynamics::State;
use crate::filter::SafetyFilter;

/// Points per axis of the grid over the variant's k box that stands in for the release's local
/// feasibility solve (spacing 2 k_max / 40 on the high-quality box: 0.5 m/s² at k_max = 10; k = 0
/// is a grid point of every variant's box).
pub const RESTART_GRID: usize = 41;

/// The backup stored when the previous one has run out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BackupRestart {
    /// Stay at rest (k = 0), DESIGN §5.
    #[default]
    Hold,
    /// The release's restart: a feasible k near a uniformly drawn one ([`random_feasible_backup`]).
    RandomFeasible,
}

/// A feasible backup k (physical, m/s²) from `state` near a k drawn uniformly from the variant's
/// box: the draw itself when it is safe, otherwise the safe point of a [`RESTART_GRID`]² grid over
/// the box nearest to it (the release runs IPOPT with a zero objective from the random point,
/// which returns a feasible point close to it). `None` when no grid point is safe (never at rest
/// in free space, where k = 0 is).
pub fn random_feasible_backup(
    filter: &SafetyFilter,
    state: &State,
    rng: &mut impl Rng,
) -> Option<[f64; 2]> {
    let kbox = filter.config.k_box();
    let drawn = kbox.from_unit([rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]);
    if filter.backup_safe(state, drawn) {
        return Some(drawn);
    }
    let step = 2.0 / (RESTART_GRID - 1) as f64;
    let mut best: Option<([f64; 2], f64)> = None;
    for i in 0..RESTART_GRID {
        for j in 0..RESTART_GRID {
            let k = kbox.from_unit([-1.0 + i as f64 * step, -1.0 + j as f64 * step]);
            let d = (k[0] - drawn[0]).powi(2) + (k[1] - drawn[1]).powi(2);
            if best.is_some_and(|(_, bd)| bd <= d) || !filter.backup_safe(state, k) {
                continue;
            }
            best = Some((k, d));
        }
    }
    best.map(|(k, _)| k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backup::BackupVariant;
    use crate::filter::{ActionScale, FilterConfig};
    use crate::geometry::Walls;
    use crate::layout::Maze;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn filter(variant: BackupVariant, padding: f64) -> SafetyFilter {
        let maze = Maze::load("large").expect("large maze");
        SafetyFilter::new(
            Walls::new(&maze, padding).expect("walls"),
            FilterConfig {
                variant,
                ..FilterConfig::default()
            },
            ActionScale::identity(),
        )
        .expect("filter")
    }

    #[test]
    fn restarts_are_safe_in_the_box_varied_and_reproducible() {
        // The centre of free cell (row 1, column 1) of maze2d-large, at rest.
        let state = State::at_rest([1.0, 1.0]);
        for variant in BackupVariant::ALL {
            let f = filter(variant, 0.25);
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let ks: Vec<[f64; 2]> = (0..20)
                .map(|_| random_feasible_backup(&f, &state, &mut rng).expect("k = 0 is safe"))
                .collect();
            for k in &ks {
                assert!(
                    f.backup_safe(&state, *k),
                    "{variant:?}: unsafe restart {k:?}"
                );
                assert!(
                    f.config.k_box().contains(*k),
                    "{variant:?}: {k:?} outside the box"
                );
            }
            // Not the hold maneuver every time: the point is to move.
            assert!(
                ks.iter().any(|k| k[0].hypot(k[1]) > 0.3),
                "{variant:?}: every restart was (nearly) k = 0: {ks:?}"
            );
            let mut again = ChaCha8Rng::seed_from_u64(7);
            let first = random_feasible_backup(&f, &state, &mut again);
            assert_eq!(first, Some(ks[0]));
        }
    }

    #[test]
    fn an_unsafe_draw_moves_to_the_nearest_safe_grid_point() {
        let f = filter(BackupVariant::HighQuality, 0.25);
        let state = State::at_rest([1.0, 1.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..50 {
            let mut probe = rng.clone();
            let kbox = f.config.k_box();
            let drawn = kbox.from_unit([
                probe.random_range(-1.0..=1.0),
                probe.random_range(-1.0..=1.0),
            ]);
            let k = random_feasible_backup(&f, &state, &mut rng).expect("a restart");
            if f.backup_safe(&state, drawn) {
                assert_eq!(k, drawn);
                continue;
            }
            // No safe grid point is nearer to the draw than the one returned.
            let d = (k[0] - drawn[0]).hypot(k[1] - drawn[1]);
            let step = 2.0 / (RESTART_GRID - 1) as f64;
            for i in 0..RESTART_GRID {
                for j in 0..RESTART_GRID {
                    let g = kbox.from_unit([-1.0 + i as f64 * step, -1.0 + j as f64 * step]);
                    if f.backup_safe(&state, g) {
                        assert!((g[0] - drawn[0]).hypot(g[1] - drawn[1]) >= d - 1e-12);
                    }
                }
            }
        }
    }
}
