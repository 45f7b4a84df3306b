//! Loading the maze planner and building the safety filter that matches its normalisation.
//!
//! A model file says which maze it was trained on and how its rows are laid out in its
//! `training` metadata (JSON keys `maze` and `plan_layout`, written by `jm2d-sim train maze`;
//! a file without `plan_layout` is [`PlanLayout::Legacy`], like the shipped umaze planner).

use std::path::{Path, PathBuf};

use anyhow::Context;
use jm2d_maze::filter::X_DIM;
use jm2d_maze::plan_layout::check_planner_maze;
use jm2d_maze::{ActionScale, Affine, FilterConfig, Maze, PlanLayout, SafetyFilter, Walls};
use jm2d_network::{PlannerNet, load_denoiser};

/// The default shipped planner (umaze, the quick demo's).
pub const DEFAULT_MODEL: &str = "models/maze.safetensors";
/// The large-maze planner (D4RL maze2d-large, Diffusion Policy layout).
pub const LARGE_MODEL: &str = "models/maze-large.safetensors";

/// The default planner file for `maze` (a built-in name or a scenario file's name).
pub fn default_model(maze: &str) -> &'static str {
    if maze == "large" {
        LARGE_MODEL
    } else {
        DEFAULT_MODEL
    }
}

/// `--maze` and `--model` of a command resolved: the maze, the planner file (`model`, else the
/// maze's default) and the planner, refused if it was trained on another maze.
pub fn load_maze_and_planner(
    maze: &str,
    model: Option<&Path>,
) -> anyhow::Result<(Maze, PathBuf, LoadedPlanner)> {
    let maze = Maze::load(maze)?;
    let path = model.map_or_else(
        || PathBuf::from(default_model(&maze.name)),
        Path::to_path_buf,
    );
    let planner = LoadedPlanner::load_for(&path, &maze)?;
    Ok((maze, path, planner))
}

/// A loaded planner with its normalisations as the maze crate uses them.
#[derive(Debug)]
pub struct LoadedPlanner {
    pub model: PlannerNet,
    pub cond: Affine,
    pub actions: ActionScale,
    /// The row layout it was trained with.
    pub layout: PlanLayout,
    /// The maze it was trained on (None: the file does not say).
    pub trained_maze: Option<String>,
}

/// The `training` metadata of a model file: (maze, plan layout).
fn training_info(path: &Path) -> anyhow::Result<(Option<String>, PlanLayout)> {
    let buf = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&buf)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let info = header.metadata().clone().unwrap_or_default();
    let Some(training) = info.get("training") else {
        return Ok((None, PlanLayout::Legacy));
    };
    let v: serde_json::Value = serde_json::from_str(training)
        .with_context(|| format!("{}: metadata `training` is not JSON", path.display()))?;
    let maze = v.get("maze").and_then(|m| m.as_str()).map(str::to_string);
    let layout = match v.get("plan_layout").and_then(|l| l.as_str()) {
        Some(l) => PlanLayout::parse(l).with_context(|| format!("{}", path.display()))?,
        None => PlanLayout::Legacy,
    };
    Ok((maze, layout))
}

