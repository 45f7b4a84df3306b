//! `jm2d-sim train <scenario>`: trains a scenario's planner with `jm2d_network::train` and writes
//! the model file (safetensors, see shared/network/FORMAT.md). One variant per scenario.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use jm2d_network::train::{Dataset, TrainConfig, train_with_report};
use jm2d_sim::donut::data::DonutData;
use jm2d_sim::donut::scenario::{self, CONSTRAINED_PATH, ConstrainedScenario};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// Which planner to train.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// The Donut planner: an unconditional 2-D ε-network on draws of a Donut scenario's data (the
    /// shipped constrained scenario's annulus by default), in the Donut's own units.
    Donut(DonutTrainArgs),
    /// PointMaze: the Diffusion-Policy planner on `jm2d-sim maze demos` data.
    Maze(super::maze::train::TrainArgs),
    /// D3IL Avoiding: the Diffuser-style (s, a) planner (H = 8, inpainted s_0) on the scripted demos.
    Avoiding(super::avoiding::TrainArgs),
}

/// Options of `train donut`.
#[derive(Debug, Args)]
pub struct DonutTrainArgs {
    /// Output model file.
    #[arg(long, default_value = "models/donut.safetensors")]
    out: PathBuf,
    /// Trainer settings (TOML, keys of `jm2d_network::train::TrainConfig`); flags below override.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Optimiser steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Rows per optimiser step.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Hidden width of the MLP.
    #[arg(long)]
    hidden: Option<usize>,
    /// Residual blocks.
    #[arg(long)]
    blocks: Option<usize>,
    /// Peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Donut scenario file (constrained or joint) whose `[data]` to train on; default: the shipped
    /// sim/scenarios/donut/constrained.toml (the annulus, also the joint task's data).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Number of data samples to train on (5% held out for validation).
    #[arg(long, default_value_t = 20_000)]
    samples: usize,
    /// Seed of the data draw and of the trainer.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
    /// Print the training report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// The Donut planner's default trainer settings: a small net (the data is 2-D), cosine T = 100 as
/// the exact denoiser the Donut experiment compares against, data already in [−1, 1]² so no
/// re-normalisation (the network is a drop-in for the exact `GmmDenoiser`).
pub fn donut_defaults() -> TrainConfig {
    TrainConfig {
        hidden: 128,
        blocks: 3,
        time_embed_dim: 32,
        steps: 12_000,
        batch_size: 512,
        lr: 2e-3,
        warmup_steps: 300,
        eval_every: 500,
        normalize: false,
        ..TrainConfig::default()
    }
}

pub fn run(cmd: TrainCommand) -> anyhow::Result<()> {
    match cmd {
        TrainCommand::Donut(a) => donut(a),
        TrainCommand::Maze(a) => super::maze::train::run(a),
        TrainCommand::Avoiding(a) => super::avoiding::train(&a),
    }
}

fn donut(a: DonutTrainArgs) -> anyhow::Result<()> {
    let mut config = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => donut_defaults(),
    };
    if let Some(v) = a.steps {
        config.steps = v;
    }
    if let Some(v) = a.batch_size {
        config.batch_size = v;
    }
    if let Some(v) = a.hidden {
        config.hidden = v;
    }
    if let Some(v) = a.blocks {
        config.blocks = v;
    }
    if let Some(v) = a.lr {
        config.lr = v;
    }
    config.seed = a.seed;
    config.progress = !a.quiet;
    anyhow::ensure!(
        a.samples >= 2,
        "--samples must be at least 2, got {}",
        a.samples
    );

