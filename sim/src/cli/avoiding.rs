//! `jm2d-sim avoiding`: the D3IL Avoiding experiments (paper Sec. 6.2): demonstrations, planner
//! training, the unconstrained planner check, Table 2 (`eval`) and Table 3 (`ablation-u`).
//!
//! Each experiment prints a table (or one JSON object with `--json`) and writes a PNG of the
//! executed trajectories, one panel per method (and scenario).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use jm2d_avoiding::context::AvoidingContext;
use jm2d_avoiding::env::{self, OBSTACLES};
use jm2d_avoiding::eval::{EpisodeResult, Summary, run_episode, run_episode_with, summarize};
use jm2d_avoiding::expert::{Demo, demonstrations};
use jm2d_avoiding::geometry::Constraint;
use jm2d_avoiding::kde::{demo_windows, kde_denoiser};
use jm2d_avoiding::methods::{Method, MethodSettings};
use jm2d_avoiding::modes::{Mode, N_MODES, mode_entropy};
use jm2d_avoiding::plan::{COND_COORDS, H, Inpainting, PlanCodec, X_DIM};
use jm2d_avoiding::scenario::{BUILTIN, Scenario};
use jm2d_network::PlannerNet;
use jm2d_network::train::{
    Dataset, NetKind, RunOptions, Selector, TrainConfig, UnetShape, train_planner,
};
use jm2d_shared::rng::derive_seed;
use jm2d_shared::{CleanEstimator, Denoiser, Jm2dConfig, NoiseSchedule};
use jm2d_sim::avoiding_service::ServicePlanner;
use plotters::prelude::*;
use rand::SeedableRng;
use rayon::prelude::*;
use serde_json::json;

use super::net_flags::{ArchFlag, UnetFlags};

/// The D3IL Avoiding scenario.
#[derive(Debug, Args)]
pub struct AvoidingArgs {
    #[command(subcommand)]
    command: AvoidingCommand,
}

#[derive(Debug, Subcommand)]
enum AvoidingCommand {
    /// Generate the scripted demonstrations (all 24 modes) and report their statistics.
    Demos(DemoArgs),
    /// Train the Diffuser-style planner on the demonstrations (same as `jm2d-sim train avoiding`).
    Train(TrainArgs),
    /// The planner without constraints: success rate and D3IL mode entropy.
    Modes(EvalArgs),
    /// Table 2: safe success and violating steps of every method on every scenario.
    Eval(EvalArgs),
    /// Table 3: JM2D with u-step + Tweedie clean estimates (u ∈ {0, 1, 2, 5, 10}) and full chains.
    AblationU(EvalArgs),
}

/// Options of the demonstrations.
#[derive(Debug, Args, Clone)]
struct DemoArgs {
    /// Demonstrations per mode (24 modes).
    #[arg(long, default_value_t = 20)]
    per_mode: usize,
    /// Seed of the expert's random choices (pass-through x and speed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Directory for the PNG of the demonstrations.
    #[arg(long, default_value = "out/avoiding")]
    out_dir: PathBuf,
}

/// Options of planner training.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    demos: DemoArgs,
    /// Trainer configuration (TOML, `jm2d_network::train::TrainConfig`); flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Optimiser steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Network architecture (default: the `--config` file's, else the U-Net of the shipped
    /// planner).
    #[arg(long, value_enum)]
    arch: Option<ArchFlag>,
    /// Hidden width of the MLP (`--arch mlp`).
    #[arg(long)]
    hidden: Option<usize>,
    #[command(flatten)]
    unet: UnetFlags,
    /// Rows per optimiser step.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Where to write the model (safetensors).
    #[arg(long, default_value = "models/avoiding.safetensors")]
    model: PathBuf,
    /// Training checkpoint, written every `--checkpoint-every` steps; an existing one from the
    /// same settings is resumed (delete it to start over).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 2000)]
    checkpoint_every: usize,
    /// End this session after this many steps in total (resume later with the same command).
    #[arg(long)]
    stop_after: Option<usize>,
    /// Closed-loop checkpoint selection: every this many steps, roll the EMA planner out
    /// unconstrained and keep the snapshot with the best success + 0.25 × mode entropy (0: off,
    /// keep the best validation loss).
    #[arg(long, default_value_t = 5000)]
    select_every: usize,
    /// Episodes of each selection check.
    #[arg(long, default_value_t = 24)]
    select_episodes: usize,
}

