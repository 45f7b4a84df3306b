//! The maze safety filter as plain data, for a potential evaluator in another process: the maze
//! as layout rows, the padding, the filter's settings and the state the plan starts from. The sim
//! wraps it in its versioned service context (`jm2d_sim::service_ctx::SimContext::Maze`); this
//! crate knows nothing about IPC.

use jm2d_shared::{Potential, PotentialError};
use serde::{Deserialize, Serialize};

use crate::filter::{K_DIM, X_DIM};
use crate::{ActionScale, FilterConfig, Maze, SafetyFilter, State, Walls};

/// Everything the maze safety filter needs, in plain data (the maze as layout rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MazeContext {
    pub name: String,
    pub max_steps: usize,
    /// Layout rows, top to bottom: `#` wall, `O` free, `G` goal (D4RL notation).
    pub rows: Vec<String>,
    /// Wall padding w (test-time constraint).
    pub padding: f64,
    pub config: FilterConfig,
    pub scale: ActionScale,
    /// The state the plan starts from (x, y; vx, vy).
    pub pos: [f64; 2],
    pub vel: [f64; 2],
}

/// Layout rows of `maze` in its own notation.
pub fn layout_rows(maze: &Maze) -> Vec<String> {
    (0..maze.rows)
        .map(|r| {
            (0..maze.cols)
                .map(|c| {
                    if maze.is_wall(r, c) {
                        '#'
                    } else if (r, c) == maze.goal_cell {
                        'G'
                    } else {
                        'O'
                    }
                })
                .collect()
        })
        .collect()
}

impl MazeContext {
    pub fn new(maze: &Maze, filter: &SafetyFilter, state: State) -> Self {
        Self {
            name: maze.name.clone(),
            max_steps: maze.max_steps,
            rows: layout_rows(maze),
            padding: filter.walls.padding,
            config: filter.config.clone(),
            scale: filter.scale.clone(),
            pos: state.pos,
            vel: state.vel,
        }
    }

    /// Rebuilds the filter; a malformed context is a [`PotentialError::Context`] naming the part.
    pub fn potential(self) -> Result<OwnedMazePotential, PotentialError> {
        let ctx = |what: &str, e: &dyn std::fmt::Display| {
            PotentialError::Context(format!("maze {what}: {e}"))
        };
        let rows: Vec<&str> = self.rows.iter().map(String::as_str).collect();
        let maze =
            Maze::from_rows(&self.name, self.max_steps, &rows).map_err(|e| ctx("layout", &e))?;
        let walls = Walls::new(&maze, self.padding).map_err(|e| ctx("padding", &e))?;
        let filter = SafetyFilter::new(walls, self.config, self.scale)
            .map_err(|e| ctx("filter config", &e))?;
        Ok(OwnedMazePotential {
            filter,
            state: State {
                pos: self.pos,
                vel: self.vel,
            },
        })
    }
}

/// The maze potential owning its filter (what an evaluator process holds per request).
#[derive(Debug)]
pub struct OwnedMazePotential {
    pub filter: SafetyFilter,
    pub state: State,
}

impl Potential for OwnedMazePotential {
    fn x_dim(&self) -> usize {
        X_DIM
    }
    fn k_dim(&self) -> usize {
        K_DIM
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        self.filter
            .potential(self.state)
            .log_weights(xs, nx, ks, nk, out)
    }
}