    let (prior, source) = match &a.scenario {
        Some(p) => (data_of(p)?, p.display().to_string()),
        None => (
            ConstrainedScenario::default_scenario().data,
            CONSTRAINED_PATH.to_string(),
        ),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(jm2d_shared::rng::derive_seed(a.seed, 0xD0));
    let x: Vec<f32> = (0..a.samples)
        .flat_map(|_| prior.sample(&mut rng).into_iter().map(|v| v as f32))
        .collect();
    let data = Dataset::new(x, 2, Vec::new(), 0)?;
    let (model, report) = train_with_report(&config, &data)?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let check = compare_with_exact(
        &model,
        &prior,
        20_000,
        jm2d_shared::rng::derive_seed(a.seed, 0xE7),
    )?;
    let info = json!({
        "scenario": "donut",
        "against_exact": check,
        "data": {"source": source, "distribution": prior, "samples": a.samples, "seed": a.seed},
        "config": config,
        "report": report,
        "command": std::env::args().collect::<Vec<_>>().join(" "),
    });
    model
        .save(&a.out, Some(&info))
        .with_context(|| format!("writing {}", a.out.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        println!(
            "trained donut planner: {} steps ({:.1} steps/s), final train loss {:.4}, best val loss {}, wrote {}",
            report.steps_run,
            report.steps_per_s,
            report.final_train_loss,
            report
                .best_val_loss
                .map(|v| format!("{v:.4}"))
                .unwrap_or_else(|| "n/a".into()),
            a.out.display()
        );
        println!(
            "on fresh draws (τ ~ U{{0..T-1}}): ε-loss of the network {:.4} vs the exact denoiser {:.4} (the floor); mean |ε_net − ε_exact|² {:.4}",
            check["net_loss"].as_f64().unwrap_or(f64::NAN),
            check["exact_loss"].as_f64().unwrap_or(f64::NAN),
            check["net_vs_exact"].as_f64().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

/// The `[data]` of a Donut scenario file, constrained or joint.
fn data_of(path: &std::path::Path) -> anyhow::Result<DonutData> {
    if let Ok(c) = scenario::load::<ConstrainedScenario>(path) {
        return Ok(c.data);
    }
    let j: scenario::JointScenario = scenario::load(path)?;
    Ok(j.data)
}

/// ε-prediction loss of the network and of the data's exact denoiser (the Bayes-optimal floor of
/// the training objective) on `rows` fresh (x₀, τ, ε) draws, and their mean squared difference.
fn compare_with_exact(
    net: &jm2d_network::MlpDenoiser,
    prior: &DonutData,
    rows: usize,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    use jm2d_shared::{Denoiser, NoiseLevel};
    use rand::Rng;
    let schedule = net.train_schedule().clone();
    let exact = prior.denoiser(schedule.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut net_loss, mut exact_loss, mut gap) = (0.0f64, 0.0f64, 0.0f64);
    let (mut e_net, mut e_exact) = ([0.0f32; 2], [0.0f32; 2]);
    for _ in 0..rows {
        let t = rng.random_range(0..schedule.train_steps());
        let ab = schedule.alpha_bar(t);
        let x0 = prior.sample(&mut rng);
        let mut eps = [0.0f32; 2];
        jm2d_shared::rng::fill_normal(&mut rng, &mut eps);
        let x: Vec<f32> = (0..2)
            .map(|d| (ab.sqrt() * x0[d] + (1.0 - ab).sqrt() * eps[d] as f64) as f32)
            .collect();
        let level = NoiseLevel {
            timestep: t,
            alpha_bar: ab,
        };
        net.predict_eps(level, &x, &[], &mut e_net)?;
        exact.predict_eps(level, &x, &[], &mut e_exact)?;
        for d in 0..2 {
            net_loss += ((e_net[d] - eps[d]) as f64).powi(2);
            exact_loss += ((e_exact[d] - eps[d]) as f64).powi(2);
            gap += ((e_net[d] - e_exact[d]) as f64).powi(2);
        }
    }
    let n = (2 * rows) as f64;
    Ok(
        json!({"rows": rows, "net_loss": net_loss / n, "exact_loss": exact_loss / n, "net_vs_exact": gap / n}),
    )
}