/// Which planner the methods share.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PlannerKind {
    /// The trained MLP ε-network (`--model`).
    Model,
    /// The exact denoiser of a kernel density estimate of the demonstrations (no training).
    Kde,
}

/// Evaluation protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Protocol {
    /// The released settings (N = 100) with 1 seed × 5 episodes per scenario, so that `avoiding
    /// eval` fits 30 minutes on a 2-core machine (`--n`, `--seeds` and `--episodes` override each;
    /// `ablation-u` runs N = 16, 1 seed × 8 episodes: its six variants cost 3× the chains).
    Default,
    /// The released settings: N = 100, 5 seeds × 100 trials (days on this machine: one JM2D plan
    /// at N = 100, K = 20 runs 21 000 planner rows).
    Paper,
}

/// Options of the closed-loop experiments.
#[derive(Debug, Args)]
struct EvalArgs {
    /// Planner model file.
    #[arg(long, default_value = "models/avoiding.safetensors")]
    model: PathBuf,
    /// Planner used by every method.
    #[arg(long, value_enum, default_value_t = PlannerKind::Model)]
    planner: PlannerKind,
    /// Method settings (TOML, `MethodSettings`: JM2D sampler, λ, DPCC tightening, MPD step, …).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Protocol: sets the seeds and episodes unless given explicitly.
    #[arg(long, value_enum, default_value_t = Protocol::Default)]
    protocol: Protocol,
    /// Evaluation seeds (mean ± std of the safe success rate is over these).
    #[arg(long)]
    seeds: Option<usize>,
    /// Episodes per seed, method and scenario.
    #[arg(long)]
    episodes: Option<usize>,
    /// Scenario names (built-in) or paths of scenario TOML files; default: all four of Table 2.
    #[arg(long, value_delimiter = ',')]
    scenarios: Vec<String>,
    /// Methods (planner, jm2d, dpcc, safediffuser, mpd); default: all (eval only).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Outer diffusion steps K (overrides the settings file).
    #[arg(long)]
    steps: Option<usize>,
    /// JM2D's nested chains per plan N (overrides the settings file; default: the protocol's,
    /// 16 or 100).
    #[arg(long)]
    n: Option<usize>,
    /// Execute this many actions of each plan before replanning (1..=8; the released code: 1).
    #[arg(long, default_value_t = 1)]
    replan_every: usize,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Demonstrations per mode for `--planner kde` (same expert seed as `demos`).
    #[arg(long, default_value_t = 4)]
    kde_per_mode: usize,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Directory for the PNG of the trajectories.
    #[arg(long, default_value = "out/avoiding")]
    out_dir: PathBuf,
    /// Run JM2D through the IPC service (started here: `jm2d-sim denoiser-worker
    /// --inpaint-avoiding` and `jm2d-sim evaluator` workers); the other methods stay in-process.
    #[arg(long)]
    via_service: bool,
    /// Denoiser workers of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    denoisers: usize,
    /// Potential evaluators of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    evaluators: usize,
}

pub fn run(args: AvoidingArgs) -> anyhow::Result<()> {
    match args.command {
        AvoidingCommand::Demos(a) => demos_cmd(&a),
        AvoidingCommand::Train(a) => train(&a),
        AvoidingCommand::Modes(a) => modes_cmd(&a),
        AvoidingCommand::Eval(a) => eval_cmd(&a),
        AvoidingCommand::AblationU(a) => ablation_cmd(&a),
    }
}

