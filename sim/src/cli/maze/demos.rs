//! `jm2d-sim maze demos`: the demonstration dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_maze::Maze;
use jm2d_maze::demos::{DemoConfig, generate};

/// Options of the demonstration generator (defaults: D4RL's generator settings).
#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Maze: a built-in name (umaze, medium, large) or a scenario file (TOML).
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Env steps of demonstrations in total.
    #[arg(long, default_value_t = 100_000)]
    pub steps: usize,
    /// Standard deviation of the Gaussian action noise (D4RL: 0.5).
    #[arg(long, default_value_t = 0.5)]
    pub noise: f64,
    /// Routes within this many cells of the shortest are drawn uniformly (multimodality).
    #[arg(long, default_value_t = 2)]
    pub route_slack: usize,
    /// With --random-goals: share of goals at the G cell; the others are uniform over free cells.
    #[arg(long, default_value_t = 0.5)]
    pub goal_g_share: f64,
    /// D4RL's continuous stream with a new random goal whenever one is reached, instead of the
    /// default episodes from random starts (at rest) to the layout's G cell (the evaluation task).
    #[arg(long)]
    pub random_goals: bool,
    /// Seed of the generator.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file (safetensors: `cond` n×10, `x` n×64).
    #[arg(long, default_value = "out/maze/demos-umaze.safetensors")]
    pub out: PathBuf,
}

pub fn run(a: DemosArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let maze = Maze::load(&a.maze)?;
    let config = DemoConfig {
        steps: a.steps,
        noise_std: a.noise,
        route_slack: a.route_slack,
        goal_g_share: a.goal_g_share,
        seed: a.seed,
        fixed_goal: !a.random_goals,
        ..DemoConfig::default()
    };
    let data = generate(&maze, &config)?;
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    jm2d_maze::dataset::save(&a.out, &maze.name, &config, &data)?;
    println!(
        "{}: {} env steps, {} goals reached, {} wall contacts, {} distinct routes to G; {} rows → {} ({:.1} s)",
        maze.name,
        data.stats.steps,
        data.stats.goals_reached,
        data.stats.contacts,
        data.stats.distinct_routes,
        data.len(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
