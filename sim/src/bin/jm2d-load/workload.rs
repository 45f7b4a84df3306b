//! The load's requests: PointMaze plans from a ring of start states, each with the safety filter
//! at that state as its context. Request k of controller c is a pure function of (seed, c, k), so
//! the parent re-plans any reply in-process from its indices alone.

use std::path::Path;

use anyhow::Context;
use jm2d_client::PlanOrder;
use jm2d_maze::context::MazeContext;
use jm2d_maze::demos::condition;
use jm2d_maze::experiment::episode_starts;
use jm2d_maze::filter::{K_DIM, X_DIM};
use jm2d_maze::{ActionScale, Affine, FilterConfig, Maze, PlanLayout, SafetyFilter, State, Walls};
use jm2d_network::PlannerNet;
use jm2d_shared::rng::derive_seed;
use jm2d_shared::{InProcessBackend, Jm2dConfig, Jm2dSampler, Plan, PlanRequest};
use jm2d_sim::service_ctx::SimContext;

use crate::Cli;

/// Distinct start states the requests cycle through.
const STATES: usize = 64;

pub struct Workload {
    pub planner: PlannerNet,
    pub maze: Maze,
    pub filter: SafetyFilter,
    pub cond: Affine,
    /// The planner's row layout (from its condition width).
    pub layout: PlanLayout,
    pub states: Vec<State>,
    pub config: Jm2dConfig,
    pub seed: u64,
}

impl Workload {
    pub fn new(cli: &Cli, model: &Path) -> anyhow::Result<Self> {
        let planner = jm2d_network::load_denoiser(model)
            .with_context(|| format!("loading the maze planner {}", model.display()))?;
        let n = planner.normalization();
        anyhow::ensure!(
            n.x.min.len() == X_DIM,
            "planner has x_dim {}, the maze needs {X_DIM}",
            n.x.min.len()
        );
        let layout = PlanLayout::from_cond_dim(n.cond.min.len()).with_context(|| {
            format!(
                "planner {} has a condition of width {}, no maze plan layout has it",
                model.display(),
                n.cond.min.len()
            )
        })?;
        let cond = Affine::from_min_max(&n.cond.min, &n.cond.max)?;
        let actions = ActionScale::new(Affine::from_min_max(&n.x.min, &n.x.max)?)?;
        let maze = Maze::load(&cli.maze).with_context(|| format!("loading maze {}", cli.maze))?;
        let filter = SafetyFilter::new(
            Walls::new(&maze, cli.padding)?,
            FilterConfig {
                exec_steps: layout.exec_steps(),
                ..FilterConfig::default()
            },
            actions,
        )?;
        let states = episode_starts(&maze, cli.seed, STATES)?;
        let config = Jm2dConfig {
            steps: cli.steps,
            n_chains: cli.n,
            n_k: cli.nk,
            ..Jm2dConfig::default()
        };
        config.validate()?;
        Ok(Self {
            planner,
            maze,
            filter,
            cond,
            layout,
            states,
            config,
            seed: cli.seed,
        })
    }

    fn state(&self, c: usize, k: usize) -> State {
        self.states[(c * 17 + k) % self.states.len()]
    }

    /// The plan request (seed, condition) of request `k` of controller `c`.
    pub fn request(&self, c: usize, k: usize) -> PlanRequest {
        let s = self.state(c, k);
        PlanRequest {
            seed: derive_seed(self.seed, ((c as u64) << 32) | k as u64),
            particles: 1,
            cond: self
                .cond
                .normalise(&self.layout.condition(&condition(&s, &s, self.maze.goal()))),
        }
    }

    /// The potential's context of request `k` of controller `c`.
    pub fn context(&self, c: usize, k: usize) -> SimContext {
        SimContext::Maze(Box::new(MazeContext::new(
            &self.maze,
            &self.filter,
            self.state(c, k),
        )))
    }

    /// The order a controller sends (the deadline is set by the caller).
    pub fn order(&self, c: usize, k: usize) -> anyhow::Result<PlanOrder> {
        Ok(PlanOrder {
            request: self.request(c, k),
            config: Some(self.config.clone()),
            k_dim: K_DIM,
            context: self.context(c, k).encode()?,
            deadline_unix_ms: None,
        })
    }

    /// The same request planned in-process.
    pub fn plan_in_process(&self, c: usize, k: usize) -> anyhow::Result<Plan> {
        let potential = self.context(c, k).potential()?;
        let backend =
            InProcessBackend::new(&self.planner, potential.as_ref(), self.config.chain_block);
        let mut sampler = Jm2dSampler::new(backend, self.config.clone())?;
        Ok(sampler.sample(&self.request(c, k))?)
    }
}
