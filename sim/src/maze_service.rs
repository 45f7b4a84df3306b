//! PointMaze through the JM2D service: the safety filter travels as a [`MazeContext`] in the
//! request and an evaluator process rebuilds it; [`ServiceSource`] is a maze [`PlanSource`] that
//! asks the service for JM2D plans, interchangeable with the in-process sources.

use std::time::{Duration, Instant};

use jm2d_client::{Client, PlanOrder};
use jm2d_maze::controller::{PlanQuery, PlanSource, Proposal};
use jm2d_maze::filter::{K_DIM, X_DIM};
use jm2d_maze::{
    ActionScale, Affine, FilterConfig, Maze, MazeError, PlanLayout, SafetyFilter, State, Walls,
};
use jm2d_shared::{Jm2dConfig, PlanRequest, Potential, PotentialError};
use serde::{Deserialize, Serialize};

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

/// JM2D plans from the service, for the maze closed loop. Connects on first use, so one can be
/// made per episode inside worker threads.
#[derive(Debug)]
pub struct ServiceSource {
    /// Instance name of the running service.
    pub service: String,
    pub client: Option<Client>,
    pub maze: Maze,
    /// The planner's condition normalisation (raw → [−1, 1]).
    pub cond: Affine,
    /// The planner's row layout (which condition it reads).
    pub layout: PlanLayout,
    pub config: Jm2dConfig,
    /// Time allowed per plan.
    pub timeout: Duration,
}

impl ServiceSource {
    /// A source for the service `service` (not connected yet).
    pub fn new(
        service: &str,
        maze: Maze,
        cond: Affine,
        layout: PlanLayout,
        config: Jm2dConfig,
        timeout: Duration,
    ) -> Self {
        Self {
            service: service.into(),
            client: None,
            maze,
            cond,
            layout,
            config,
            timeout,
        }
    }
}

impl PlanSource for ServiceSource {
    fn name(&self) -> &str {
        "jm2d"
    }
    fn filtered(&self) -> bool {
        true
    }
    fn propose(&mut self, q: &PlanQuery<'_>) -> Result<Proposal, MazeError> {
        let err = |e: &dyn std::fmt::Display| MazeError::Other(format!("jm2d via service: {e}"));
        let context = crate::service_ctx::SimContext::Maze(Box::new(MazeContext::new(
            &self.maze, q.filter, q.state,
        )));
        let order = PlanOrder {
            request: PlanRequest {
                seed: q.seed,
                particles: 1,
                cond: self.cond.normalise(&self.layout.condition(&q.cond)),
            },
            config: Some(self.config.clone()),
            k_dim: K_DIM,
            context: context.encode().map_err(|e| err(&e))?,
            deadline_unix_ms: None,
        };
        if self.client.is_none() {
            self.client = Some(Client::connect(&self.service).map_err(|e| err(&e))?);
        }
        let client = self.client.as_mut().ok_or_else(|| err(&"not connected"))?;
        let plan = client
            .plan(order, Instant::now() + self.timeout)
            .map_err(|e| err(&e))?;
        let actions = q.filter.scale.actions(&plan.x[..X_DIM]);
        let k = q
            .filter
            .config
            .variant
            .k_from_norm([plan.k[0] as f64, plan.k[1] as f64]);
        Ok(Proposal {
            actions,
            k: Some(k),
        })
    }
}