impl LoadedPlanner {
    /// Loads a planner for `maze`, refusing one trained on another maze layout.
    pub fn load_for(path: &Path, maze: &Maze) -> anyhow::Result<Self> {
        anyhow::ensure!(
            path.exists(),
            "planner {} does not exist; `jm2d-sim maze demos --maze {}` then `jm2d-sim train maze --maze {} --out {}` makes one",
            path.display(),
            maze.name,
            maze.name,
            path.display()
        );
        let p = Self::load(path)?;
        check_planner_maze(p.trained_maze.as_deref(), &maze.name)
            .with_context(|| format!("planner {}", path.display()))?;
        Ok(p)
    }

    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let model = load_denoiser(path)
            .with_context(|| format!("loading the maze planner {}", path.display()))?;
        let (maze, layout) = training_info(path)?;
        let mut p = Self::from_model(model, layout)
            .with_context(|| format!("the maze planner {}", path.display()))?;
        p.trained_maze = maze;
        Ok(p)
    }

    pub fn from_model(model: PlannerNet, layout: PlanLayout) -> anyhow::Result<Self> {
        let n = model.normalization();
        anyhow::ensure!(
            n.x.min.len() == X_DIM,
            "planner has x_dim {}, the maze needs {X_DIM}",
            n.x.min.len()
        );
        anyhow::ensure!(
            n.cond.min.len() == layout.cond_dim(),
            "planner has cond_dim {}, its plan layout `{}` needs {}",
            n.cond.min.len(),
            layout.id(),
            layout.cond_dim()
        );
        let cond = Affine::from_min_max(&n.cond.min, &n.cond.max)?;
        let actions = ActionScale::new(Affine::from_min_max(&n.x.min, &n.x.max)?)?;
        Ok(Self {
            model,
            cond,
            actions,
            layout,
            trained_maze: None,
        })
    }

    /// The safety filter for `maze` padded by `padding`, using this planner's plan normalisation;
    /// the plan layout fixes the actions executed per cycle, the robot padding of the backup check
    /// and — unless `k_max` is given — the bound on the backup's k (`config.exec_steps`,
    /// `config.robot_pad` and `config.k_max` are replaced).
    pub fn filter(
        &self,
        maze: &Maze,
        padding: f64,
        config: FilterConfig,
        k_max: Option<f64>,
    ) -> anyhow::Result<SafetyFilter> {
        let config = FilterConfig {
            exec_steps: self.layout.exec_steps(),
            robot_pad: self.layout.backup_robot_pad(),
            k_max: k_max.unwrap_or(self.layout.backup_k_max()),
            ..config
        };
        Ok(SafetyFilter::new(
            Walls::new(maze, padding)?,
            config,
            self.actions.clone(),
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use jm2d_network::train::{Dataset, RunOptions, TrainConfig, train_planner};
    use serde_json::json;

    /// A tiny MLP planner with `cond_dim` condition values, saved with `training` metadata.
    fn tiny_planner(path: &Path, cond_dim: usize, training: serde_json::Value) {
        let n = 64;
        let x: Vec<f32> = (0..n * X_DIM)
            .map(|i| ((i % 7) as f32 - 3.0) / 3.0)
            .collect();
        let cond: Vec<f32> = (0..n * cond_dim).map(|i| (i % 5) as f32).collect();
        let data = Dataset::new(x, X_DIM, cond, cond_dim).expect("data");
        let config = TrainConfig {
            hidden: 8,
            blocks: 1,
            steps: 2,
            batch_size: 16,
            val_fraction: 0.0,
            progress: false,
            ..TrainConfig::default()
        };
        let (model, _) = train_planner(&config, &data, RunOptions::default()).expect("train");
        model.save(path, Some(&training)).expect("save");
    }

    fn maze(name: &str) -> Maze {
        Maze::load(name).expect("built-in maze")
    }

    #[test]
    fn planners_of_another_maze_are_refused_and_the_layout_is_read_from_metadata() {
        let dir = std::env::temp_dir().join(format!("jm2d-maze-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let large = dir.join("large.safetensors");
        tiny_planner(
            &large,
            12,
            json!({"maze": "large", "plan_layout": "diffusion-policy"}),
        );
        let p = LoadedPlanner::load_for(&large, &maze("large")).expect("large planner on large");
        assert_eq!(p.layout, PlanLayout::DiffusionPolicy);
        assert_eq!(p.trained_maze.as_deref(), Some("large"));
        let f = p
            .filter(&maze("large"), 0.0, FilterConfig::default(), None)
            .expect("filter");
        assert_eq!(f.config.exec_steps, 16);
        assert_eq!(f.config.robot_pad, 0.025);
        let e = format!(
            "{:#}",
            LoadedPlanner::load_for(&large, &maze("umaze")).expect_err("large planner on umaze")
        );
        assert!(
            e.contains("`large`") && e.contains("`umaze`") && e.contains("train maze --maze umaze"),
            "{e}"
        );

        // A file without `plan_layout` is legacy (cond R^10); one whose cond width does not
        // match its layout is refused.
        let umaze = dir.join("umaze.safetensors");
        tiny_planner(&umaze, 10, json!({"maze": "umaze"}));
        let p = LoadedPlanner::load_for(&umaze, &maze("umaze")).expect("umaze planner");
        assert_eq!(p.layout, PlanLayout::Legacy);
        assert!(LoadedPlanner::load_for(&umaze, &maze("large")).is_err());
        let bad = dir.join("bad.safetensors");
        tiny_planner(
            &bad,
            10,
            json!({"maze": "large", "plan_layout": "diffusion-policy"}),
        );
        let e = format!(
            "{:#}",
            LoadedPlanner::load(&bad).expect_err("cond 10 as dp")
        );
        assert!(
            e.contains("cond_dim 10") && e.contains("diffusion-policy"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
