//! `jm2d-sim train maze`: trains the Diffusion-Policy planner on a demonstration dataset and
//! reports its unfiltered (DP alone) success at w = 0.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_maze::demos::COND_DIM;
use jm2d_maze::experiment::run_seeds;
use jm2d_maze::filter::{HORIZON, X_DIM};
use jm2d_maze::methods::{InProcessSource, Method, PlannerModel};
use jm2d_maze::{FilterConfig, Maze};
use jm2d_network::io::ScheduleMeta;
use jm2d_network::train::{Dataset, RunOptions, TrainConfig, train_planner};
use jm2d_shared::Jm2dConfig;
use serde_json::json;

use super::model::LoadedPlanner;
use crate::cli::net_flags::{ArchFlag, UnetFlags};

/// Options of planner training (ε-prediction, squaredcos_cap_v2 with T = 100).
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Dataset written by `jm2d-sim maze demos`.
    #[arg(long, default_value = "out/maze/demos-umaze.safetensors")]
    pub data: PathBuf,
    /// Output model file (safetensors).
    #[arg(long, default_value = super::model::DEFAULT_MODEL)]
    pub out: PathBuf,
    /// Optimiser steps.
    #[arg(long, default_value_t = 6_000)]
    pub steps: usize,
    /// Batch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Network architecture (`mlp`: `--hidden`, `--blocks`; `unet`: the U-Net flags, horizon
    /// 32 actions).
    #[arg(long, value_enum, default_value_t = ArchFlag::Mlp)]
    pub arch: ArchFlag,
    #[command(flatten)]
    pub unet: UnetFlags,
    /// Training checkpoint (resumed when it exists; see `train avoiding --checkpoint`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Hidden width of the residual MLP.
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    /// Residual blocks.
    #[arg(long, default_value_t = 3)]
    pub blocks: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed of initialisation and batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes of the unfiltered check at w = 0 after training (0: skip).
    #[arg(long, default_value_t = 20)]
    pub eval_episodes: usize,
    /// Maze of the check (built-in name or scenario file).
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Diffusion steps I of the check's sampler.
    #[arg(long, default_value_t = 10)]
    pub eval_steps: usize,
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let (maze_name, demos) = jm2d_maze::dataset::load(&a.data)?;
    let data = Dataset::new(demos.x, X_DIM, demos.cond, COND_DIM)?;
    let mut config = TrainConfig {
        arch: a.arch.into(),
        hidden: a.hidden,
        blocks: a.blocks,
        schedule: ScheduleMeta::Cosine { train_steps: 100 },
        steps: a.steps,
        batch_size: a.batch,
        lr: a.lr,
        seed: a.seed,
        ..TrainConfig::default()
    };
    if a.arch == ArchFlag::Unet {
        a.unet.apply(&mut config, HORIZON);
    }
    let opts = RunOptions {
        checkpoint: a.checkpoint.clone(),
        checkpoint_every: 2000,
        resume: a.checkpoint.is_some(),
        ..RunOptions::default()
    };
    let (model, report) = train_planner(&config, &data, opts)?;
    let train_s = t0.elapsed().as_secs_f64();
    let meta = json!({
        "scenario": "maze", "maze": maze_name, "dataset": a.data.display().to_string(),
        "rows": data.len(), "config": config,
        "lr": a.lr, "seed": a.seed, "final_train_loss": report.final_train_loss,
        "best_val_loss": report.best_val_loss, "train_s": train_s,
    });
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    model.save(&a.out, Some(&meta))?;
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "trained a {} on {} rows ({maze_name}) for {} steps in {train_s:.0} s ({:.0} steps/s): train loss {:.4}, best val loss {:?}; saved {} ({:.2} MB)",
        model.arch_name(),
        data.len(),
        report.steps_run,
        report.steps_per_s,
        report.final_train_loss,
        report.best_val_loss,
        a.out.display(),
        size as f64 / 1e6
    );
    if a.eval_episodes > 0 {
        let planner = LoadedPlanner::from_model(model)?;
        let maze = Maze::load(&a.maze)?;
        let filter = planner.filter(&maze, 0.0, FilterConfig::default())?;
        let pm = PlannerModel::new(&planner.model, &planner.cond)?;
        let cfg = Jm2dConfig {
            steps: a.eval_steps,
            ..Jm2dConfig::default()
        };
        let t1 = Instant::now();
        let (s, _) = run_seeds(
            &maze,
            &filter,
            &[0],
            a.eval_episodes,
            || InProcessSource {
                method: Method::Dp,
                model: pm,
                config: cfg.clone(),
                gibbs_rounds: 0,
            },
            &|| {},
        )?;
        println!(
            "unfiltered DP at w = 0 on {} ({} episodes, I = {}): success {:.2}, collisions {}, horizon {:.0} ({:.0} s)",
            maze.name,
            s.episodes,
            a.eval_steps,
            s.safe_success.0,
            s.collisions,
            s.horizon.0,
            t1.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
