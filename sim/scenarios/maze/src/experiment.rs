//! Evaluation protocol: episode starts, runs over seeds, and the paper's metrics.
//!
//! Starts: a uniformly drawn free cell other than the goal cell, offset uniformly by ±0.1 m (as
//! D4RL's reset), at rest; a start must be clear of the walls padded by [`START_CLEARANCE_PAD`]
//! so the same starts serve every padding. Goal: the centre of the layout's `G` cell.
//!
//! Metrics per seed, then mean ± std (population std) over seeds:
//! - safe success rate: share of episodes reaching the goal without a collision;
//! - intervention rate: share of env steps that executed the stored backup;
//! - task horizon: env steps to the goal, counting an unsuccessful episode as the episode limit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::controller::{EpisodeResult, PlanSource, run_episode};
use crate::dynamics::{RADIUS, State};
use crate::error::MazeError;
use crate::filter::SafetyFilter;
use crate::geometry::Walls;
use crate::layout::Maze;

/// Starts are drawn clear of walls padded this much (the largest evaluated padding).
pub const START_CLEARANCE_PAD: f64 = 0.3;

/// `episodes` starts for `seed`.
pub fn episode_starts(maze: &Maze, seed: u64, episodes: usize) -> Result<Vec<State>, MazeError> {
    let walls = Walls::new(maze, START_CLEARANCE_PAD)?;
    let cells: Vec<_> = maze
        .free_cells()
        .into_iter()
        .filter(|c| *c != maze.goal_cell)
        .collect();
    if cells.is_empty() {
        return Err(MazeError::Other(
            "the maze has no free cell besides the goal".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(jm2d_shared::rng::derive_seed(seed, 0x57A7));
    let mut out = Vec::with_capacity(episodes);
    while out.len() < episodes {
        let c = cells[rng.random_range(0..cells.len())];
        let p = [
            c.1 as f64 + rng.random_range(-0.1..0.1),
            c.0 as f64 + rng.random_range(-0.1..0.1),
        ];
        if walls.clearance(p, RADIUS) > 1e-3 {
            out.push(State::at_rest(p));
        }
    }
    Ok(out)
}

/// Metrics of one seed's episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeedMetrics {
    pub safe_success: f64,
    pub intervention_rate: f64,
    pub horizon: f64,
    pub collisions: usize,
    pub episodes: usize,
}

impl SeedMetrics {
    pub fn of(results: &[EpisodeResult], max_steps: usize) -> Self {
        let n = results.len().max(1) as f64;
        let steps: usize = results.iter().map(|r| r.steps).sum();
        let inter: usize = results.iter().map(|r| r.intervention_steps).sum();
        Self {
            safe_success: results.iter().filter(|r| r.safe_success()).count() as f64 / n,
            intervention_rate: inter as f64 / steps.max(1) as f64,
            horizon: results
                .iter()
                .map(|r| if r.safe_success() { r.steps } else { max_steps } as f64)
                .sum::<f64>()
                / n,
            collisions: results.iter().filter(|r| r.collided).count(),
            episodes: results.len(),
        }
    }
}

/// Mean and population standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Metrics of a method at one setting, over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub per_seed: Vec<SeedMetrics>,
    pub safe_success: (f64, f64),
    pub intervention_rate: (f64, f64),
    pub horizon: (f64, f64),
    pub collisions: usize,
    pub episodes: usize,
}

impl Summary {
    pub fn of(per_seed: Vec<SeedMetrics>) -> Self {
        let col =
            |f: fn(&SeedMetrics) -> f64| mean_std(&per_seed.iter().map(f).collect::<Vec<_>>());
        Self {
            safe_success: col(|m| m.safe_success),
            intervention_rate: col(|m| m.intervention_rate),
            horizon: col(|m| m.horizon),
            collisions: per_seed.iter().map(|m| m.collisions).sum(),
            episodes: per_seed.iter().map(|m| m.episodes).sum(),
            per_seed,
        }
    }
}

/// Runs `episodes` episodes for each seed with sources from `make_source` (one per episode, so
/// episodes can run in parallel). Returns the summary and every episode (seed-major).
pub fn run_seeds<S, F>(
    maze: &Maze,
    filter: &SafetyFilter,
    seeds: &[u64],
    episodes: usize,
    make_source: F,
    on_episode: &(dyn Fn() + Sync),
) -> Result<(Summary, Vec<EpisodeResult>), MazeError>
where
    S: PlanSource,
    F: Fn() -> S + Sync,
{
    let mut per_seed = Vec::new();
    let mut all = Vec::new();
    for &seed in seeds {
        let starts = episode_starts(maze, seed, episodes)?;
        let results: Vec<EpisodeResult> = starts
            .par_iter()
            .enumerate()
            .map(|(e, s)| {
                let mut src = make_source();
                let r = run_episode(
                    &mut src,
                    filter,
                    *s,
                    maze.goal(),
                    maze.max_steps,
                    jm2d_shared::rng::derive_seed(seed, e as u64 + 1),
                );
                on_episode();
                r
            })
            .collect::<Result<_, _>>()?;
        per_seed.push(SeedMetrics::of(&results, maze.max_steps));
        all.extend(results);
    }
    Ok((Summary::of(per_seed), all))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_are_clear_reproducible_and_off_goal() {
        let m = match Maze::builtin("medium") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        let a = episode_starts(&m, 3, 50).expect("starts");
        assert_eq!(a, episode_starts(&m, 3, 50).expect("starts"));
        assert_ne!(a, episode_starts(&m, 4, 50).expect("starts"));
        let w = Walls::new(&m, 0.3).expect("walls");
        for s in &a {
            assert!(w.clearance(s.pos, RADIUS) > 0.0);
            assert!(Maze::cell_of(s.pos) != (m.goal_cell.0 as i64, m.goal_cell.1 as i64));
        }
    }

    #[test]
    fn metrics_count_failures_at_the_limit() {
        let ep = |success, collided, steps, inter| EpisodeResult {
            success,
            collided,
            steps,
            intervention_steps: inter,
            plans: 0,
            rejected_plans: 0,
            trajectory: vec![],
        };
        let m = SeedMetrics::of(&[ep(true, false, 100, 10), ep(false, true, 50, 40)], 600);
        assert_eq!(m.safe_success, 0.5);
        assert!((m.intervention_rate - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(m.horizon, 350.0);
        assert_eq!(m.collisions, 1);
        let (mean, std) = mean_std(&[1.0, 3.0]);
        assert_eq!((mean, std), (2.0, 1.0));
    }
}
