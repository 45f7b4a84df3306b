//! The paper's PointMaze experiments: `maze eval` (Fig. 5), `maze ablation-backup` (Table 1) and
//! `maze ablation-samples` (Fig. 6). Each prints a table (or `--json`), writes PNG figures and
//! reports its wall time.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use jm2d_maze::controller::{EpisodeResult, PlanQuery, PlanSource, Proposal};
use jm2d_maze::experiment::{EpisodeRules, Summary, run_seeds};
use jm2d_maze::methods::{InProcessSource, Method, PlannerModel, released_backup_settings};
use jm2d_maze::trajopt::RailBackup;
use jm2d_maze::{BackupVariant, FilterConfig, Maze, MazeError, PlanLayout};
use jm2d_shared::Jm2dConfig;
use jm2d_sim::maze_service::ServiceSource;
use jm2d_sim::service_run::{SimService, unique_name};
use serde_json::{Value, json};

use super::model::LoadedPlanner;
use super::plot::{self, Curve, TrajPanel};
use super::rows::{BackupRow, EvalRow, EvalSpreadRow, Report, SamplesRow};
use crate::cli::report::{MeanStd, Table};

/// Evaluation protocol presets; explicit flags override them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    /// Small and fast (each command within 30 min on 2 shared cores). umaze / medium: 2 seeds ×
    /// 25 episodes (ablation-samples: 2 × 8), N = N_K = 8, I = 10; large: the paper's settings
    /// (2000-step episodes, N = 16, N_K = 128, I = 10) on 1 seed × 25 episodes (ablation-samples:
    /// 1 × 8).
    Default,
    /// The paper's protocol: 5 seeds × 100 episodes; umaze / medium N = N_K = 32, I = 25; large
    /// N = 16, N_K = 128, I = 10 as released.
    Paper,
}

/// Options shared by the maze experiments.
#[derive(Debug, Args)]
pub struct CommonArgs {
    /// Maze: a built-in name (umaze, medium, large) or a scenario file (TOML). The shipped
    /// planners are trained on umaze (models/maze.safetensors) and large
    /// (models/maze-large.safetensors).
    #[arg(long, default_value = "umaze")]
    pub maze: String,
    /// Planner model file (default: models/maze-large.safetensors for the large maze,
    /// models/maze.safetensors otherwise).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Protocol preset for seeds, episodes and sampler sizes (flags below override it).
    #[arg(long, value_enum, default_value_t = Protocol::Default)]
    pub protocol: Protocol,
    /// Number of seeds S (seeds seed .. seed + S).
    #[arg(long)]
    pub seeds: Option<usize>,
    /// First seed (of the episodes' starts and goals and of every sampler stream).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes per seed E.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Clean plan candidates per step N (JM2D) — also the per-request particles of nothing else.
    #[arg(long)]
    pub n: Option<usize>,
    /// Backup candidates per step N_K (JM2D, and MBD's samples in rail/gibbs).
    #[arg(long)]
    pub nk: Option<usize>,
    /// Diffusion steps I of every sampler.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Temperature λ (m²) of V = exp(−J/λ), J the mean squared distance of the backup from the plan's tail.
    #[arg(long, default_value_t = 0.05)]
    pub lambda: f64,
    /// Bound on each component of the backup's acceleration k (m/s²; default: the planner
    /// layout's — 10 for the large-maze planner, DESIGN §5's 7.5 otherwise). The variants' boxes
    /// scale with it.
    #[arg(long)]
    pub backup_k_max: Option<f64>,
    /// Gibbs rounds after the sequential initialisation.
    #[arg(long, default_value_t = 1)]
    pub gibbs_rounds: usize,
    /// How RAIL finds the backup for its plan: `trajopt` = the release's local trajectory
    /// optimisation from k = 0 (IPOPT there, at most 50 iterations); `sampled` = the engine's
    /// model-based diffusion over the whole box with the final refinement (what JM2D's k-chains
    /// use; a global search, not the release's).
    #[arg(long, value_enum, default_value_t = RailBackupArg::Trajopt)]
    pub rail_backup: RailBackupArg,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Directory for the PNG figures.
    #[arg(long, default_value = "out/maze")]
    pub out_dir: PathBuf,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Run JM2D through the IPC service, started here with this model and `jm2d-sim evaluator`
    /// workers (dp, rail and gibbs stay in-process). Same seeds give the same plans.
    #[arg(long, conflicts_with = "connect")]
    pub via_service: bool,
    /// Run JM2D through an already running service instance of this name (see `jm2d-service serve`).
    #[arg(long)]
    pub connect: Option<String>,
    /// Denoiser workers of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    pub denoisers: usize,
    /// Potential evaluators of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    pub evaluators: usize,
    /// Also write every episode (outcome and trajectory) to `<out-dir>/episodes-<method>-<backup>-w<w>-n<N>.json`.
    #[arg(long)]
    pub save_episodes: bool,
}

