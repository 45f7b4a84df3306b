//! The D4RL maze2d data set, regenerated the way D4RL's generator makes it
//! (`scripts/generation/generate_maze2d_datasets.py`, `d4rl/pointmaze/waypoint_controller.py`,
//! `maze_model.py`; facts, not code):
//! - one long run of `steps` env steps; the start is a uniform free cell + U(−0.1, 0.1)² with
//!   velocity N(0, 0.1²) per component;
//! - the env's target is a uniform free cell (the `G` cell included) + U(−0.1, 0.1)²; it is
//!   re-drawn when the controller reports arrival, or after `timeout` steps without it (D4RL:
//!   the env's episode limit, 800 for maze2d-large-v1);
//! - the controller plans over the cell grid to the target's cell (a shortest cell path; D4RL
//!   takes it from Q-iteration, ties to the first action, here to the first neighbour in a fixed
//!   order), places a waypoint at every cell of it after the current one, shifted by
//!   −U[0, 0.2)² (the last, the target cell's centre, unshifted), and drives with
//!   u = clip(10 (waypoint − pos) − 1·vel, ±1); it moves to the next waypoint within 0.1 m of the
//!   current one, and reports arrival within 0.1 m of the target cell's centre, both only when
//!   the position moved less than 0.1 m since the last step;
//! - D4RL's `--noisy` adds N(0, 0.5²) to each action before the clip (`noise_std`; default 0,
//!   D4RL's default);
//! - every step records (qpos, qvel, action, target, done).
//!
//! Differences, on purpose: after an arrival D4RL records the pre-step observation once more (it
//! keeps `s` on `done`), this run continues from the simulated state; the plant has no contact
//! model, so a step that would touch a wall ends at rest where it started (counted in
//! [`RunStats::contacts`]; 0 without action noise).
//!
//! Training windows (Diffusion Policy's sequence sampler on this run, [`windows`]): for every
//! step t of a goal segment (the steps from one target draw to the step that re-draws it) whose
//! first `exec` = 16 actions lie in the segment, cond = (obs_{t−1}, obs_t, target_x, target_y,
//! 0, 0) ∈ R^12 (obs = qpos, qvel; obs_{−1} = obs_0) and x = a_t … a_{t+31} ∈ R^64, the actions
//! after the segment's last step repeated from it (DP's edge padding, `pad_after = exec − 1`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::dynamics::{RADIUS, State, step};
use crate::error::{MazeError, check_range};
use crate::filter::{HORIZON, X_DIM};
use crate::geometry::Walls;
use crate::layout::Maze;
use crate::plan_layout::{DP_COND_DIM, DP_EXEC_STEPS};