fn make_demos(a: &DemoArgs) -> anyhow::Result<Vec<Demo>> {
    if a.per_mode == 0 {
        bail!("`--per-mode` must be at least 1");
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    Ok(demonstrations(a.per_mode, &mut rng)?)
}

fn demos_cmd(a: &DemoArgs) -> anyhow::Result<()> {
    let demos = make_demos(a)?;
    let lens: Vec<usize> = demos.iter().map(|d| d.actions.len()).collect();
    let modes: Vec<Mode> = demos
        .iter()
        .filter_map(|d| jm2d_avoiding::modes::mode_of(&d.path))
        .collect();
    let covered = {
        let mut ids: Vec<usize> = modes.iter().map(|m| m.id()).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    };
    let in_bounds = demos
        .iter()
        .all(|d| d.actions.iter().all(env::action_in_bounds));
    let collision_free = demos
        .iter()
        .all(|d| d.path.iter().all(|p| !env::collides(*p)));
    let max_dx = demos
        .iter()
        .flat_map(|d| d.actions.iter().map(|a| a[0].abs()))
        .fold(0.0, f64::max);
    let max_dy = demos
        .iter()
        .flat_map(|d| d.actions.iter().map(|a| a[1]))
        .fold(0.0, f64::max);
    let windows = demo_windows(&demos, 1).len() / X_DIM;
    std::fs::create_dir_all(&a.out_dir)?;
    let png = a.out_dir.join("demos.png");
    let paths: Vec<(Vec<[f64; 2]>, bool)> = demos.iter().map(|d| (d.path.clone(), true)).collect();
    draw_panels(
        &png,
        &[PanelData {
            title: format!("{} demonstrations", demos.len()),
            scenario: Scenario::unconstrained(),
            paths,
        }],
        1,
    )?;
    let entropy = mode_entropy(&modes);
    if a.json {
        println!(
            "{}",
            json!({"demos": demos.len(), "windows": windows, "modes_covered": covered,
                "mode_entropy": entropy, "steps_min": lens.iter().min(), "steps_max": lens.iter().max(),
                "max_abs_dx": max_dx, "max_dy": max_dy, "in_bounds": in_bounds,
                "collision_free": collision_free, "png": png})
        );
    } else {
        println!("demonstrations      {}", demos.len());
        println!("(s, a) windows H=8  {windows}");
        println!("modes covered       {covered} / {N_MODES}  (D3IL entropy {entropy:.3})");
        println!(
            "steps per demo      {} .. {}",
            lens.iter().min().unwrap_or(&0),
            lens.iter().max().unwrap_or(&0)
        );
        println!(
            "max |dx|, max dy    {max_dx:.4}, {max_dy:.4}  (bounds {}, {})",
            env::MAX_DX,
            env::MAX_DY
        );
        println!("in bounds           {in_bounds}");
        println!("collision-free      {collision_free}");
        println!("figure              {}", png.display());
    }
    Ok(())
}

/// The Avoiding planner's default training settings for `arch` (measured on the 2-core machine:
/// see the crate README for wall time and result).
fn default_train_config(arch: ArchFlag) -> TrainConfig {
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
            },
            time_embed_dim: 32,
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
    let demos = make_demos(&a.demos)?;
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
    a.unet.apply(&mut config, H);
    config.inpaint = COND_COORDS.to_vec();
    config.seed = a.demos.seed;
    let data = Dataset::new(rows, X_DIM, Vec::new(), 0)?;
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
        selector,
    };
    let (model, report) = train_planner(&config, &data, opts)?;
    if let Some(step) = report.paused_at {
        println!(
            "paused at step {step} of {}: checkpoint {} (run the same command again to continue)",
            config.steps,
            a.checkpoint
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
        return Ok(());
    }
    if let Some(dir) = a.model.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let meta = json!({"scenario": "avoiding", "demos": demos.len(), "per_mode": a.demos.per_mode,
        "expert_seed": a.demos.seed, "windows": n, "config": config, "report": report,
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
fn selection_score(model: &PlannerNet, settings: &MethodSettings, episodes: usize) -> f64 {
    let norm = model.normalization().x.clone();
    let codec = PlanCodec::from_min_max(&norm.min, &norm.max);
    let den = match Inpainting::new(model.clone(), COND_COORDS.to_vec()) {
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
        episodes,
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

/// The shared planner: the inpainting-wrapped denoiser and its codec.
struct LoadedPlanner {
    den: Box<dyn Denoiser>,
    codec: PlanCodec,
    label: String,
    /// The plan normalisation's raw limits (trained model only).
    norm: Option<(Vec<f32>, Vec<f32>)>,
    /// `--via-service`: the service JM2D plans come from (kept alive here; dropping it stops it).
    service: Option<jm2d_client::ServiceProcess>,
}

fn load_planner(a: &EvalArgs) -> anyhow::Result<LoadedPlanner> {
    match a.planner {
        PlannerKind::Model => {
            let model = jm2d_network::load_denoiser(&a.model)
                .with_context(|| format!("loading the planner {}", a.model.display()))?;
            if model.x_dim() != X_DIM {
                bail!(
                    "model {} has x_dim {}, the Avoiding plan needs {X_DIM}",
                    a.model.display(),
                    model.x_dim()
                );
            }
            let norm = model.normalization().x.clone();
            let codec = PlanCodec::from_min_max(&norm.min, &norm.max);
            let den = Inpainting::new(model, COND_COORDS.to_vec())?;
            let service = if a.via_service {
                Some(
                    jm2d_sim::service_run::SimService {
                        name: jm2d_sim::service_run::unique_name("avoiding"),
                        model: a.model.clone(),
                        denoiser_flags: vec!["--inpaint-avoiding".into()],
                        denoisers: a.denoisers,
                        evaluators: a.evaluators,
                        sampler: Jm2dConfig::default(),
                    }
                    .start()?,
                )
            } else {
                None
            };
            Ok(LoadedPlanner {
                den: Box::new(den),
                codec,
                label: a.model.display().to_string(),
                norm: Some((norm.min, norm.max)),
                service,
            })
        }
        PlannerKind::Kde => {
            let demos = make_demos(&DemoArgs {
                per_mode: a.kde_per_mode,
                seed: 0,
                json: false,
                out_dir: a.out_dir.clone(),
            })?;
            let rows = demo_windows(&demos, 2);
            let (den, codec) =
                kde_denoiser(&rows, 0.04, &COND_COORDS, NoiseSchedule::cosine(100)?)?;
            anyhow::ensure!(!a.via_service, "--via-service needs --planner model");
            Ok(LoadedPlanner {
                den: Box::new(Inpainting::new(den, COND_COORDS.to_vec())?),
                codec,
                label: format!("kde({} windows, std 0.04)", rows.len() / X_DIM),
                norm: None,
                service: None,
            })
        }
    }
}

fn load_settings(a: &EvalArgs) -> anyhow::Result<MethodSettings> {
    let mut s = match &a.config {
        Some(p) => toml::from_str::<MethodSettings>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => MethodSettings::default(),
    };
    if let Some(k) = a.steps {
        s.jm2d.steps = k;
    }
    // The protocol's N unless given (a settings file's N counts as given).
    match (a.n, &a.config) {
        (Some(n), _) => s.jm2d.n_chains = n,
        (None, None) => s.jm2d.n_chains = protocol_chains(a.protocol),
        (None, Some(_)) => {}
    }
    s.jm2d.validate()?;
    s.weights
        .validate()
        .map_err(|e| anyhow::anyhow!("settings `weights`: {e}"))?;
    Ok(s)
}

fn load_scenarios(a: &EvalArgs) -> anyhow::Result<Vec<Scenario>> {
    let names: Vec<String> = if a.scenarios.is_empty() {
        BUILTIN.iter().map(|s| s.to_string()).collect()
    } else {
        a.scenarios.clone()
    };
    names
        .iter()
        .map(|n| {
            if BUILTIN.contains(&n.as_str()) {
                Ok(Scenario::builtin(n)?)
            } else {
                Ok(Scenario::load(Path::new(n))?)
            }
        })
        .collect()
}

/// JM2D's nested chains per plan N under `protocol`.
fn protocol_chains(protocol: Protocol) -> usize {
    match protocol {
        Protocol::Default | Protocol::Paper => 100,
    }
}

fn protocol(a: &EvalArgs) -> anyhow::Result<(usize, usize)> {
    let (s, e) = match a.protocol {
        Protocol::Default => (1, 5),
        Protocol::Paper => (5, 100),
    };
    let (s, e) = (a.seeds.unwrap_or(s), a.episodes.unwrap_or(e));
    if s == 0 || e == 0 {
        bail!("`--seeds` and `--episodes` must be at least 1 (got {s} and {e})");
    }
    Ok((s, e))
}

/// One evaluated variant (a method, or a JM2D estimator) on one scenario.
struct Cell {
    variant: String,
    scenario: String,
    summary: Summary,
    episodes: Vec<Vec<EpisodeResult>>,
}

/// Runs `variants` × `scenarios` × seeds × episodes in parallel (rayon); returns one cell each.
fn run_grid(
    planner: &LoadedPlanner,
    variants: &[(String, Method, MethodSettings)],
    scenarios: &[Scenario],
    seeds: usize,
    episodes: usize,
    replan_every: usize,
    base_seed: u64,
) -> anyhow::Result<Vec<Cell>> {
    let tasks: Vec<(usize, usize, usize, usize)> = (0..variants.len())
        .flat_map(|v| {
            (0..scenarios.len()).flat_map(move |s| {
                (0..seeds).flat_map(move |seed| (0..episodes).map(move |e| (v, s, seed, e)))
            })
        })
        .collect();
    let bar = ProgressBar::new(tasks.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {elapsed} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let done = std::sync::atomic::AtomicUsize::new(0);
    let total = tasks.len();
    let started = Instant::now();
    let service_name = planner.service.as_ref().map(|s| s.name().to_string());
    let results: Vec<EpisodeResult> = tasks
        .par_iter()
        .map(|&(v, s, seed, e)| {
            let (_, method, settings) = &variants[v];
            // The same episode seed for every variant and scenario: paired comparisons.
            let ep_seed = derive_seed(derive_seed(base_seed, seed as u64), e as u64);
            let r = match (&service_name, &planner.norm, method) {
                // JM2D through the service: same seeds, so the same plans as in-process.
                (Some(name), Some((lo, hi)), Method::Jm2d) => {
                    let ctx = AvoidingContext {
                        scenario: scenarios[s].clone(),
                        codec_min: lo.clone(),
                        codec_max: hi.clone(),
                        weights: settings.weights,
                    };
                    ServicePlanner::new(
                        name,
                        &ctx,
                        settings.jm2d.clone(),
                        std::time::Duration::from_secs(300),
                    )
                    .and_then(|mut sp| {
                        run_episode_with(
                            &mut |st, sd| sp.plan(st, sd),
                            &scenarios[s],
                            replan_every,
                            ep_seed,
                        )
                    })
                }
                _ => run_episode(
                    planner.den.as_ref(),
                    &planner.codec,
                    &scenarios[s],
                    *method,
                    settings,
                    replan_every,
                    ep_seed,
                ),
            };
            bar.inc(1);
            // The bar is hidden when stderr is not a terminal (background runs): log progress.
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if n.is_multiple_of((total / 20).max(1)) {
                tracing::info!(
                    done = n,
                    total,
                    elapsed_s = started.elapsed().as_secs_f64(),
                    "episodes"
                );
            }
            r
        })
        .collect::<Result<_, _>>()?;
    bar.finish_and_clear();
    let mut cells = Vec::new();
    let mut it = results.into_iter();
    for (name, _, _) in variants {
        for sc in scenarios {
            let per_seed: Vec<Vec<EpisodeResult>> = (0..seeds)
                .map(|_| it.by_ref().take(episodes).collect())
                .collect();
            cells.push(Cell {
                variant: name.clone(),
                scenario: sc.name.clone(),
                summary: summarize(&per_seed),
                episodes: per_seed,
            });
        }
    }
    Ok(cells)
}

fn print_table(title: &str, first: &str, cells: &[Cell], scenarios: &[Scenario]) {
    println!("{title}");
    print!("{first:<14}");
    for sc in scenarios {
        print!(" | {:^24}", sc.name);
    }
    println!();
    print!("{:<14}", "");
    for _ in scenarios {
        print!(" | {:>13} {:>10}", "SSucc.", "#Vio");
    }
    println!();
    let mut variants: Vec<&str> = Vec::new();
    for c in cells {
        if !variants.contains(&c.variant.as_str()) {
            variants.push(&c.variant);
        }
    }
    for v in variants {
        print!("{v:<14}");
        for sc in scenarios {
            if let Some(c) = cells
                .iter()
                .find(|c| c.variant == v && c.scenario == sc.name)
            {
                let s = &c.summary;
                print!(
                    " | {:>6.2} ± {:<4.2} {:>10.2}",
                    s.safe_success, s.safe_success_std, s.violations
                );
            }
        }
        println!();
    }
    println!();
    println!(
        "{:<14} {:<12} {:>8} {:>8} {:>9} {:>8} {:>9} {:>9}",
        "variant", "scenario", "success", "collide", "clipped", "repairs", "no-feas.", "qp-fail"
    );
    for c in cells {
        let s = &c.summary;
        println!(
            "{:<14} {:<12} {:>8.2} {:>8} {:>9} {:>8} {:>9} {:>9}",
            c.variant,
            c.scenario,
            s.success,
            s.collisions,
            s.clipped_actions,
            s.repaired_plans,
            s.failed_repairs,
            s.projection_failures
        );
    }
}

fn cells_json(cells: &[Cell], key: &str) -> serde_json::Value {
    serde_json::Value::Array(
        cells
            .iter()
            .map(|c| {
                json!({key: c.variant, "scenario": c.scenario,
                    "safe_success": c.summary.safe_success,
                    "safe_success_std": c.summary.safe_success_std,
                    "violations": c.summary.violations, "episodes": c.summary.episodes,
                    "success": c.summary.success, "collisions": c.summary.collisions,
                    "plan_ms": c.summary.plan_ms})
            })
            .collect(),
    )
}

/// The `config` object of the JSON output; per-cell diagnostics (collisions, clipped actions,
/// repairs, QP failures, mode entropy) go under `diagnostics` so that `results` keeps exactly the
/// fields of the issue.
fn eval_config(
    a: &EvalArgs,
    planner: &LoadedPlanner,
    settings: &MethodSettings,
    seeds: usize,
    episodes: usize,
    diagnostics: serde_json::Value,
    png: &Path,
) -> serde_json::Value {
    json!({"planner": planner.label, "settings": settings, "seeds": seeds,
        "episodes_per_seed": episodes, "replan_every": a.replan_every, "seed": a.seed,
        "protocol": format!("{:?}", a.protocol).to_lowercase(),
        "threads": rayon::current_num_threads(), "png": png, "diagnostics": diagnostics})
}

fn extras_json(cells: &[Cell], key: &str) -> serde_json::Value {
    serde_json::Value::Array(
        cells
            .iter()
            .map(|c| json!({key: c.variant, "scenario": c.scenario, "summary": c.summary}))
            .collect(),
    )
}

fn eval_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let scenarios = load_scenarios(a)?;
    let (seeds, episodes) = protocol(a)?;
    let methods: Vec<Method> = if a.methods.is_empty() {
        Method::ALL.to_vec()
    } else {
        a.methods
            .iter()
            .map(|m| {
                Method::parse(m).with_context(|| {
                    format!("unknown method `{m}` (planner, jm2d, dpcc, safediffuser, mpd)")
                })
            })
            .collect::<anyhow::Result<_>>()?
    };
    let variants: Vec<(String, Method, MethodSettings)> = methods
        .iter()
        .map(|m| (m.name().to_string(), *m, settings.clone()))
        .collect();
    let cells = run_grid(
        &planner,
        &variants,
        &scenarios,
        seeds,
        episodes,
        a.replan_every,
        a.seed,
    )?;
    let png = a.out_dir.join("eval.png");
    std::fs::create_dir_all(&a.out_dir)?;
    plot_cells(&png, &cells, &scenarios, variants.len())?;
    let wall = started.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            json!({"results": cells_json(&cells, "method"),
                "config": eval_config(a, &planner, &settings, seeds, episodes,
                    extras_json(&cells, "method"), &png),
                "wall_s": wall})
        );
    } else {
        print_table(
            &format!(
                "Table 2 (Avoiding): safe success (mean ± std over {seeds} seeds × {episodes} episodes) and violating steps per episode"
            ),
            "method",
            &cells,
            &scenarios,
        );
        println!(
            "\nplanner {}; wall {wall:.1} s; figure {}",
            planner.label,
            png.display()
        );
    }
    Ok(())
}

fn ablation_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let scenarios = load_scenarios(a)?;
    let (seeds, episodes) = protocol(a)?;
    // Six JM2D variants cost 3× the nested chains of `eval`'s one: the default protocol runs
    // N = 16 and 8 episodes per scenario (flags still override).
    let mut settings = settings;
    let (episodes, n) = match a.protocol {
        Protocol::Default => (a.episodes.unwrap_or(8), a.n.unwrap_or(16)),
        Protocol::Paper => (episodes, settings.jm2d.n_chains),
    };
    if a.config.is_none() || a.n.is_some() {
        settings.jm2d.n_chains = n;
    }
    let mut variants: Vec<(String, Method, MethodSettings)> = [0usize, 1, 2, 5, 10]
        .iter()
        .map(|u| {
            let mut s = settings.clone();
            s.jm2d.estimator = CleanEstimator::UStepTweedie { u: *u };
            (format!("u={u}"), Method::Jm2d, s)
        })
        .collect();
    let mut full = settings.clone();
    full.jm2d.estimator = CleanEstimator::FullChain;
    variants.push(("full".into(), Method::Jm2d, full));
    let cells = run_grid(
        &planner,
        &variants,
        &scenarios,
        seeds,
        episodes,
        a.replan_every,
        a.seed,
    )?;
    let png = a.out_dir.join("ablation_u.png");
    std::fs::create_dir_all(&a.out_dir)?;
    plot_cells(&png, &cells, &scenarios, variants.len())?;
    let wall = started.elapsed().as_secs_f64();
    // The paper's Table 3 / Fig. 8 (b, c): OA = safe success, CA = violating steps per episode,
    // each the mean over the scenarios.
    let summary: Vec<serde_json::Value> = variants
        .iter()
        .map(|(name, _, _)| {
            let own: Vec<&Cell> = cells.iter().filter(|c| &c.variant == name).collect();
            let n = own.len().max(1) as f64;
            json!({"estimator": name,
                "oa": own.iter().map(|c| c.summary.safe_success).sum::<f64>() / n,
                "ca_violations": own.iter().map(|c| c.summary.violations).sum::<f64>() / n,
                "plan_ms": own.iter().map(|c| c.summary.plan_ms).sum::<f64>() / n})
        })
        .collect();
    if a.json {
        println!(
            "{}",
            json!({"results": cells_json(&cells, "estimator"), "summary": summary,
                "config": eval_config(a, &planner, &settings, seeds, episodes,
                    extras_json(&cells, "estimator"), &png),
                "wall_s": wall})
        );
    } else {
        print_table(
            &format!(
                "Table 3 (Avoiding): JM2D by clean-sample estimator ({seeds} seeds × {episodes} episodes)"
            ),
            "estimator",
            &cells,
            &scenarios,
        );
        println!(
            "\nmean over the scenarios: OA (safe success) / CA (violating steps per episode) / ms per plan"
        );
        for row in &summary {
            println!(
                "{:<14} {:.3} / {:.2} / {:.0}",
                row["estimator"].as_str().unwrap_or("?"),
                row["oa"].as_f64().unwrap_or(f64::NAN),
                row["ca_violations"].as_f64().unwrap_or(f64::NAN),
                row["plan_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
        println!(
            "\nplanner {}; wall {wall:.1} s; figure {}",
            planner.label,
            png.display()
        );
    }
    Ok(())
}

fn modes_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let (seeds, episodes) = protocol(a)?;
    let scenarios = vec![Scenario::unconstrained()];
    let variants = vec![("planner".to_string(), Method::Planner, settings.clone())];
    let cells = run_grid(
        &planner,
        &variants,
        &scenarios,
        seeds,
        episodes,
        a.replan_every,
        a.seed,
    )?;
    let png = a.out_dir.join("planner_unconstrained.png");
    std::fs::create_dir_all(&a.out_dir)?;
    plot_cells(&png, &cells, &scenarios, 1)?;
    let s = &cells[0].summary;
    let modes: Vec<Mode> = cells[0]
        .episodes
        .iter()
        .flatten()
        .filter(|e| e.termination == env::Termination::Success)
        .filter_map(|e| e.mode)
        .collect();
    let mut ids: Vec<usize> = modes.iter().map(|m| m.id()).collect();
    ids.sort_unstable();
    ids.dedup();
    let wall = started.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            json!({"success": s.success, "collisions": s.collisions, "episodes": s.episodes,
                "mode_entropy": s.mode_entropy, "modes_seen": ids.len(),
                "config": eval_config(a, &planner, &settings, seeds, episodes,
                    extras_json(&cells, "method"), &png), "wall_s": wall})
        );
    } else {
        println!(
            "planner alone, no test-time constraint: success {:.2} ({} episodes, {} collisions), D3IL mode entropy {:.3}, {} / {N_MODES} modes seen",
            s.success,
            s.episodes,
            s.collisions,
            s.mode_entropy,
            ids.len()
        );
        println!(
            "planner {}; wall {wall:.1} s; figure {}",
            planner.label,
            png.display()
        );
    }
    Ok(())
}

/// One panel: a scenario's constraints and the executed paths (flag: safe success).
struct PanelData {
    title: String,
    scenario: Scenario,
    paths: Vec<(Vec<[f64; 2]>, bool)>,
}

fn plot_cells(
    path: &Path,
    cells: &[Cell],
    scenarios: &[Scenario],
    n_variants: usize,
) -> anyhow::Result<()> {
    // Cells are variant-major; lay them out as rows = scenarios, columns = variants.
    let mut panels = Vec::new();
    for (s, sc) in scenarios.iter().enumerate() {
        for v in 0..n_variants {
            let c = &cells[v * scenarios.len() + s];
            panels.push(PanelData {
                title: format!(
                    "{} / {}: {:.2}",
                    c.variant, c.scenario, c.summary.safe_success
                ),
                scenario: sc.clone(),
                paths: c
                    .episodes
                    .iter()
                    .flatten()
                    .map(|e| (e.path.clone(), e.safe_success))
                    .collect(),
            });
        }
    }
    draw_panels(path, &panels, n_variants)
}

/// Draws panels in a grid of `cols` columns over the workspace x ∈ [0.2, 0.8], y ∈ [−0.32, 0.42]:
/// training obstacles red (with the rod radius), constraints blue, the goal line green, paths
/// green (safe success) or grey (failure).
fn draw_panels(path: &Path, panels: &[PanelData], cols: usize) -> anyhow::Result<()> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let (w, h) = (300u32, 370u32);
    let root = BitMapBackend::new(path, (w * cols as u32, h * rows as u32)).into_drawing_area();
    let e = |err: &dyn std::fmt::Display| anyhow::anyhow!("drawing {}: {err}", path.display());
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let areas = root.split_evenly((rows, cols));
    let (x0, x1, y0, y1) = (0.2, 0.8, -0.32, 0.42);
    for (area, p) in areas.iter().zip(panels) {
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 14))
            .margin(6)
            .x_label_area_size(18)
            .y_label_area_size(28)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(4)
            .y_labels(5)
            .draw()
            .map_err(|x| e(&x))?;
        let disc = |cx: f64, cy: f64, r: f64| -> Vec<(f64, f64)> {
            (0..40)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / 40.0;
                    (cx + r * t.cos(), cy + r * t.sin())
                })
                .collect()
        };
        for c in &p.scenario.constraints {
            match c {
                Constraint::Circle(c) => {
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            disc(c.x, c.y, c.r),
                            BLUE.mix(0.3).filled(),
                        )))
                        .map_err(|x| e(&x))?;
                }
                Constraint::HalfPlane(hp) => {
                    // Shade the violated side on a grid of small squares.
                    let mut cells = Vec::new();
                    let n = 60;
                    for i in 0..n {
                        for j in 0..n {
                            let px = x0 + (x1 - x0) * (i as f64 + 0.5) / n as f64;
                            let py = y0 + (y1 - y0) * (j as f64 + 0.5) / n as f64;
                            if hp.violated([px, py]) {
                                let (dx, dy) = ((x1 - x0) / n as f64, (y1 - y0) / n as f64);
                                cells.push(Rectangle::new(
                                    [
                                        (px - dx / 2.0, py - dy / 2.0),
                                        (px + dx / 2.0, py + dy / 2.0),
                                    ],
                                    BLUE.mix(0.15).filled(),
                                ));
                            }
                        }
                    }
                    chart.draw_series(cells).map_err(|x| e(&x))?;
                }
            }
        }
        for o in OBSTACLES {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    disc(o.x, o.y, o.r),
                    RED.mix(0.6).filled(),
                )))
                .map_err(|x| e(&x))?;
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x0, env::GOAL_Y), (x1, env::GOAL_Y)],
                GREEN.stroke_width(2),
            )))
            .map_err(|x| e(&x))?;
        for (pts, ok) in &p.paths {
            let colour = if *ok {
                RGBColor(30, 150, 60).mix(0.6)
            } else {
                RGBColor(90, 90, 90).mix(0.5)
            };
            chart
                .draw_series(std::iter::once(PathElement::new(
                    pts.iter().map(|q| (q[0], q[1])).collect::<Vec<_>>(),
                    colour,
                )))
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}