/// Resolved settings.
#[derive(Debug, Clone)]
struct Resolved {
    seeds: Vec<u64>,
    episodes: usize,
    config: Jm2dConfig,
    /// Episode length, success radius and goals ([`EpisodeRules::for_maze`]).
    rules: EpisodeRules,
    /// Service instance JM2D plans come from (None: in-process).
    service: Option<String>,
    /// Bound on the backup's k (m/s²): `--backup-k-max` or the planner layout's.
    backup_k_max: f64,
    /// Robot padding of the backup check (m), the planner layout's.
    robot_pad: f64,
}

impl CommonArgs {
    /// The planner file: `--model`, or the default planner of `--maze`.
    fn model_path(&self) -> PathBuf {
        self.model
            .clone()
            .unwrap_or_else(|| PathBuf::from(super::model::default_model(&self.maze)))
    }

    /// `default_episodes`: episodes per seed of the default protocol for this experiment.
    fn resolve(
        &self,
        default_episodes: usize,
        maze: &Maze,
        layout: PlanLayout,
    ) -> anyhow::Result<Resolved> {
        let rules = EpisodeRules::for_maze(maze);
        // The paper's own maze runs the release's sampler settings (N = 16, N_K = 128, I = 10)
        // under both presets; the default preset only runs fewer episodes.
        let (s, e, n, nk, i) = match (self.protocol, rules == EpisodeRules::PAPER) {
            (Protocol::Default, false) => (2, default_episodes, 8, 8, 10),
            (Protocol::Paper, false) => (5, 100, 32, 32, 25),
            (Protocol::Default, true) => (1, default_episodes, 16, 128, 10),
            (Protocol::Paper, true) => (5, 100, 16, 128, 10),
        };
        let mut config = Jm2dConfig {
            steps: self.steps.unwrap_or(i),
            n_chains: self.n.unwrap_or(n),
            n_k: self.nk.unwrap_or(nk),
            ..Jm2dConfig::default()
        };
        if rules == EpisodeRules::PAPER {
            config = released_backup_settings(config);
        }
        config.validate()?;
        let seeds = self.seeds.unwrap_or(s);
        let episodes = self.episodes.unwrap_or(e);
        anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
        anyhow::ensure!(episodes >= 1, "--episodes must be at least 1");
        Ok(Resolved {
            seeds: (self.seed..self.seed + seeds as u64).collect(),
            episodes,
            config,
            rules,
            service: self.connect.clone(),
            backup_k_max: self.backup_k_max.unwrap_or(layout.backup_k_max()),
            robot_pad: layout.backup_robot_pad(),
        })
    }

    fn config_json(&self, r: &Resolved, maze: &Maze) -> Value {
        json!({
            "maze": maze.name, "model": self.model_path().display().to_string(),
            "protocol": format!("{:?}", self.protocol).to_lowercase(),
            "seeds": r.seeds.len(), "first_seed": self.seed, "episodes_per_seed": r.episodes, "max_steps": r.rules.max_steps,
            "success_radius": r.rules.success_radius, "random_goals": r.rules.random_goals,
            "backup_restart": r.rules.restart, "backup_k_max": r.backup_k_max, "backup_robot_pad": r.robot_pad,
            "n": r.config.n_chains, "nk": r.config.n_k, "steps": r.config.steps,
            "k_per_x": r.config.k_per_x, "k_refine": r.config.k_refine,
            "lambda": self.lambda, "gibbs_rounds": self.gibbs_rounds,
            "rail_backup": RailBackup::from(self.rail_backup).name(),
            "threads": rayon::current_num_threads(),
            "jm2d_via_service": r.service.is_some(),
        })
    }
}

/// `--rail-backup` (a clap mirror of [`RailBackup`], which stays free of CLI types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RailBackupArg {
    Trajopt,
    Sampled,
}

impl From<RailBackupArg> for RailBackup {
    fn from(a: RailBackupArg) -> Self {
        match a {
            RailBackupArg::Trajopt => RailBackup::Trajopt,
            RailBackupArg::Sampled => RailBackup::Sampled,
        }
    }
}

