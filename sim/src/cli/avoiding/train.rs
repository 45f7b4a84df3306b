//! `avoiding train` / `train avoiding`: the Diffuser-style planner on the demonstrations, with
//! closed-loop checkpoint selection.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use jm2d_avoiding::kde::demo_windows;
use jm2d_avoiding::methods::{Method, MethodSettings};
use jm2d_avoiding::plan::{COND_COORDS, H, X_DIM, a_idx, lag_of};
use jm2d_avoiding::scenario::Scenario;
use jm2d_network::PlannerNet;
use jm2d_network::io::ScheduleMeta;
use jm2d_network::train::{
    Dataset, EpsTarget, LossWeight, NetKind, RunOptions, Selector, TrainConfig, UnetShape,
    train_planner,
};
use serde_json::json;

use crate::cli::net_flags::{ArchFlag, UnetFlags};

use super::demos::{DemoArgs, make_demos_and_sets};
use super::grid::run_grid;
use super::planner::{LoadedPlanner, planner_denoiser};

/// Options of planner training.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub(super) demos: DemoArgs,
    /// Trainer configuration (TOML, `jm2d_network::train::TrainConfig`); flags below override it.
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// Optimiser steps.
    #[arg(long)]
    pub(super) steps: Option<usize>,
    /// Network architecture (default: the `--config` file's, else the U-Net of the shipped
    /// planner).
    #[arg(long, value_enum)]
    pub(super) arch: Option<ArchFlag>,
    /// Hidden width of the MLP (`--arch mlp`).
    #[arg(long)]
    pub(super) hidden: Option<usize>,
    #[command(flatten)]
    pub(super) unet: UnetFlags,
    /// Rows per optimiser step.
    #[arg(long)]
    pub(super) batch_size: Option<usize>,
    /// Where to write the model (safetensors).
    #[arg(long, default_value = "models/avoiding.safetensors")]
    pub(super) model: PathBuf,
    /// Training checkpoint, written every `--checkpoint-every` steps; an existing one from the
    /// same settings is resumed (delete it to start over).
    #[arg(long)]
    pub(super) checkpoint: Option<PathBuf>,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 2000)]
    pub(super) checkpoint_every: usize,
    /// End this session after this many steps in total (resume later with the same command);
    /// the EMA weights at that step are written to `--model`.
    #[arg(long)]
    pub(super) stop_after: Option<usize>,
    /// Threads per optimiser step: the batch is split into this many row shards whose
    /// gradients are summed. 1 (the default) leaves the other cores free; a run is
    /// reproducible for a given count (counts differ in float rounding only).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub(super) threads: u16,
    /// Closed-loop checkpoint selection: every this many steps, roll the EMA planner out
    /// unconstrained and keep the snapshot with the best success + 0.25 × mode entropy (0: off,
    /// keep the best validation loss).
    #[arg(long, default_value_t = 5000)]
    pub(super) select_every: usize,
    /// Fine-tune: start from the weights of this training checkpoint (same architecture, any
    /// settings) with a fresh optimiser; e.g. the shipped planner's run with `--inpaint-noise`.
    #[arg(long)]
    pub(super) init_from: Option<PathBuf>,
    /// Std (normalised units) of training-time noise on the inpainted state s_0 in the network's
    /// input (noise-augmented conditioning; sampling inpaints s_0 clean); default: the config's, 0.
    #[arg(long)]
    pub(super) inpaint_noise: Option<f64>,
    /// Peak learning rate (default: the config's; lower it to fine-tune).
    #[arg(long)]
    pub(super) lr: Option<f64>,
    /// Distil: regress the ε-prediction onto E[ε | x_τ] under a Gaussian KDE of the training
    /// windows with this kernel std (normalised units; `--planner kde` uses 0.04) instead of
    /// onto the drawn ε (`TrainConfig::target`). Same minimiser for the KDE's data, without the
    /// drawn noise's variance; costs 2 × components × 48 multiply-adds per row.
    #[arg(long)]
    pub(super) distil_std: Option<f64>,
    /// With `--distil-std`: every this many training windows is a KDE component (`--planner kde`
    /// uses every 2nd window of its demonstrations).
    #[arg(long, default_value_t = 2, requires = "distil_std")]
    pub(super) distil_stride: usize,
    /// Give the network s_0's lag (desired − current, the plant's velocity) as a global
    /// condition (cond_dim 2, FiLM) besides the inpainted s_0 (`jm2d_avoiding::plan::LagCond`
    /// says why); sampling computes it from the inpainted state.
    #[arg(long)]
    pub(super) lag_cond: bool,
    /// Episodes of each selection check.
    #[arg(long, default_value_t = 24)]
    pub(super) select_episodes: usize,
}