/// Settings of the D4RL-style generator (the defaults are D4RL's, at its default size 10⁶).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Env steps of the run (D4RL's `num_samples`; default 10⁶).
    pub steps: usize,
    /// Std of the Gaussian action noise (D4RL `--noisy`: 0.5; default 0).
    pub noise_std: f64,
    /// Steps without arrival after which the target is re-drawn (None: the maze's episode
    /// limit, `max_steps` of its scenario file).
    pub timeout: Option<usize>,
    /// Arrival / waypoint distance (m) and per-step displacement (m) thresholds (D4RL: 0.1).
    pub solve_thresh: f64,
    /// Waypoints are cell centres − U[0, waypoint_jitter)² (m; D4RL: 0.2).
    pub waypoint_jitter: f64,
    /// Targets and start are cell centres + U(−target_jitter, target_jitter)² (m; D4RL: 0.1).
    pub target_jitter: f64,
    /// Share of target draws (after an arrival or a timeout) at which the point is first stopped
    /// where it is: one recorded step at rest with a zero action (a segment of its own, too short
    /// for a training window), so the next segment starts with both observed frames at rest.
    /// Not D4RL (default 0: its stream is never at rest after the start). Why: the safety
    /// filter brakes the robot to rest wherever a plan is rejected, and a planner that has never
    /// seen a rest state there drives back the way it came (`maze plan` at the large maze's
    /// (1, 5) pocket turn: 14 of 16 DP plans from 0.3 m/s head away from a goal 0.9 m east).
    pub rest_share: f64,
    /// Probability per step (not at a target draw) that the point is stopped on its way, the
    /// same way (the segment ends there; the next one, to the same target, starts at rest).
    /// Not D4RL (default 0). Why: the filter brakes the robot anywhere on its route, e.g. just
    /// before the turn into a dead end, and the planner must then go on towards the goal.
    pub stop_rate: f64,
    pub seed: u64,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            steps: 1_000_000,
            noise_std: 0.0,
            timeout: None,
            solve_thresh: 0.1,
            waypoint_jitter: 0.2,
            target_jitter: 0.1,
            rest_share: 0.0,
            stop_rate: 0.0,
            seed: 0,
        }
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), MazeError> {
        check_range("steps", self.steps as f64, 1.0, 1e8)?;
        check_range("noise_std", self.noise_std, 0.0, 10.0)?;
        if let Some(t) = self.timeout {
            check_range("timeout", t as f64, 1.0, 1e7)?;
        }
        check_range("solve_thresh", self.solve_thresh, 1e-3, 0.5)?;
        check_range("waypoint_jitter", self.waypoint_jitter, 0.0, 0.3)?;
        check_range("target_jitter", self.target_jitter, 0.0, 0.3)?;
        check_range("rest_share", self.rest_share, 0.0, 1.0)?;
        check_range("stop_rate", self.stop_rate, 0.0, 0.5)
    }
}

/// What the generator did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunStats {
    pub steps: usize,
    /// Targets reached (the controller reported arrival).
    pub arrivals: usize,
    /// Targets re-drawn after `timeout` steps without arrival.
    pub timeouts: usize,
    /// Steps that would have touched a wall (ended at rest instead).
    pub contacts: usize,
    /// Distinct target cells drawn.
    pub target_cells: usize,
    /// Stops before a new target ([`RunConfig::rest_share`]) and on the way
    /// ([`RunConfig::stop_rate`]).
    #[serde(default)]
    pub rests: usize,
}

/// One long run, every array row-major with one row per env step (n = `len()`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Run {
    /// n × 2: position (m) before the step.
    pub qpos: Vec<f32>,
    /// n × 2: velocity (m/s) before the step (as observed, before the env's ±5 clip).
    pub qvel: Vec<f32>,
    /// n × 2: the action taken, in [−1, 1].
    pub actions: Vec<f32>,
    /// n × 2: the env's target (m) while the step was taken.
    pub goals: Vec<f32>,
    /// n: 1 where the step ended its goal segment (arrival or timeout), else 0.
    pub terminals: Vec<u8>,
    pub stats: RunStats,
}

impl Run {
    pub fn len(&self) -> usize {
        self.terminals.len()
    }
    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }
    /// The observation (x, y, vx, vy) before step `t`.
    pub fn obs(&self, t: usize) -> [f32; 4] {
        [
            self.qpos[2 * t],
            self.qpos[2 * t + 1],
            self.qvel[2 * t],
            self.qvel[2 * t + 1],
        ]
    }
    /// Checks that every array has the run's length.
    pub fn validate(&self) -> Result<(), MazeError> {
        let n = self.len();
        for (field, v) in [
            ("qpos", &self.qpos),
            ("qvel", &self.qvel),
            ("actions", &self.actions),
            ("goals", &self.goals),
        ] {
            if v.len() != 2 * n {
                return Err(MazeError::Length {
                    field,
                    expected: 2 * n,
                    got: v.len(),
                });
            }
        }
        Ok(())
    }
}

/// D4RL's waypoint controller (p gain 10, d gain −1, actions clipped to ±1).
#[derive(Debug, Clone)]
pub struct D4rlController {
    target_cell: Option<(usize, usize)>,
    waypoints: Vec<[f64; 2]>,
    next: usize,
    prev_loc: [f64; 2],
    solve_thresh: f64,
    waypoint_jitter: f64,
}

