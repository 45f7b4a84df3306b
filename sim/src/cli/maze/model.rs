//! Loading the maze planner and building the safety filter that matches its normalisation.

use std::path::Path;

use anyhow::Context;
use jm2d_maze::filter::X_DIM;
use jm2d_maze::{ActionScale, Affine, FilterConfig, Maze, SafetyFilter, Walls};
use jm2d_network::{PlannerNet, load_denoiser};

/// The default shipped planner.
pub const DEFAULT_MODEL: &str = "models/maze.safetensors";

/// A loaded planner with its normalisations as the maze crate uses them.
#[derive(Debug)]
pub struct LoadedPlanner {
    pub model: PlannerNet,
    pub cond: Affine,
    pub actions: ActionScale,
}

impl LoadedPlanner {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let model = load_denoiser(path)
            .with_context(|| format!("loading the maze planner {}", path.display()))?;
        Self::from_model(model)
    }

    pub fn from_model(model: PlannerNet) -> anyhow::Result<Self> {
        let n = model.normalization();
        let cond = Affine::from_min_max(&n.cond.min, &n.cond.max)?;
        let actions = ActionScale::new(Affine::from_min_max(&n.x.min, &n.x.max)?)?;
        anyhow::ensure!(
            n.x.min.len() == X_DIM,
            "planner has x_dim {}, the maze needs {X_DIM}",
            n.x.min.len()
        );
        Ok(Self {
            model,
            cond,
            actions,
        })
    }

    /// The safety filter for `maze` padded by `padding`, using this planner's plan normalisation.
    pub fn filter(
        &self,
        maze: &Maze,
        padding: f64,
        config: FilterConfig,
    ) -> anyhow::Result<SafetyFilter> {
        Ok(SafetyFilter::new(
            Walls::new(maze, padding)?,
            config,
            self.actions.clone(),
        )?)
    }
}