/// The Avoiding planner's default training settings for `arch` (measured on the 2-core machine:
/// see the crate README for wall time and result).
pub(super) fn default_train_config(arch: ArchFlag) -> TrainConfig {
    match arch {
        ArchFlag::Mlp => TrainConfig {
            steps: 90_000,
            batch_size: 256,
            hidden: 256,
            blocks: 3,
            val_fraction: 0.05,
            eval_every: 1000,
            ..TrainConfig::default()
        },
        ArchFlag::Unet => TrainConfig {
            arch: NetKind::Unet,
            unet: UnetShape {
                horizon: H,
                down_dims: vec![32, 64, 128],
                kernel_size: 5,
                n_groups: 8,
                film_scale: true,
                cond_fourier: None,
            },
            time_embed_dim: 32,
            // As released: trained (and sampled) on 20 cosine levels, a_0's error weighted 10.
            schedule: ScheduleMeta::Cosine { train_steps: 20 },
            loss_weights: vec![LossWeight {
                coords: vec![a_idx(0, 0), a_idx(0, 1)],
                weight: 10.0,
            }],
            steps: 80_000,
            batch_size: 128,
            lr: 1e-3,
            warmup_steps: 500,
            val_fraction: 0.05,
            eval_every: 1000,
            ..TrainConfig::default()
        },
    }
}