/// D4RL's proportional and derivative gains.
pub const P_GAIN: f64 = 10.0;
pub const D_GAIN: f64 = -1.0;

impl D4rlController {
    pub fn new(solve_thresh: f64, waypoint_jitter: f64) -> Self {
        Self {
            target_cell: None,
            waypoints: Vec::new(),
            next: 0,
            prev_loc: [0.0; 2],
            solve_thresh,
            waypoint_jitter,
        }
    }

    /// The current waypoints (m): cell path after the start cell, the target cell's centre last.
    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    fn plan(
        &mut self,
        maze: &Maze,
        from: [f64; 2],
        to: (usize, usize),
        rng: &mut ChaCha8Rng,
    ) -> Result<(), MazeError> {
        let start = free_cell_of(maze, from)?;
        let dist = maze.cell_distances(to);
        let mut here = start;
        let mut waypoints = Vec::new();
        while here != to {
            let d = dist[here.0 * maze.cols + here.1].ok_or_else(|| {
                MazeError::Other(format!("no cell path from {start:?} to {to:?}"))
            })?;
            here = maze
                .neighbours(here)
                .into_iter()
                .find(|n| dist[n.0 * maze.cols + n.1] == Some(d - 1))
                .ok_or_else(|| MazeError::Other(format!("broken distance field at {here:?}")))?;
            let c = Maze::cell_center(here);
            waypoints.push(if here == to {
                c
            } else {
                let j = self.waypoint_jitter;
                let (dx, dy) = if j > 0.0 {
                    (rng.random_range(0.0..j), rng.random_range(0.0..j))
                } else {
                    (0.0, 0.0)
                };
                [c[0] - dx, c[1] - dy]
            });
        }
        if waypoints.is_empty() {
            waypoints.push(Maze::cell_center(to));
        }
        self.waypoints = waypoints;
        self.next = 0;
        self.prev_loc = Maze::cell_center(start);
        self.target_cell = Some(to);
        Ok(())
    }

    /// The action (clipped to ±1) and whether the target's cell is reached. Re-plans when the
    /// target lies in another cell than the one planned for.
    pub fn action(
        &mut self,
        maze: &Maze,
        s: &State,
        target: [f64; 2],
        rng: &mut ChaCha8Rng,
    ) -> Result<([f64; 2], bool), MazeError> {
        let cell = free_cell_of(maze, target)?;
        if self.target_cell != Some(cell) {
            self.plan(maze, s.pos, cell, rng)?;
        }
        let goal = Maze::cell_center(cell);
        let dist = (s.pos[0] - goal[0]).hypot(s.pos[1] - goal[1]);
        let moved = (self.prev_loc[0] - s.pos[0]).hypot(self.prev_loc[1] - s.pos[1]);
        let solved = dist < self.solve_thresh && moved < self.solve_thresh;
        let w = if solved {
            goal
        } else {
            self.waypoints[self.next]
        };
        let mut u = [0.0; 2];
        for i in 0..2 {
            u[i] = (P_GAIN * (w[i] - s.pos[i]) + D_GAIN * s.vel[i]).clamp(-1.0, 1.0);
        }
        let to_w = (s.pos[0] - w[0]).hypot(s.pos[1] - w[1]);
        if !solved
            && to_w < self.solve_thresh
            && moved < self.solve_thresh
            && self.next + 1 < self.waypoints.len()
        {
            self.next += 1;
        }
        self.prev_loc = s.pos;
        Ok((u, solved))
    }
}

/// The free cell containing `p` (an error outside the free space).
fn free_cell_of(maze: &Maze, p: [f64; 2]) -> Result<(usize, usize), MazeError> {
    let (r, c) = Maze::cell_of(p);
    if r < 0 || c < 0 || maze.is_wall(r as usize, c as usize) {
        return Err(MazeError::Other(format!(
            "point {p:?} is not in a free cell of maze {}",
            maze.name
        )));
    }
    Ok((r as usize, c as usize))
}

