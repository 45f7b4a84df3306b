//! `jm2d-sim maze demos`: the demonstration dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use jm2d_maze::Maze;
use jm2d_maze::demos::{DemoConfig, generate};
use jm2d_maze::run::{RunConfig, generate_run};

/// Which generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Generator {
    /// D4RL's maze2d generator: one long run of the waypoint controller (p gain 10, d gain −1)
    /// to random targets, re-drawn on arrival or after the maze's episode limit; the file holds
    /// the run (qpos, qvel, action, target, done per step), cut into Diffusion-Policy windows
    /// (condition R^12, 32 actions) by `train maze`. Default for `--maze large`.
    D4rl,
    /// Goal segments with cut windows (condition R^10, 32 actions): episodes from random starts
    /// to the layout's G cell, or with --random-goals one stream of random goals. Default for
    /// the other mazes (the umaze planner's data).
    Segments,
}

/// Options of the demonstration generator.
#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Maze: a built-in name (umaze, medium, large) or a scenario file (TOML).
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Generator (default: d4rl for the large maze, segments otherwise).
    #[arg(long, value_enum)]
    pub generator: Option<Generator>,
    /// Env steps in total (default: 1 000 000 for d4rl — D4RL's default `num_samples`, ~1 M
    /// training windows —, 100 000 for segments).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Standard deviation of the Gaussian action noise (default: 0 for d4rl — D4RL without
    /// `--noisy`; its `--noisy` is 0.5 —, 0.5 for segments).
    #[arg(long)]
    pub noise: Option<f64>,
    /// Segments: routes within this many cells of the shortest are drawn uniformly.
    #[arg(long, default_value_t = 2)]
    pub route_slack: usize,
    /// Segments with --random-goals: share of goals at the G cell; the others are uniform over
    /// free cells.
    #[arg(long, default_value_t = 0.5)]
    pub goal_g_share: f64,
    /// Segments: one continuous stream with a new random goal whenever one is reached, instead
    /// of episodes from random starts (at rest) to the layout's G cell.
    #[arg(long)]
    pub random_goals: bool,
    /// D4rl: steps without arrival after which the target is re-drawn (default: the maze's
    /// episode limit, 800 for large).
    #[arg(long)]
    pub timeout: Option<usize>,
    /// D4rl: share of target draws at which the point is first stopped where it is (one step
    /// at rest), so the data has departures from rest all over the maze — the states the safety
    /// filter's braking leaves the robot in. Not D4RL (default 0). See `RunConfig::rest_share`.
    #[arg(long)]
    pub rest_share: Option<f64>,
    /// D4rl: probability per step that the point is stopped on its way (one step at rest, then
    /// on to the same target). Not D4RL (default 0). See `RunConfig::stop_rate`.
    #[arg(long)]
    pub stop_rate: Option<f64>,
    /// Seed of the generator (stored in the file's metadata).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file (default: out/maze/demos-<maze>.safetensors).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The default data set path for `maze`.
pub fn default_data(maze: &str) -> PathBuf {
    PathBuf::from(format!("out/maze/demos-{maze}.safetensors"))
}

pub fn run(a: DemosArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let maze = Maze::load(&a.maze)?;
    let out = a.out.clone().unwrap_or_else(|| default_data(&maze.name));
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let generator = a.generator.unwrap_or(if maze.name == "large" {
        Generator::D4rl
    } else {
        Generator::Segments
    });
    match generator {
        Generator::D4rl => {
            let config = RunConfig {
                steps: a.steps.unwrap_or(1_000_000),
                noise_std: a.noise.unwrap_or(0.0),
                timeout: a.timeout,
                rest_share: a.rest_share.unwrap_or(0.0),
                stop_rate: a.stop_rate.unwrap_or(0.0),
                seed: a.seed,
                ..RunConfig::default()
            };
            let run = generate_run(&maze, &config)?;
            let gen_s = t0.elapsed().as_secs_f64();
            jm2d_maze::dataset::save_run(&out, &maze.name, &config, &run)?;
            let size = std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0);
            let s = &run.stats;
            println!(
                "{} (D4RL generator, seed {}): {} env steps, {} arrivals, {} timeouts, {} stops at rest, {} wall contacts, {} target cells; generated in {gen_s:.1} s → {} ({:.1} MB, {:.1} s in total)",
                maze.name,
                config.seed,
                s.steps,
                s.arrivals,
                s.timeouts,
                s.rests,
                s.contacts,
                s.target_cells,
                out.display(),
                size as f64 / 1e6,
                t0.elapsed().as_secs_f64()
            );
        }
        Generator::Segments => {
            anyhow::ensure!(
                a.rest_share.is_none() && a.stop_rate.is_none(),
                "`--rest-share` and `--stop-rate` are settings of the d4rl generator (`--generator d4rl`)"
            );
            let config = DemoConfig {
                steps: a.steps.unwrap_or(100_000),
                noise_std: a.noise.unwrap_or(0.5),
                route_slack: a.route_slack,
                goal_g_share: a.goal_g_share,
                seed: a.seed,
                fixed_goal: !a.random_goals,
                ..DemoConfig::default()
            };
            let data = generate(&maze, &config)?;
            jm2d_maze::dataset::save(&out, &maze.name, &config, &data)?;
            println!(
                "{}: {} env steps, {} goals reached, {} wall contacts, {} distinct routes to G; {} rows → {} ({:.1} s)",
                maze.name,
                data.stats.steps,
                data.stats.goals_reached,
                data.stats.contacts,
                data.stats.distinct_routes,
                data.len(),
                out.display(),
                t0.elapsed().as_secs_f64()
            );
        }
    }
    Ok(())
}
