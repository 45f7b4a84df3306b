//! `jm2d-sim train maze`: trains the Diffusion-Policy planner on a demonstration dataset and
//! reports its unfiltered (DP alone) success at w = 0.
//!
//! The data set decides the planner's row layout: a D4RL-style run (`maze demos --maze large`)
//! is cut into Diffusion Policy windows (condition (obs_{t−1}, obs_t, target x, y, 0, 0) ∈ R^12,
//! 32 actions, 16 executed per cycle), a file of cut windows keeps the legacy layout (R^10, 5
//! executed). The model's `training` metadata records `maze` and `plan_layout`; the maze commands
//! refuse a planner of another maze.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_maze::dataset::{FileKind, file_kind};
use jm2d_maze::demos::COND_DIM;
use jm2d_maze::experiment::{EpisodeRules, run_seeds};
use jm2d_maze::filter::{HORIZON, X_DIM};
use jm2d_maze::methods::{InProcessSource, Method, PlannerModel};
use jm2d_maze::plan_layout::{DP_COND_DIM, DP_POSITION_COLUMNS};
use jm2d_maze::{FilterConfig, Maze, PlanLayout};
use jm2d_network::PlannerNet;
use jm2d_network::io::ScheduleMeta;
use jm2d_network::train::{Dataset, RunOptions, Selector, TrainConfig, train_planner};
use jm2d_shared::Jm2dConfig;
use serde_json::json;

use super::demos::default_data;
use super::model::{LoadedPlanner, default_model};
use crate::cli::net_flags::{ArchFlag, UnetFlags};

/// The large-maze U-Net's default channels, chosen by one JM2D replan at N = 16, N_K = 128,
/// I = 10 (16 × 55 = 880 network rows) under the 70 ms here, measured side by side with
/// `maze bench-replan` (p50, 2 threads, all with the position Fourier features): (8, 16, 32)
/// 36 ms, (16, 32) 44, (8, 16, 32, 64) 55, (16, 32, 48) 63, (16, 32, 64) 76, (24, 48, 96) 134,
/// (32, 64, 128) 226 ms; see sim/scenarios/maze/README.md for the success side.
pub const LARGE_DOWN_DIMS: [usize; 3] = [16, 32, 48];
/// Default optimiser steps of the Diffusion Policy layout.
pub const DP_STEPS: usize = 40_000;
/// Default steps between closed-loop selection rollouts of the Diffusion Policy layout.
pub const DP_SELECT_EVERY: usize = 2000;