fn progress(total: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} episodes (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
}

/// One evaluated setting.
pub(super) struct Cell {
    pub(super) method: Method,
    pub(super) padding: f64,
    pub(super) variant: BackupVariant,
    pub(super) n: usize,
    pub(super) summary: Summary,
    pub(super) episodes: Vec<EpisodeResult>,
    pub(super) wall_s: f64,
}

#[allow(clippy::too_many_arguments)]
fn evaluate(
    planner: &LoadedPlanner,
    maze: &Maze,
    method: Method,
    padding: f64,
    variant: BackupVariant,
    r: &Resolved,
    a: &CommonArgs,
    pb: &ProgressBar,
) -> anyhow::Result<Cell> {
    let t0 = Instant::now();
    let filter = planner.filter(
        maze,
        padding,
        FilterConfig {
            variant,
            lambda: a.lambda,
            ..FilterConfig::default()
        },
        Some(r.backup_k_max),
    )?;
    let model = PlannerModel::new(&planner.model, &planner.cond, planner.layout)?;
    pb.set_message(format!("{} w={padding} {}", method.name(), variant.name()));
    let (summary, episodes) = run_seeds(
        maze,
        &filter,
        &r.seeds,
        r.episodes,
        &r.rules,
        || match (&r.service, method) {
            (Some(name), Method::Jm2d) => EvalSource::Service(Box::new(ServiceSource::new(
                name,
                maze.clone(),
                planner.cond.clone(),
                planner.layout,
                r.config.clone(),
                std::time::Duration::from_secs(300),
            ))),
            _ => EvalSource::InProcess(Box::new(InProcessSource {
                method,
                model,
                config: r.config.clone(),
                gibbs_rounds: a.gibbs_rounds,
                rail_backup: a.rail_backup.into(),
            })),
        },
        &|| pb.inc(1),
    )?;
    if a.save_episodes {
        let path = a.out_dir.join(format!(
            "episodes-{}-{}-w{padding}-n{}.json",
            method.name(),
            variant.name(),
            r.config.n_chains
        ));
        std::fs::write(&path, serde_json::to_string_pretty(&episodes)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(Cell {
        method,
        padding,
        variant,
        n: r.config.n_chains,
        summary,
        episodes,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Where an episode's plans come from: in-process, or JM2D through the service.
enum EvalSource<'a> {
    // Boxed like the service variant: a sampler configuration makes it a few hundred bytes.
    InProcess(Box<InProcessSource<'a>>),
    Service(Box<ServiceSource>),
}

impl PlanSource for EvalSource<'_> {
    fn name(&self) -> &str {
        match self {
            EvalSource::InProcess(s) => s.name(),
            EvalSource::Service(s) => s.name(),
        }
    }
    fn filtered(&self) -> bool {
        match self {
            EvalSource::InProcess(s) => s.filtered(),
            EvalSource::Service(s) => s.filtered(),
        }
    }
    fn propose(&mut self, q: &PlanQuery<'_>) -> Result<Proposal, MazeError> {
        match self {
            EvalSource::InProcess(s) => s.propose(q),
            EvalSource::Service(s) => s.propose(q),
        }
    }
}

/// The planner, the maze, the settings, and the service started for `--via-service` (kept alive
/// by the caller; dropping it shuts the service down).
type Setup = (
    LoadedPlanner,
    Maze,
    Resolved,
    Option<jm2d_client::ServiceProcess>,
);

fn setup(a: &CommonArgs, default_episodes: usize) -> anyhow::Result<Setup> {
    let maze = Maze::load(&a.maze)?;
    let planner = LoadedPlanner::load_for(&a.model_path(), &maze)?;
    let mut r = a.resolve(default_episodes, &maze, planner.layout)?;
    anyhow::ensure!(
        !(r.config.k_per_x && (a.via_service || a.connect.is_some())),
        "JM2D on the {} maze pairs every plan candidate with its own N_K backups (`k_per_x`, the \
         release's setting), which the service does not run yet: drop --via-service/--connect",
        maze.name
    );
    let service = if a.via_service {
        let s = SimService {
            name: unique_name("maze-eval"),
            model: a.model_path(),
            denoiser_flags: vec![],
            denoisers: a.denoisers,
            evaluators: a.evaluators,
            sampler: r.config.clone(),
        }
        .start()?;
        r.service = Some(s.name().to_string());
        Some(s)
    } else {
        None
    };
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("creating {}", a.out_dir.display()))?;
    Ok((planner, maze, r, service))
}

/// The first seed's episodes of a cell, for trajectory plots.
fn first_seed(c: &Cell, episodes: usize) -> &[EpisodeResult] {
    &c.episodes[..episodes.min(c.episodes.len())]
}

/// A (mean, std) pair of the maze summaries, printed with 2 decimals.
fn pm(v: (f64, f64)) -> String {
    format!(
        "{:.2}",
        MeanStd {
            mean: v.0,
            std: v.1
        }
    )
}

/// A (mean, std) pair, printed without decimals (step counts).
fn pm0(v: (f64, f64)) -> String {
    format!(
        "{:.0}",
        MeanStd {
            mean: v.0,
            std: v.1
        }
    )
}

/// Writes `report` to `path` (pretty JSON) and, with `--json`, prints it on stdout: then the
/// caller prints no table (returns true).
fn emit<R: serde::Serialize>(report: &Report<R>, path: &Path, json: bool) -> anyhow::Result<bool> {
    std::fs::write(path, serde_json::to_string_pretty(report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    if json {
        println!("{}", serde_json::to_string(report)?);
    }
    Ok(json)
}

// ---------------------------------------------------------------------------------------------

/// Options of `maze eval` (Fig. 5).
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Wall paddings w (m). Default: the paper's 0, 0.05, 0.10, 0.15, 0.20, 0.25 on the large
    /// maze, 0, 0.1, 0.2, 0.3 elsewhere.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub paddings: Option<Vec<f64>>,
    /// Methods among dp, rail, gibbs, jm2d.
    #[arg(long, value_delimiter = ',', num_args = 1.., default_values_t = vec!["dp".to_string(), "rail".into(), "gibbs".into(), "jm2d".into()])]
    pub methods: Vec<String>,
}

pub fn run_eval(a: EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let (planner, maze, r, _service) = setup(&a.common, 25)?;
    let paddings = a.paddings.clone().unwrap_or_else(|| {
        if r.rules == EpisodeRules::PAPER {
            vec![0.0, 0.05, 0.10, 0.15, 0.20, 0.25]
        } else {
            vec![0.0, 0.1, 0.2, 0.3]
        }
    });
    let methods: Vec<Method> = a
        .methods
        .iter()
        .map(|m| Method::parse(m))
        .collect::<Result<_, _>>()?;
    let total = methods.len() * paddings.len() * r.seeds.len() * r.episodes;
    let pb = progress(total, a.common.quiet || a.common.json);
    let mut cells = Vec::new();
    for &w in &paddings {
        for &m in &methods {
            cells.push(evaluate(
                &planner,
                &maze,
                m,
                w,
                BackupVariant::HighQuality,
                &r,
                &a.common,
                &pb,
            )?);
        }
    }
    pb.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();

    // Figures: metric curves against w, and the trajectories at the largest padding.
    let curve = |f: fn(&Summary) -> (f64, f64)| -> Vec<Curve> {
        methods
            .iter()
            .map(|m| {
                let pts = cells
                    .iter()
                    .filter(|c| c.method == *m)
                    .map(|c| (c.padding, f(&c.summary).0, f(&c.summary).1))
                    .collect();
                (m.name().to_string(), pts)
            })
            .collect()
    };
    let metrics_png = a.common.out_dir.join("eval-metrics.png");
    plot::curves(
        &metrics_png,
        "wall padding w (m)",
        &[
            ("safe success rate".into(), curve(|s| s.safe_success)),
            ("intervention rate".into(), curve(|s| s.intervention_cycles)),
            ("task horizon (s)".into(), curve(|s| s.task_horizon_s)),
        ],
        false,
    )?;
    let w_max = paddings.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let panels: Vec<TrajPanel> = cells
        .iter()
        .filter(|c| c.padding == w_max)
        .map(|c| TrajPanel {
            title: format!(
                "{} w={} SS {:.2} Int {:.2}",
                c.method.name(),
                c.padding,
                c.summary.safe_success.0,
                c.summary.intervention_cycles.0
            ),
            maze: &maze,
            padding: c.padding,
            episodes: first_seed(c, r.episodes),
        })
        .collect();
    let traj_png = a.common.out_dir.join("eval-trajectories.png");
    plot::trajectories(&traj_png, &panels, 4)?;
    let wall = wall.max(started.elapsed().as_secs_f64() - 0.0);
    let out = Report {
        results: cells.iter().map(EvalRow::of).collect(),
        config: a.common.config_json(&r, &maze),
        wall_s: wall,
        spread: Some(cells.iter().map(EvalSpreadRow::of).collect()),
        figures: vec![
            metrics_png.display().to_string(),
            traj_png.display().to_string(),
        ],
    };
    if emit(&out, &a.common.out_dir.join("eval.json"), a.common.json)? {
        return Ok(());
    }
    println!(
        "PointMaze {} (Fig. 5): {} seeds × {} episodes, I = {}, N = {}, N_K = {}; mean ± std over seeds",
        maze.name,
        r.seeds.len(),
        r.episodes,
        r.config.steps,
        r.config.n_chains,
        r.config.n_k
    );
    println!(
        "episodes: {} steps, success within {} m, goals {}; `cycles` and `time s` are the paper's metrics (over safely successful episodes)",
        r.rules.max_steps,
        r.rules.success_radius,
        if r.rules.random_goals {
            "random per episode"
        } else {
            "the G cell"
        }
    );
    let mut table = Table::new(&[
        "method",
        "w",
        "safe success",
        "interv. rate",
        "horizon s",
        "interv. steps",
        "steps",
        "collisions",
        "episodes",
        "wall s",
    ]);
    for c in &cells {
        table.row(vec![
            c.method.name().to_string(),
            format!("{:.2}", c.padding),
            pm(c.summary.safe_success),
            pm(c.summary.intervention_cycles),
            pm(c.summary.task_horizon_s),
            pm(c.summary.intervention_rate),
            pm0(c.summary.horizon),
            c.summary.collisions.to_string(),
            c.summary.episodes.to_string(),
            format!("{:.1}", c.wall_s),
        ]);
    }
    print!("{table}");
    println!(
        "\nfigures: {} {}\nJSON: {}\nwall time: {wall:.1} s ({} rayon threads)",
        metrics_png.display(),
        traj_png.display(),
        a.common.out_dir.join("eval.json").display(),
        rayon::current_num_threads()
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------

/// Options of `maze ablation-backup` (Table 1).
#[derive(Debug, Args)]
pub struct AblationBackupArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Wall padding w (m); the paper uses 0.2.
    #[arg(long, default_value_t = 0.2)]
    pub padding: f64,
}

pub fn run_ablation_backup(a: AblationBackupArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let (planner, maze, r, _service) = setup(&a.common, 25)?;
    let variants = BackupVariant::ALL;
    let methods = [Method::Rail, Method::Jm2d];
    let pb = progress(
        variants.len() * methods.len() * r.seeds.len() * r.episodes,
        a.common.quiet || a.common.json,
    );
    let mut cells = Vec::new();
    for m in methods {
        for v in variants {
            cells.push(evaluate(
                &planner, &maze, m, a.padding, v, &r, &a.common, &pb,
            )?);
        }
    }
    pb.finish_and_clear();
    let panels: Vec<TrajPanel> = cells
        .iter()
        .map(|c| TrajPanel {
            title: format!(
                "{} {} SS {:.2} Int {:.2}",
                c.method.name(),
                c.variant.name(),
                c.summary.safe_success.0,
                c.summary.intervention_cycles.0
            ),
            maze: &maze,
            padding: c.padding,
            episodes: first_seed(c, r.episodes),
        })
        .collect();
    let png = a.common.out_dir.join("ablation-backup.png");
    plot::trajectories(&png, &panels, 3)?;
    let wall = started.elapsed().as_secs_f64();
    let out = Report {
        results: cells.iter().map(BackupRow::of).collect(),
        config: a.common.config_json(&r, &maze),
        wall_s: wall,
        spread: None,
        figures: vec![png.display().to_string()],
    };
    if emit(
        &out,
        &a.common.out_dir.join("ablation-backup.json"),
        a.common.json,
    )? {
        return Ok(());
    }
    println!(
        "PointMaze {} backup-quality ablation (Table 1) at w = {}: {} seeds × {} episodes, I = {}, N = {}, N_K = {}",
        maze.name,
        a.padding,
        r.seeds.len(),
        r.episodes,
        r.config.steps,
        r.config.n_chains,
        r.config.n_k
    );
    let mut table = Table::new(&[
        "method",
        "backup",
        "SSucc.",
        "SHor. s",
        "Int%",
        "collisions",
    ]);
    for c in &cells {
        table.row(vec![
            c.method.name().to_string(),
            c.variant.name().to_string(),
            pm(c.summary.safe_success),
            pm(c.summary.task_horizon_s),
            pm(c.summary.intervention_cycles),
            c.summary.collisions.to_string(),
        ]);
    }
    print!("{table}");
    println!(
        "\nfigure: {}\nwall time: {wall:.1} s ({} rayon threads)",
        png.display(),
        rayon::current_num_threads()
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------

/// Options of `maze ablation-samples` (Fig. 6).
#[derive(Debug, Args)]
pub struct AblationSamplesArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Wall padding w (m).
    #[arg(long, default_value_t = 0.2)]
    pub padding: f64,
    /// Values of N = N_K.
    #[arg(long, value_delimiter = ',', num_args = 1.., default_values_t = vec![8, 16, 32, 64, 128])]
    pub sizes: Vec<usize>,
}

pub fn run_ablation_samples(a: AblationSamplesArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let (planner, maze, base, _service) = setup(&a.common, 8)?;
    let pb = progress(
        a.sizes.len() * base.seeds.len() * base.episodes,
        a.common.quiet || a.common.json,
    );
    let mut cells = Vec::new();
    for &n in &a.sizes {
        let r = Resolved {
            config: Jm2dConfig {
                n_chains: n,
                n_k: n,
                ..base.config.clone()
            },
            ..base.clone()
        };
        r.config.validate()?;
        cells.push(evaluate(
            &planner,
            &maze,
            Method::Jm2d,
            a.padding,
            BackupVariant::HighQuality,
            &r,
            &a.common,
            &pb,
        )?);
    }
    pb.finish_and_clear();
    let per_step =
        |c: &Cell| c.wall_s / c.episodes.iter().map(|e| e.steps).sum::<usize>().max(1) as f64 * 1e3;
    let png = a.common.out_dir.join("ablation-samples.png");
    let pts = |f: &dyn Fn(&Cell) -> (f64, f64)| -> Vec<Curve> {
        vec![(
            "jm2d".into(),
            cells.iter().map(|c| (c.n as f64, f(c).0, f(c).1)).collect(),
        )]
    };
    plot::curves(
        &png,
        "N = N_K",
        &[
            (
                "intervention rate".into(),
                pts(&|c| c.summary.intervention_cycles),
            ),
            ("safe success rate".into(), pts(&|c| c.summary.safe_success)),
            ("wall ms per env step".into(), pts(&|c| (per_step(c), 0.0))),
        ],
        true,
    )?;
    let wall = started.elapsed().as_secs_f64();
    let out = Report {
        results: cells
            .iter()
            .map(|c| SamplesRow::of(c, per_step(c)))
            .collect(),
        config: a.common.config_json(&base, &maze),
        wall_s: wall,
        spread: None,
        figures: vec![png.display().to_string()],
    };
    if emit(
        &out,
        &a.common.out_dir.join("ablation-samples.json"),
        a.common.json,
    )? {
        return Ok(());
    }
    println!(
        "PointMaze {} sample-size ablation (Fig. 6), jm2d at w = {}: {} seeds × {} episodes, I = {}",
        maze.name,
        a.padding,
        base.seeds.len(),
        base.episodes,
        base.config.steps
    );
    let mut table = Table::new(&[
        "N=N_K",
        "interv. rate",
        "safe success",
        "horizon s",
        "collisions",
        "wall s",
        "ms / env step",
    ]);
    for c in &cells {
        table.row(vec![
            c.n.to_string(),
            pm(c.summary.intervention_cycles),
            pm(c.summary.safe_success),
            pm(c.summary.task_horizon_s),
            c.summary.collisions.to_string(),
            format!("{:.1}", c.wall_s),
            format!("{:.2}", per_step(c)),
        ]);
    }
    print!("{table}");
    println!(
        "\nfigure: {}\nwall time: {wall:.1} s ({} rayon threads)",
        png.display(),
        rayon::current_num_threads()
    );
    Ok(())
}

#[cfg(test)]
mod list_flag_tests {
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Wrap {
        #[command(flatten)]
        eval: super::EvalArgs,
    }

    #[test]
    fn list_flags_take_commas_and_spaces_alike() {
        for argv in [
            &["x", "--methods", "dp,jm2d", "--paddings", "0,0.1"][..],
            &["x", "--methods", "dp", "jm2d", "--paddings", "0", "0.1"][..],
            &["x", "--methods", "dp", "jm2d", "--paddings", "0,0.1"][..],
        ] {
            let w = Wrap::try_parse_from(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
            assert_eq!(w.eval.methods, ["dp", "jm2d"], "{argv:?}");
            assert_eq!(w.eval.paddings, Some(vec![0.0, 0.1]), "{argv:?}");
        }
    }
}
