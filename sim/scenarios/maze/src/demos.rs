//! Demonstrations (D4RL maze2d generator, DESIGN §5): a waypoint controller on the cell graph,
//! u = clip(10 (waypoint − pos) − 1·vel + noise), noise ~ N(0, σ²) with σ = 0.5, run as one
//! continuous stream in which a new random goal is drawn whenever the current one is reached.
//!
//! Routes are drawn uniformly among the simple paths within `route_slack` cells of the shortest
//! (tie-breaks included), so where the maze has a loop the demonstrations go both ways.
//!
//! The plant has no contact model (D4RL's MuJoCo walls push back); a demo step that would touch an
//! unpadded wall is replaced by stopping in place (position kept, velocity zeroed), counted in
//! [`DemoStats::contacts`].
//!
//! Dataset rows: condition = (obs_{t−1}, obs_t, goal) ∈ R^10 (obs = x, y, vx, vy), target = the
//! next 32 actions a_t … a_{t+31} ∈ R^64, for every t of a goal segment up to the step the goal is
//! reached. After reaching a goal the controller keeps holding it for 32 steps before the next
//! goal, so every window's 32 actions belong to one goal.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::dynamics::{RADIUS, SUCCESS_RADIUS, State, step};
use crate::error::{MazeError, check_range};
use crate::filter::{HORIZON, X_DIM};
use crate::geometry::Walls;
use crate::layout::Maze;
use crate::routes::near_shortest_routes;

/// Width of a condition row.
pub const COND_DIM: usize = 10;

/// Settings of the demonstration generator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoConfig {
    /// Env steps of the continuous stream.
    pub steps: usize,
    /// Standard deviation of the Gaussian action noise.
    pub noise_std: f64,
    /// Routes within this many cells of the shortest are drawn uniformly.
    pub route_slack: usize,
    /// Share of goals placed at the layout's `G` cell (the evaluation goal); the rest are
    /// uniform over free cells.
    pub goal_g_share: f64,
    /// Uniform offset of goals and start from cell centres (D4RL: ±0.1).
    pub goal_jitter: f64,
    /// Switch to the next waypoint within this distance of it (m).
    pub waypoint_tolerance: f64,
    /// Instead of one continuous stream with random goals: episodes that each start at rest at
    /// a random free cell (not the goal cell) and go to the layout's `G` cell (the evaluation
    /// task; `goal_g_share` is then unused).
    pub fixed_goal: bool,
    pub seed: u64,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            steps: 200_000,
            noise_std: 0.5,
            route_slack: 2,
            goal_g_share: 0.5,
            goal_jitter: 0.1,
            waypoint_tolerance: 0.1,
            fixed_goal: false,
            seed: 0,
        }
    }
}

impl DemoConfig {
    pub fn validate(&self) -> Result<(), MazeError> {
        check_range("steps", self.steps as f64, 1.0, 1e8)?;
        check_range("noise_std", self.noise_std, 0.0, 10.0)?;
        check_range("route_slack", self.route_slack as f64, 0.0, 20.0)?;
        check_range("goal_g_share", self.goal_g_share, 0.0, 1.0)?;
        check_range("goal_jitter", self.goal_jitter, 0.0, 0.3)?;
        check_range("waypoint_tolerance", self.waypoint_tolerance, 1e-3, 0.5)
    }
}

/// What the generator did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DemoStats {
    pub steps: usize,
    pub goals_reached: usize,
    pub contacts: usize,
    /// Distinct routes taken (as cell sequences) towards the `G` cell from the loop's cells, a
    /// sign of multimodality.
    pub distinct_routes: usize,
}

/// Rows of (condition, next 32 actions) in raw units.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DemoData {
    /// n × COND_DIM.
    pub cond: Vec<f32>,
    /// n × X_DIM.
    pub x: Vec<f32>,
    pub stats: DemoStats,
}