/// Options of planner training (ε-prediction, squaredcos_cap_v2 with T = 100).
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Maze the planner is for (built-in name or scenario file); the data set must be of it.
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Dataset written by `jm2d-sim maze demos` (default: out/maze/demos-<maze>.safetensors).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Output model file (default: models/maze-large.safetensors for large, else
    /// models/maze.safetensors).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Optimiser steps (default: 40 000 for the Diffusion Policy layout — ~30 min here with
    /// `--threads 2` at the measured ~22 steps/s, batch 256 —; 6 000 otherwise).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Batch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Network architecture (`mlp`: `--hidden`, `--blocks`; `unet`: the U-Net flags, horizon
    /// 32 actions). Default: unet with --down-dims 16,32,48 and Fourier features of the position
    /// columns for the Diffusion Policy layout, mlp otherwise.
    #[arg(long, value_enum)]
    pub arch: Option<ArchFlag>,
    #[command(flatten)]
    pub unet: UnetFlags,
    /// Training checkpoint (resumed when it exists; see `train avoiding --checkpoint`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 2000)]
    pub checkpoint_every: usize,
    /// End this session after this many steps in total (resume later with --checkpoint).
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Threads per optimiser step: the batch is split into this many row shards whose
    /// gradients are summed. 1 (the default) leaves the other cores free; a run is
    /// reproducible for a given count (counts differ in float rounding only).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub threads: u16,
    /// Hidden width of the residual MLP.
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    /// Residual blocks.
    #[arg(long, default_value_t = 3)]
    pub blocks: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Share of rows held out for the validation loss (default: 0.01 for the Diffusion Policy
    /// layout's ~10⁶ windows, 0.05 otherwise).
    #[arg(long)]
    pub val_fraction: Option<f64>,
    /// Steps between validation losses (default: 2000 for the Diffusion Policy layout, 500
    /// otherwise).
    #[arg(long)]
    pub eval_every: Option<usize>,
    /// Seed of initialisation and batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes of the unfiltered check at w = 0 after training (0: skip).
    #[arg(long, default_value_t = 20)]
    pub eval_episodes: usize,
    /// Diffusion steps I of the check's sampler.
    #[arg(long, default_value_t = 10)]
    pub eval_steps: usize,
    /// Closed-loop checkpoint selection, as the release selects its Diffusion Policy by rollout
    /// success: every this many steps, roll the EMA planner out unfiltered at w = 0 and keep the
    /// snapshot with the best success (0: off, keep the best validation loss). Default: 2000
    /// for the Diffusion Policy layout, off otherwise.
    #[arg(long)]
    pub select_every: Option<usize>,
    /// Episodes of each selection rollout (env seeds from [`SELECT_SEED`], apart from the
    /// evaluation's).
    #[arg(long, default_value_t = 20)]
    pub select_episodes: usize,
    /// Fine-tune: start from the weights of this training checkpoint or U-Net model file (same
    /// architecture) with a fresh optimiser, e.g. the shipped large-maze planner on data with
    /// `maze demos --rest-share`; lower `--lr` with it.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
}

/// First env seed of the selection rollouts: `maze eval` starts at `--seed` (0), so selection
/// does not pick a snapshot by the episodes it is then scored on.
pub const SELECT_SEED: u64 = 1000;

/// Unfiltered DP at w = 0 from env seed `seed`: (safe success, collisions, mean horizon).
fn dp_check(
    model: PlannerNet,
    layout: PlanLayout,
    maze: &Maze,
    seed: u64,
    episodes: usize,
    steps: usize,
) -> anyhow::Result<(f64, usize, f64)> {
    let planner = LoadedPlanner::from_model(model, layout)?;
    let filter = planner.filter(maze, 0.0, FilterConfig::default(), None)?;
    let pm = PlannerModel::new(&planner.model, &planner.cond, planner.layout)?;
    let cfg = Jm2dConfig {
        steps,
        ..Jm2dConfig::default()
    };
    let (s, _) = run_seeds(
        maze,
        &filter,
        &[seed],
        episodes,
        &EpisodeRules::for_maze(maze),
        || InProcessSource {
            method: Method::Dp,
            model: pm,
            config: cfg.clone(),
            gibbs_rounds: 0,
            rail_backup: jm2d_maze::trajopt::RailBackup::default(),
        },
        &|| {},
    )?;
    Ok((s.safe_success.0, s.collisions, s.horizon.0))
}

/// Loads the training rows of `path` for `maze`: (rows, layout, generator metadata).
fn load_rows(path: &Path, maze: &Maze) -> anyhow::Result<(Dataset, PlanLayout, serde_json::Value)> {
    let ctx = || format!("data set {}", path.display());
    let (data_maze, data, layout, info) = match file_kind(path).with_context(ctx)? {
        FileKind::Run => {
            let (m, config, run) = jm2d_maze::dataset::load_run(path).with_context(ctx)?;
            let w = jm2d_maze::run::windows(&run)?;
            let info = json!({"generator": "d4rl", "config": config, "stats": run.stats});
            let d = Dataset::new(w.x, X_DIM, w.cond, DP_COND_DIM)?;
            (m, d, PlanLayout::DiffusionPolicy, info)
        }
        FileKind::Windows => {
            let (m, demos) = jm2d_maze::dataset::load(path).with_context(ctx)?;
            let info = json!({"generator": "segments", "stats": demos.stats});
            let d = Dataset::new(demos.x, X_DIM, demos.cond, COND_DIM)?;
            (m, d, PlanLayout::Legacy, info)
        }
    };
    anyhow::ensure!(
        data_maze == maze.name,
        "data set {} was generated on the `{data_maze}` maze, but --maze is `{}`; generate one with `jm2d-sim maze demos --maze {}`",
        path.display(),
        maze.name,
        maze.name
    );
    Ok((data, layout, info))
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let maze = Maze::load(&a.maze)?;
    let data_path = a.data.clone().unwrap_or_else(|| default_data(&maze.name));
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(default_model(&maze.name)));
    let (data, layout, data_info) = load_rows(&data_path, &maze)?;
    let dp = layout == PlanLayout::DiffusionPolicy;
    let arch = a
        .arch
        .unwrap_or(if dp { ArchFlag::Unet } else { ArchFlag::Mlp });
    let mut config = TrainConfig {
        arch: arch.into(),
        hidden: a.hidden,
        blocks: a.blocks,
        schedule: ScheduleMeta::Cosine { train_steps: 100 },
        steps: a.steps.unwrap_or(if dp { DP_STEPS } else { 6_000 }),
        batch_size: a.batch,
        lr: a.lr,
        val_fraction: a.val_fraction.unwrap_or(if dp { 0.01 } else { 0.05 }),
        eval_every: a.eval_every.unwrap_or(if dp { 2000 } else { 500 }),
        seed: a.seed,
        ..TrainConfig::default()
    };
    if arch == ArchFlag::Unet {
        if dp {
            config.unet.down_dims = LARGE_DOWN_DIMS.to_vec();
            config.unet.cond_fourier = Some(a.unet.fourier(&DP_POSITION_COLUMNS));
        }
        a.unet.apply(&mut config, HORIZON)?;
    }
    println!(
        "training a {arch:?} planner for {} ({} layout) on {} rows of {}",
        maze.name,
        layout.id(),
        data.len(),
        data_path.display()
    );
    let (select_episodes, select_steps) = (a.select_episodes, a.eval_steps);
    let select_maze = maze.clone();
    let select_every = a
        .select_every
        .unwrap_or(if dp { DP_SELECT_EVERY } else { 0 });
    let selector = (select_every > 0 && select_episodes > 0).then(|| Selector {
        every: select_every,
        score: Box::new(move |m: &PlannerNet| {
            match dp_check(
                m.clone(),
                layout,
                &select_maze,
                SELECT_SEED,
                select_episodes,
                select_steps,
            ) {
                Ok((success, collisions, _)) => {
                    tracing::info!(success, collisions, "selection rollouts");
                    success
                }
                Err(e) => {
                    tracing::warn!("selection rollouts failed: {e:#}");
                    f64::NEG_INFINITY
                }
            }
        }),
    });
    let opts = RunOptions {
        checkpoint: a.checkpoint.clone(),
        checkpoint_every: a.checkpoint_every,
        resume: a.checkpoint.is_some(),
        stop_after: a.stop_after,
        threads: usize::from(a.threads),
        init_from: a.init_from.clone(),
        selector,
    };
    let (model, report) = train_planner(&config, &data, opts)?;
    let train_s = t0.elapsed().as_secs_f64();
    let meta = json!({
        "scenario": "maze", "maze": maze.name, "plan_layout": layout.id(),
        "dataset": data_path.display().to_string(), "data": data_info,
        "rows": data.len(), "config": config,
        "lr": a.lr, "seed": a.seed, "steps_run": report.steps_run, "init_from": a.init_from,
        "final_train_loss": report.final_train_loss,
        "best_val_loss": report.best_val_loss, "train_s": train_s,
    });
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    model.save(&out, Some(&meta))?;
    let size = std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0);
    println!(
        "trained a {} on {} rows ({}) for {} steps in {train_s:.0} s ({:.1} steps/s): train loss {:.4}, best val loss {:?}; saved {} ({:.2} MB)",
        model.arch_name(),
        data.len(),
        maze.name,
        report.steps_run,
        report.steps_per_s,
        report.final_train_loss,
        report.best_val_loss,
        out.display(),
        size as f64 / 1e6
    );
    if a.eval_episodes > 0 {
        let t1 = Instant::now();
        let (success, collisions, horizon) =
            dp_check(model, layout, &maze, 0, a.eval_episodes, a.eval_steps)?;
        println!(
            "unfiltered DP at w = 0 on {} ({} episodes, I = {}, {} actions per cycle): success {success:.2}, collisions {collisions}, horizon {horizon:.0} ({:.0} s)",
            maze.name,
            a.eval_episodes,
            a.eval_steps,
            layout.exec_steps(),
            t1.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
