//! `jm2d-sim maze plan`: what a method proposes from one given state, and what the safety filter
//! makes of it — for looking into a closed-loop failure without running the whole episode.
//!
//! Each proposal (one per seed) is rolled out through the plant: where its executed head and its
//! whole horizon end, whether the head stays clear of the padded walls, whether its backup k is
//! safe from the head's end, i.e. whether the filter would execute it.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use jm2d_maze::controller::{PlanQuery, PlanSource};
use jm2d_maze::demos::condition;
use jm2d_maze::dynamics::{DT, State, step};
use jm2d_maze::{BackupVariant, FilterConfig};
use serde::Serialize;

use super::bench::ReplanSampler;
use super::model::load_maze_and_planner;

/// Options of `maze plan`.
#[derive(Debug, Args)]
pub struct PlanArgs {
    /// Maze (built-in name or scenario file).
    #[arg(long, default_value = "large")]
    pub maze: String,
    /// Planner file (default: models/maze-large.safetensors for large, else models/maze.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Robot position x y (m).
    #[arg(long, num_args = 2, allow_negative_numbers = true, required = true)]
    pub pos: Vec<f64>,
    /// Robot velocity vx vy (m/s); the previous observation is taken one step (DT) back along it.
    #[arg(long, num_args = 2, allow_negative_numbers = true, default_values_t = [0.0, 0.0])]
    pub vel: Vec<f64>,
    /// Goal x y (m).
    #[arg(long, num_args = 2, allow_negative_numbers = true, required = true)]
    pub goal: Vec<f64>,
    /// Wall padding w (m).
    #[arg(long, default_value_t = 0.0)]
    pub padding: f64,
    /// Backup family (paper Table 1): high-quality, x+y+ or x-y-.
    #[arg(long, value_enum, default_value_t = BackupArg::HighQuality)]
    pub backup: BackupArg,
    #[command(flatten)]
    pub sampler: ReplanSampler,
    /// Proposals to draw (seeds seed .. seed + proposals).
    #[arg(long, default_value_t = 8)]
    pub proposals: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One proposal as the filter sees it.
#[derive(Debug, Serialize)]
struct ProposalRow {
    seed: u64,
    /// Position after the executed head (m).
    head_end: [f64; 2],
    /// Speed there (m/s).
    head_end_speed: f64,
    /// Position after the whole horizon (m), rolled out open loop.
    plan_end: [f64; 2],
    /// Backup parameter (m/s², filtered methods).
    k: Option<[f64; 2]>,
    /// J(k | x): mean squared deviation (m²) of that backup from the plan's tail (filtered
    /// methods), to compare with the potential's temperature λ.
    j: Option<f64>,
    head_safe: bool,
    backup_safe: bool,
    /// Whether the filter executes the plan (DP alone: always).
    accepted: bool,
}

/// `--backup` (a clap mirror of [`BackupVariant`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BackupArg {
    HighQuality,
    #[value(name = "x+y+")]
    XPlusYPlus,
    #[value(name = "x-y-")]
    XMinusYMinus,
}

impl From<BackupArg> for BackupVariant {
    fn from(a: BackupArg) -> Self {
        match a {
            BackupArg::HighQuality => BackupVariant::HighQuality,
            BackupArg::XPlusYPlus => BackupVariant::XPlusYPlus,
            BackupArg::XMinusYMinus => BackupVariant::XMinusYMinus,
        }
    }
}

fn pair(v: &[f64], flag: &str) -> anyhow::Result<[f64; 2]> {
    match v {
        [a, b] if a.is_finite() && b.is_finite() => Ok([*a, *b]),
        _ => anyhow::bail!("`--{flag}` needs two finite numbers, got {v:?}"),
    }
}

pub fn run(a: PlanArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.proposals >= 1, "`--proposals` must be at least 1");
    let (pos, vel, goal) = (
        pair(&a.pos, "pos")?,
        pair(&a.vel, "vel")?,
        pair(&a.goal, "goal")?,
    );
    let (maze, model, planner) = load_maze_and_planner(&a.maze, a.model.as_deref())?;
    let config = FilterConfig {
        variant: a.backup.into(),
        ..FilterConfig::default()
    };
    let filter = planner.filter(&maze, a.padding, config, None)?;
    let mut source = a.sampler.source(&planner)?;
    let method = source.method;
    let state = State { pos, vel };
    let prev = State {
        pos: [pos[0] - vel[0] * DT, pos[1] - vel[1] * DT],
        vel,
    };
    if filter
        .walls
        .segment_hits(prev.pos, state.pos, jm2d_maze::dynamics::RADIUS)
    {
        anyhow::bail!(
            "`--pos` {pos:?} (or one step back along `--vel`) touches the walls padded by {}",
            a.padding
        );
    }
    let mut rows = Vec::new();
    for seed in a.seed..a.seed + a.proposals {
        let q = PlanQuery {
            cond: condition(&prev, &state, goal),
            state,
            seed,
            filter: &filter,
        };
        let p = source.propose(&q)?;
        let r = filter.rollout(&state, &p.actions);
        let plan_end = p.actions.iter().fold(state, |s, u| step(&s, *u)).pos;
        let backup_safe = p.k.is_some_and(|k| filter.backup_safe(&r.end, k));
        let accepted = !source.filtered() || (r.prefix_safe && backup_safe);
        rows.push(ProposalRow {
            seed,
            head_end: r.end.pos,
            head_end_speed: r.end.vel[0].hypot(r.end.vel[1]),
            plan_end,
            k: p.k,
            j: p.k.map(|k| r.j(k)),
            head_safe: r.prefix_safe,
            backup_safe,
            accepted,
        });
    }
    if a.json {
        let out = serde_json::json!({
            "maze": maze.name, "model": model.display().to_string(), "method": method.name(),
            "pos": pos, "vel": vel, "goal": goal, "padding": a.padding,
            "backup": filter.config.variant.name(), "lambda": filter.config.lambda, "proposals": rows,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} from ({:.2}, {:.2}) at ({:.2}, {:.2}) m/s to ({:.2}, {:.2}), w = {}, {} backup (λ = {} m²):",
        method.name(),
        pos[0],
        pos[1],
        vel[0],
        vel[1],
        goal[0],
        goal[1],
        a.padding,
        filter.config.variant.name(),
        filter.config.lambda
    );
    println!(
        "{:>5} {:>14} {:>6} {:>14} {:>16} {:>9} {:>5} {:>6} {:>8}",
        "seed", "head end", "speed", "plan end", "k", "J m²", "head", "backup", "accepted"
    );
    let xy = |p: [f64; 2]| format!("({:.2}, {:.2})", p[0], p[1]);
    for r in &rows {
        println!(
            "{:>5} {:>14} {:>6.2} {:>14} {:>16} {:>9} {:>5} {:>6} {:>8}",
            r.seed,
            xy(r.head_end),
            r.head_end_speed,
            xy(r.plan_end),
            r.k.map_or("-".to_string(), xy),
            r.j.map_or("-".to_string(), |j| format!("{j:.2e}")),
            r.head_safe,
            r.backup_safe,
            r.accepted
        );
    }
    let accepted = rows.iter().filter(|r| r.accepted).count();
    println!("accepted {accepted} / {}", rows.len());
    Ok(())
}