impl DemoData {
    pub fn len(&self) -> usize {
        self.x.len() / X_DIM
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// The D4RL waypoint controller (p gain 10, d gain −1) following a route of cell centres to a goal.
#[derive(Debug, Clone)]
pub struct WaypointController {
    waypoints: Vec<[f64; 2]>,
    next: usize,
    tolerance: f64,
}

impl WaypointController {
    /// Follows the cells of `route` after the first (the agent's current cell), then `goal`.
    pub fn new(route: &[(usize, usize)], goal: [f64; 2], tolerance: f64) -> Self {
        let mut waypoints: Vec<[f64; 2]> = route
            .iter()
            .skip(1)
            .take(route.len().saturating_sub(2))
            .map(|&c| Maze::cell_center(c))
            .collect();
        waypoints.push(goal);
        Self {
            waypoints,
            next: 0,
            tolerance,
        }
    }

    /// Noise-free action from `s` (clipped to [−1, 1]).
    pub fn action(&mut self, s: &State) -> [f64; 2] {
        while self.next + 1 < self.waypoints.len() {
            let w = self.waypoints[self.next];
            if (w[0] - s.pos[0]).hypot(w[1] - s.pos[1]) <= self.tolerance {
                self.next += 1;
            } else {
                break;
            }
        }
        let w = self.waypoints[self.next];
        let mut u = [0.0; 2];
        for i in 0..2 {
            u[i] = (10.0 * (w[i] - s.pos[i]) - s.vel[i]).clamp(-1.0, 1.0);
        }
        u
    }
}

fn jittered(rng: &mut ChaCha8Rng, cell: (usize, usize), jitter: f64) -> [f64; 2] {
    let c = Maze::cell_center(cell);
    if jitter == 0.0 {
        return c;
    }
    [
        c[0] + rng.random_range(-jitter..jitter),
        c[1] + rng.random_range(-jitter..jitter),
    ]
}

/// The condition row (obs_{t−1}, obs_t, goal).
pub fn condition(prev: &State, now: &State, goal: [f64; 2]) -> [f32; COND_DIM] {
    let (a, b) = (prev.obs(), now.obs());
    let mut c = [0.0f32; COND_DIM];
    for i in 0..4 {
        c[i] = a[i] as f32;
        c[4 + i] = b[i] as f32;
    }
    c[8] = goal[0] as f32;
    c[9] = goal[1] as f32;
    c
}

/// Runs the generator on `maze` and returns the dataset rows.
pub fn generate(maze: &Maze, config: &DemoConfig) -> Result<DemoData, MazeError> {
    config.validate()?;
    let walls = Walls::new(maze, 0.0)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let noise = Normal::new(0.0, config.noise_std.max(1e-12))
        .map_err(|e| MazeError::Other(format!("noise_std: {e}")))?;
    let cells = maze.free_cells();
    let mut data = DemoData::default();
    let mut routes_to_g = std::collections::BTreeSet::new();

    let start_cell = cells[rng.random_range(0..cells.len())];
    let mut state = State::at_rest(jittered(&mut rng, start_cell, config.goal_jitter));
    let mut prev = state;
    let mut steps = 0usize;
    while steps < config.steps {
        if config.fixed_goal {
            // A fresh episode: at rest in a random free cell other than G.
            let starts: Vec<_> = cells.iter().filter(|c| **c != maze.goal_cell).collect();
            if let Some(c) = starts.get(rng.random_range(0..starts.len().max(1))) {
                state = State::at_rest(jittered(&mut rng, **c, config.goal_jitter));
                prev = state;
            }
        }
        // A new goal: G with probability goal_g_share, else a uniform free cell, not the current one.
        let here = Maze::cell_of(state.pos);
        let here = (here.0.max(0) as usize, here.1.max(0) as usize);
        let goal_cell = if config.fixed_goal {
            maze.goal_cell
        } else {
            loop {
                let c = if rng.random_bool(config.goal_g_share) {
                    maze.goal_cell
                } else {
                    cells[rng.random_range(0..cells.len())]
                };
                if c != here || cells.len() == 1 {
                    break c;
                }
            }
        };
        let goal = if config.fixed_goal {
            maze.goal()
        } else {
            jittered(&mut rng, goal_cell, config.goal_jitter)
        };
        let routes = near_shortest_routes(maze, here, goal_cell, config.route_slack);
        if routes.is_empty() {
            return Err(MazeError::Other(format!(
                "no route from cell {here:?} to {goal_cell:?} (the agent left the free space?)"
            )));
        }
        let route = &routes[rng.random_range(0..routes.len())];
        if goal_cell == maze.goal_cell {
            routes_to_g.insert(route.clone());
        }
        let mut ctrl = WaypointController::new(route, goal, config.waypoint_tolerance);

        // Segment: run until the goal is reached (or a cap), then hold for HORIZON steps.
        let mut seg_states = Vec::new();
        let mut seg_prev = Vec::new();
        let mut seg_actions = Vec::new();
        let mut reached_at = None;
        let cap = 20 * maze.max_steps;
        while seg_actions.len() < cap {
            if reached_at.is_none()
                && (state.pos[0] - goal[0]).hypot(state.pos[1] - goal[1]) <= SUCCESS_RADIUS
            {
                reached_at = Some(seg_actions.len());
            }
            if let Some(r) = reached_at
                && seg_actions.len() >= r + HORIZON
            {
                break;
            }
            let mut u = ctrl.action(&state);
            for v in &mut u {
                *v = (*v + noise.sample(&mut rng)).clamp(-1.0, 1.0);
            }
            seg_prev.push(prev);
            seg_states.push(state);
            seg_actions.push(u);
            let mut next = step(&state, u);
            if walls.segment_hits(state.pos, next.pos, RADIUS) {
                data.stats.contacts += 1;
                next = State::at_rest(state.pos);
            }
            prev = state;
            state = next;
            steps += 1;
        }
        let Some(reached) = reached_at else {
            tracing::warn!(?goal_cell, "demo segment hit its step cap before the goal");
            continue;
        };
        data.stats.goals_reached += 1;
        for t in 0..=reached.min(seg_actions.len().saturating_sub(HORIZON)) {
            data.cond
                .extend_from_slice(&condition(&seg_prev[t], &seg_states[t], goal));
            for a in &seg_actions[t..t + HORIZON] {
                data.x.push(a[0] as f32);
                data.x.push(a[1] as f32);
            }
        }
    }
    data.stats.steps = steps;
    data.stats.distinct_routes = routes_to_g.len();
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demos_reach_goals_and_rows_are_consistent() {
        let m = match Maze::builtin("medium") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        let cfg = DemoConfig {
            steps: 20_000,
            ..DemoConfig::default()
        };
        let d = generate(&m, &cfg).expect("demos");
        assert!(d.stats.goals_reached > 50, "{:?}", d.stats);
        assert!(d.stats.distinct_routes >= 5, "{:?}", d.stats);
        assert_eq!(d.cond.len() / COND_DIM, d.len());
        assert!(d.x.iter().all(|v| (-1.0..=1.0).contains(v)));
        // The window's current observation is the state the first action was taken from, and the
        // previous observation one step before it: re-simulate row 0's first action.
        let c = &d.cond[..COND_DIM];
        let s = State {
            pos: [c[4] as f64, c[5] as f64],
            vel: [c[6] as f64, c[7] as f64],
        };
        let n = step(&s, [d.x[0] as f64, d.x[1] as f64]);
        let c1 = &d.cond[COND_DIM..2 * COND_DIM];
        assert!((n.pos[0] as f32 - c1[4]).abs() < 1e-5 && (n.pos[1] as f32 - c1[5]).abs() < 1e-5);
        assert_eq!(&c1[..4], &c[4..8]);
        println!("{:?}, {} rows", d.stats, d.len());
    }
}