/// `jm2d-sim train avoiding` / `jm2d-sim avoiding train`.
pub fn train(a: &TrainArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let (demos, extra) = make_demos_and_sets(&a.demos)?;
    let rows = demo_windows(&demos, 1);
    let n = rows.len() / X_DIM;
    let mut config = match &a.config {
        Some(p) => toml::from_str::<TrainConfig>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => default_train_config(a.arch.unwrap_or(ArchFlag::Unet)),
    };
    if let Some(arch) = a.arch {
        config.arch = arch.into();
    }
    if let Some(s) = a.steps {
        config.steps = s;
    }
    if let Some(h) = a.hidden {
        config.hidden = h;
    }
    if let Some(b) = a.batch_size {
        config.batch_size = b;
    }
    a.unet.apply(&mut config, H)?;
    config.inpaint = COND_COORDS.to_vec();
    if let Some(v) = a.inpaint_noise {
        config.inpaint_noise = v;
    }
    if let Some(lr) = a.lr {
        config.lr = lr;
        config.min_lr = config.min_lr.min(lr);
    }
    if let Some(std) = a.distil_std {
        config.target = EpsTarget::Kde {
            std,
            stride: a.distil_stride,
        };
    }
    config.seed = a.demos.seed;
    let (cond, cond_dim) = if a.lag_cond {
        let c: Vec<f32> = rows
            .chunks_exact(X_DIM)
            .flat_map(|w| {
                let s: Vec<f64> = w[..4].iter().map(|v| *v as f64).collect();
                lag_of(&s).map(|v| v as f32)
            })
            .collect();
        (c, 2)
    } else {
        (Vec::new(), 0)
    };
    let data = Dataset::new(rows, X_DIM, cond, cond_dim)?;
    tracing::info!(
        rows = n,
        steps = config.steps,
        arch = ?config.arch,
        "training the Avoiding planner"
    );
    let settings = MethodSettings::default();
    let select_episodes = a.select_episodes;
    let selector = (a.select_every > 0 && select_episodes > 0).then(|| Selector {
        every: a.select_every,
        score: Box::new(move |m: &PlannerNet| selection_score(m, &settings, select_episodes)),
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
    if let Some(step) = report.paused_at {
        // The EMA at the pause is written too (metadata `paused_at`), so a session that must stop
        // early still leaves a usable planner; the run resumes from the checkpoint.
        println!(
            "paused at step {step} of {}: checkpoint {} (run the same command again to continue); the EMA at step {step} goes to {}",
            config.steps,
            a.checkpoint
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            a.model.display()
        );
    }
    if let Some(dir) = a.model.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let meta = json!({"scenario": "avoiding", "paused_at": report.paused_at, "demos": demos.len(), "per_mode": a.demos.per_mode, "passes": jm2d_avoiding::expert::PassDensity::from(a.demos.passes), "late_share": a.demos.late_share, "late_levels": a.demos.late_levels, "late_from": a.demos.late_from, "delay_share": a.demos.delay_share, "late_gaps": a.demos.style().late_gaps, "lag_cond": a.lag_cond,
        // The set's contents, not only its path: a later edit of the file cannot change the record.
        "extra_demos": extra.iter().map(|(path, set)| json!({"path": path, "set": set})).collect::<Vec<_>>(),
        "expert_seed": a.demos.seed, "windows": n, "init_from": a.init_from, "config": config, "report": report,
        "selection": {"every": a.select_every, "episodes": a.select_episodes,
                      "score": "success + 0.25 × D3IL mode entropy, unconstrained, planner alone"}});
    model.save(&a.model, Some(&meta))?;
    let bytes = std::fs::metadata(&a.model)?.len();
    let out = json!({"model": a.model, "bytes": bytes, "windows": n, "report": report,
        "arch": model.arch_name(), "parameters": model.parameter_count(),
        "wall_s": started.elapsed().as_secs_f64()});
    if a.demos.json {
        println!("{out}");
    } else {
        println!(
            "trained a {} ({} parameters) on {n} windows: {} steps ({:.1}/s, {:.1} GFLOP/s), final train loss {:.4}, best val loss {:?}, selection {:?}",
            model.arch_name(),
            model.parameter_count(),
            report.steps_run,
            report.steps_per_s,
            report.gflops_per_s,
            report.final_train_loss,
            report.best_val_loss,
            report.selection_history
        );
        println!(
            "wrote {} ({bytes} bytes) in {:.0} s",
            a.model.display(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// The closed-loop selection score of a training snapshot: unconstrained rollouts of the planner
/// alone (fixed seeds, so snapshots are compared on the same episodes), success rate + 0.25 ×
/// the D3IL mode entropy of the successful ones (a collapsed planner that always takes one gap
/// scores lower than one that covers the modes).
pub(super) fn selection_score(
    model: &PlannerNet,
    settings: &MethodSettings,
    episodes: usize,
) -> f64 {
    let (den, codec) = match planner_denoiser(model.clone()) {
        Ok(d) => d,
        Err(e) => {
            tracing::warn!(error = %e, "selection check: cannot wrap the planner");
            return f64::NEG_INFINITY;
        }
    };
    let planner = LoadedPlanner {
        den: Box::new(den),
        codec,
        label: "selection".into(),
        norm: None,
        service: None,
    };
    let variants = vec![("planner".to_string(), Method::Planner, settings.clone())];
    match run_grid(
        &planner,
        &variants,
        &[Scenario::unconstrained()],
        1,
        &[episodes],
        4,
        12_345,
    ) {
        Ok(cells) => {
            let s = &cells[0].summary;
            tracing::info!(
                success = s.success,
                mode_entropy = s.mode_entropy,
                "selection check"
            );
            s.success + 0.25 * s.mode_entropy
        }
        Err(e) => {
            tracing::warn!(error = %e, "selection check failed");
            f64::NEG_INFINITY
        }
    }
}