fn jittered(rng: &mut ChaCha8Rng, cell: (usize, usize), j: f64) -> [f64; 2] {
    let c = Maze::cell_center(cell);
    if j == 0.0 {
        return c;
    }
    [
        c[0] + rng.random_range(-j..j),
        c[1] + rng.random_range(-j..j),
    ]
}

/// Runs the generator on `maze`.
pub fn generate_run(maze: &Maze, config: &RunConfig) -> Result<Run, MazeError> {
    config.validate()?;
    let walls = Walls::new(maze, 0.0)?;
    let timeout = config.timeout.unwrap_or(maze.max_steps).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let noise = Normal::new(0.0, config.noise_std.max(1e-12))
        .map_err(|e| MazeError::Other(format!("noise_std: {e}")))?;
    let vel0 = Normal::new(0.0, 0.1).map_err(|e| MazeError::Other(e.to_string()))?;
    let cells = maze.free_cells();
    let draw = |rng: &mut ChaCha8Rng| {
        let cell = cells[rng.random_range(0..cells.len())];
        jittered(rng, cell, config.target_jitter)
    };

    let n = config.steps;
    let mut run = Run {
        qpos: Vec::with_capacity(2 * n),
        qvel: Vec::with_capacity(2 * n),
        actions: Vec::with_capacity(2 * n),
        goals: Vec::with_capacity(2 * n),
        terminals: Vec::with_capacity(n),
        stats: RunStats::default(),
    };
    let mut state = State {
        pos: draw(&mut rng),
        vel: [vel0.sample(&mut rng), vel0.sample(&mut rng)],
    };
    let mut target = draw(&mut rng);
    let mut target_cells = std::collections::BTreeSet::new();
    target_cells.insert(free_cell_of(maze, target)?);
    let mut ctrl = D4rlController::new(config.solve_thresh, config.waypoint_jitter);
    let mut ts = 0usize;
    // A stop is due: the next recorded step holds at rest (see `RunConfig::rest_share`).
    let mut stop = false;
    for _ in 0..n {
        if stop {
            stop = false;
            state = State::at_rest(state.pos);
            run.qpos.extend([state.pos[0] as f32, state.pos[1] as f32]);
            run.qvel.extend([0.0, 0.0]);
            run.actions.extend([0.0, 0.0]);
            run.goals.extend([target[0] as f32, target[1] as f32]);
            run.terminals.push(1);
            run.stats.rests += 1;
            continue;
        }
        let (mut u, arrived) = ctrl.action(maze, &state, target, &mut rng)?;
        if config.noise_std > 0.0 {
            for v in &mut u {
                *v += noise.sample(&mut rng);
            }
        }
        for v in &mut u {
            *v = v.clamp(-1.0, 1.0);
        }
        let done = arrived || ts >= timeout;
        // A stop on the way (same target after it), drawn only when they are on.
        let halt = !done && config.stop_rate > 0.0 && rng.random_bool(config.stop_rate);
        run.qpos.extend([state.pos[0] as f32, state.pos[1] as f32]);
        run.qvel.extend([state.vel[0] as f32, state.vel[1] as f32]);
        run.actions.extend([u[0] as f32, u[1] as f32]);
        run.goals.extend([target[0] as f32, target[1] as f32]);
        run.terminals.push(u8::from(done || halt));
        stop |= halt;
        let mut next = step(&state, u);
        if walls.segment_hits(state.pos, next.pos, RADIUS) {
            run.stats.contacts += 1;
            next = State::at_rest(state.pos);
        }
        state = next;
        ts += 1;
        if done {
            if arrived {
                run.stats.arrivals += 1;
            } else {
                run.stats.timeouts += 1;
            }
            target = draw(&mut rng);
            target_cells.insert(free_cell_of(maze, target)?);
            ts = 0;
            // Drawn only when stops are on, so the D4RL default stream is unchanged.
            stop = config.rest_share > 0.0 && rng.random_bool(config.rest_share);
        }
    }
    run.stats.steps = n;
    run.stats.target_cells = target_cells.len();
    Ok(run)
}

