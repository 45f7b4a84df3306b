//! PointMaze through the JM2D service: the safety filter travels as a `MazeContext` in the
//! request and an evaluator process rebuilds it; [`ServiceSource`] is a maze [`PlanSource`] that
//! asks the service for JM2D plans, interchangeable with the in-process sources.

use std::time::{Duration, Instant};

use jm2d_client::{Client, PlanOrder};
use jm2d_maze::context::MazeContext;
use jm2d_maze::controller::{PlanQuery, PlanSource, Proposal};
use jm2d_maze::filter::{K_DIM, X_DIM};
use jm2d_maze::{Affine, Maze, MazeError, PlanLayout};
use jm2d_shared::{Jm2dConfig, PlanRequest};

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
            config: Some(jm2d_maze::methods::with_backup_box(&self.config, q.filter)),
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
            .k_box()
            .k_from_norm([plan.k[0] as f64, plan.k[1] as f64]);
        Ok(Proposal {
            actions,
            k: Some(k),
        })
    }
}