/// Training rows of the Diffusion Policy layout cut from `run` (see the module docs):
/// cond n × 12, x n × 64.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Windows {
    /// n × DP_COND_DIM: (obs_{t−1}, obs_t, target_x, target_y, 0, 0), raw units.
    pub cond: Vec<f32>,
    /// n × X_DIM: a_t … a_{t+31}, (ux, uy) interleaved.
    pub x: Vec<f32>,
}

impl Windows {
    pub fn len(&self) -> usize {
        self.x.len() / X_DIM
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// Cuts the training windows from `run` (Diffusion Policy layout).
pub fn windows(run: &Run) -> Result<Windows, MazeError> {
    run.validate()?;
    let n = run.len();
    let mut out = Windows::default();
    let mut seg_start = 0usize;
    for end in 0..n {
        if run.terminals[end] == 0 && end + 1 < n {
            continue;
        }
        // Segment seg_start..=end; starts whose first DP_EXEC_STEPS actions lie inside it.
        let last_start = (end + 1).checked_sub(DP_EXEC_STEPS);
        if let Some(last_start) = last_start {
            for t in seg_start..=last_start {
                let prev = run.obs(t.saturating_sub(1));
                let now = run.obs(t);
                let mut c = [0.0f32; DP_COND_DIM];
                c[..4].copy_from_slice(&prev);
                c[4..8].copy_from_slice(&now);
                c[8] = run.goals[2 * t];
                c[9] = run.goals[2 * t + 1];
                out.cond.extend_from_slice(&c);
                for j in 0..HORIZON {
                    let a = (t + j).min(end);
                    out.x.extend_from_slice(&run.actions[2 * a..2 * a + 2]);
                }
            }
        }
        seg_start = end + 1;
    }
    debug_assert_eq!(out.cond.len() / DP_COND_DIM, out.len());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn large() -> Maze {
        match Maze::builtin("large") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_controller_reaches_goal_cells_without_touching_walls() {
        let m = large();
        let cfg = RunConfig {
            steps: 60_000,
            ..RunConfig::default()
        };
        let run = generate_run(&m, &cfg).expect("run");
        let s = &run.stats;
        println!("{s:?}");
        assert_eq!(run.len(), 60_000);
        // Every target reached, none timed out; ~1 arrival per 150–300 steps on the large maze.
        assert!(s.arrivals >= 150, "{s:?}");
        assert_eq!(s.timeouts, 0, "{s:?}");
        assert!(s.target_cells >= 25, "{s:?}");
        // No contact: every recorded step's swept disc stays clear of the unpadded walls.
        assert_eq!(s.contacts, 0, "{s:?}");
        let walls = Walls::new(&m, 0.0).expect("walls");
        for t in 0..run.len() - 1 {
            let (a, b) = (run.obs(t), run.obs(t + 1));
            assert!(
                !walls.segment_hits(
                    [a[0] as f64, a[1] as f64],
                    [b[0] as f64, b[1] as f64],
                    RADIUS
                ),
                "step {t} touches a wall"
            );
        }
        // Arrival: within 0.1 m of the centre of the target's cell, at a standstill-ish speed;
        // the next step has a new target.
        for t in (0..run.len() - 1).filter(|&t| run.terminals[t] == 1) {
            let (p, g) = (run.obs(t), &run.goals[2 * t..2 * t + 2]);
            let c = Maze::cell_center(free_cell_of(&m, [g[0] as f64, g[1] as f64]).expect("cell"));
            assert!(
                ((p[0] as f64 - c[0]).hypot(p[1] as f64 - c[1])) < 0.1,
                "t {t}: {p:?} vs {c:?}"
            );
            assert_ne!(
                &run.goals[2 * t..2 * t + 2],
                &run.goals[2 * t + 2..2 * t + 4]
            );
        }
        // The recorded actions drive the recorded states (no hidden resets).
        for t in 0..run.len() - 1 {
            let a = run.obs(t);
            let s0 = State {
                pos: [a[0] as f64, a[1] as f64],
                vel: [a[2] as f64, a[3] as f64],
            };
            let s1 = step(
                &s0,
                [run.actions[2 * t] as f64, run.actions[2 * t + 1] as f64],
            );
            let b = run.obs(t + 1);
            assert!(
                (s1.pos[0] as f32 - b[0]).abs() < 1e-4 && (s1.pos[1] as f32 - b[1]).abs() < 1e-4
            );
        }
    }

    #[test]
    fn a_short_timeout_redraws_targets_and_noise_stays_in_bounds() {
        let m = large();
        let cfg = RunConfig {
            steps: 5_000,
            timeout: Some(20),
            noise_std: 0.5,
            seed: 3,
            ..RunConfig::default()
        };
        let run = generate_run(&m, &cfg).expect("run");
        assert!(run.stats.timeouts >= 100, "{:?}", run.stats);
        assert!(run.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
        // Same seed, same run.
        assert_eq!(generate_run(&m, &cfg).expect("run"), run);
    }

    #[test]
    fn stops_start_segments_at_rest_and_leave_the_default_stream_alone() {
        let m = large();
        let base = RunConfig {
            steps: 30_000,
            seed: 5,
            ..RunConfig::default()
        };
        let plain = generate_run(&m, &base).expect("run");
        assert_eq!(plain.stats.rests, 0);
        let cfg = RunConfig {
            rest_share: 0.5,
            ..base
        };
        let run = generate_run(&m, &cfg).expect("run");
        let s = &run.stats;
        let draws = s.arrivals + s.timeouts;
        // About half the target draws stop first (binomial, 4 σ).
        let sd = (draws as f64 * 0.25).sqrt();
        assert!(
            (s.rests as f64 - 0.5 * draws as f64).abs() < 4.0 * sd,
            "{s:?}"
        );
        assert_eq!(s.contacts, 0, "{s:?}");
        // Up to the first target draw both runs are the same stream.
        let first = plain
            .terminals
            .iter()
            .position(|&t| t == 1)
            .expect("an arrival");
        assert_eq!(run.qpos[..2 * (first + 1)], plain.qpos[..2 * (first + 1)]);
        // A stop is a one-step segment at rest with a zero action, at the position the point
        // reached, and the next step starts there at rest.
        let w = windows(&run).expect("windows");
        let mut stops = 0;
        for t in 1..run.len() {
            // (A target drawn in the point's own cell is reached at once, also from rest: such a
            // step is terminal at rest too, but pushes.)
            let is_stop = run.terminals[t - 1] == 1
                && run.terminals[t] == 1
                && run.qvel[2 * t..2 * t + 2] == [0.0, 0.0]
                && run.actions[2 * t..2 * t + 2] == [0.0, 0.0];
            if !is_stop {
                continue;
            }
            stops += 1;
            // Where the previous (arrival) step took the point.
            let o = run.obs(t - 1);
            let before = State {
                pos: [o[0] as f64, o[1] as f64],
                vel: [o[2] as f64, o[3] as f64],
            };
            let a = [run.actions[2 * t - 2] as f64, run.actions[2 * t - 1] as f64];
            let reached = step(&before, a).pos;
            let at = [run.qpos[2 * t] as f64, run.qpos[2 * t + 1] as f64];
            assert!(
                (at[0] - reached[0]).hypot(at[1] - reached[1]) < 1e-4,
                "step {t}"
            );
            if t + 1 < run.len() {
                assert_eq!(run.obs(t + 1), run.obs(t), "step {t}");
            }
        }
        assert_eq!(stops, s.rests, "{s:?}");
        // Training windows now include departures from rest: both frames at rest, and the
        // first action pushes (|u| > 0.5) — a plan that leaves.
        let from_rest: Vec<_> = (0..w.len())
            .filter(|&i| {
                let c = &w.cond[i * DP_COND_DIM..(i + 1) * DP_COND_DIM];
                c[2..4] == [0.0, 0.0] && c[6..8] == [0.0, 0.0] && c[..2] == c[4..6]
            })
            .collect();
        assert!(
            from_rest.len() >= s.rests / 2,
            "{} of {s:?}",
            from_rest.len()
        );
        assert!(from_rest.iter().all(|&i| {
            let a = &w.x[i * X_DIM..i * X_DIM + 2];
            a[0].hypot(a[1]) > 0.5
        }));
        assert!(
            generate_run(
                &m,
                &RunConfig {
                    rest_share: 1.5,
                    ..base
                }
            )
            .is_err()
        );
    }

    #[test]
    fn stops_on_the_way_keep_the_target_and_restart_from_rest() {
        let m = large();
        let cfg = RunConfig {
            steps: 30_000,
            stop_rate: 0.01,
            seed: 6,
            ..RunConfig::default()
        };
        let run = generate_run(&m, &cfg).expect("run");
        let s = &run.stats;
        assert_eq!(s.contacts, 0, "{s:?}");
        // ~1 % of the moving steps (binomial, 4 σ).
        let moving = (s.steps - s.rests) as f64;
        assert!(
            (s.rests as f64 - 0.01 * moving).abs() < 4.0 * (0.01 * moving).sqrt(),
            "{s:?}"
        );
        let mut same_target = 0;
        for t in 1..run.len() - 1 {
            let stop = run.terminals[t] == 1
                && run.qvel[2 * t..2 * t + 2] == [0.0, 0.0]
                && run.actions[2 * t..2 * t + 2] == [0.0, 0.0];
            if stop && run.goals[2 * t - 2..2 * t] == run.goals[2 * t..2 * t + 2] {
                same_target += 1;
                assert_eq!(run.obs(t + 1), run.obs(t), "step {t}");
                assert_eq!(run.goals[2 * t..2 * t + 2], run.goals[2 * t + 2..2 * t + 4]);
            }
        }
        assert!(
            same_target as f64 >= 0.9 * s.rests as f64,
            "{same_target} of {s:?}"
        );
        // Every target is still reached.
        assert_eq!(s.timeouts, 0, "{s:?}");
        assert!(
            generate_run(
                &m,
                &RunConfig {
                    stop_rate: 0.6,
                    ..cfg
                }
            )
            .is_err()
        );
    }

    #[test]
    fn windows_follow_segments_with_edge_padding() {
        // A hand-made run: segment 0..=19 (terminal at 19), segment 20..=29 (too short for a
        // 16-action head), segment 30..=59 (the run's end).
        let n = 60;
        let mut run = Run {
            terminals: vec![0; n],
            ..Run::default()
        };
        for t in 0..n {
            run.qpos.extend([t as f32, 0.5]);
            run.qvel.extend([0.0, 1.0]);
            run.actions.extend([t as f32 / 100.0, -(t as f32) / 100.0]);
            let g = if t < 20 {
                1.0
            } else if t < 30 {
                2.0
            } else {
                3.0
            };
            run.goals.extend([g, g + 0.5]);
        }
        run.terminals[19] = 1;
        run.terminals[29] = 1;
        let w = windows(&run).expect("windows");
        // Starts 0..=4 and 30..=44.
        assert_eq!(w.len(), 5 + 15);
        assert_eq!(w.cond.len(), w.len() * DP_COND_DIM);
        // Row 0: obs_{−1} = obs_0, goal (1, 1.5, 0, 0).
        assert_eq!(
            &w.cond[..DP_COND_DIM],
            &[0.0, 0.5, 0.0, 1.0, 0.0, 0.5, 0.0, 1.0, 1.0, 1.5, 0.0, 0.0]
        );
        // Row 4 (t = 4): actions 4..=19, then a_19 repeated.
        let r4 = &w.x[4 * X_DIM..5 * X_DIM];
        assert_eq!(r4[0], 0.04);
        assert_eq!(r4[2 * 15], 0.19);
        assert!(r4[2 * 16..].chunks(2).all(|a| a == [0.19, -0.19]));
        // Row 5 is t = 30 with the previous observation from step 29 and the third goal.
        let c5 = &w.cond[5 * DP_COND_DIM..6 * DP_COND_DIM];
        assert_eq!((c5[0], c5[4], c5[8]), (29.0, 30.0, 3.0));
    }
}
