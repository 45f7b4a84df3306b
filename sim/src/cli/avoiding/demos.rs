//! `avoiding demos`: the scripted demonstrations in all 24 modes and their statistics.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use jm2d_avoiding::demo_set::DemoSet;
use jm2d_avoiding::env::{self};
use jm2d_avoiding::expert::{Demo, ExpertStyle, LateGaps, PassDensity, demonstrations_styled};
use jm2d_avoiding::kde::demo_windows;
use jm2d_avoiding::modes::{Mode, N_MODES, mode_entropy};
use jm2d_avoiding::plan::X_DIM;
use jm2d_avoiding::scenario::{Scenario, admitted_shares};
use rand::SeedableRng;
use serde_json::json;

use super::plot::{PanelData, draw_panels};
use super::report::{admitted_json, admitted_line};

/// Options of the demonstrations.
#[derive(Debug, Args, Clone)]
pub(super) struct DemoArgs {
    /// Demonstrations per mode (24 modes).
    #[arg(long, default_value_t = 20)]
    pub(super) per_mode: usize,
    /// Seed of the expert's random choices (pass-through x and speed).
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Density of the expert's pass-through x in each gap.
    #[arg(long, value_enum, default_value_t = PassesFlag::NearCentre)]
    pub(super) passes: PassesFlag,
    /// Share of level approaches (0..=1) decided late: head for a provisional pass-through x, then
    /// turn towards the final one (first level: same gap, at y ∈ [−0.25, −0.20], or on the way up
    /// after a delayed turn; later levels: any gap) (`ExpertStyle::late_share`; 0: every approach
    /// direct).
    #[arg(long, default_value_t = 0.0)]
    pub(super) late_share: f64,
    /// Levels (from the first, 1..=3) whose approach may be decided late (`--late-share`).
    #[arg(long, default_value_t = 1)]
    pub(super) late_levels: usize,
    /// The first level (1..=`--late-levels`) whose approach may be decided late: levels
    /// `--late-from` ..= `--late-levels` are (`ExpertStyle::late_from`; 3 with `--late-levels 3`:
    /// the third level only).
    #[arg(long, default_value_t = 1)]
    pub(super) late_from: usize,
    /// Gaps a late decision at the second or third level may provisionally head for
    /// (`ExpertStyle::late_gaps`).
    #[arg(long, value_enum, default_value_t = LateGapsFlag::Any)]
    pub(super) late_gaps: LateGapsFlag,
    /// Share of demonstrations (0..=1) whose first turn starts late: straight up from the start
    /// to y ∈ [−0.26, −0.21], then to the first pass-through x (`ExpertStyle::delay_share`).
    #[arg(long, default_value_t = 0.0)]
    pub(super) delay_share: f64,
    /// Add the demonstrations of this demonstration set (TOML: `per_mode`, `seed`, `[style]`;
    /// e.g. sim/scenarios/avoiding/demos/late-decisions.toml) to those of the flags above;
    /// repeat the flag for several sets.
    #[arg(long, value_name = "FILE")]
    pub(super) extra_demos: Vec<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub(super) json: bool,
    /// Directory for the PNG of the demonstrations.
    #[arg(long, default_value = "out/avoiding")]
    pub(super) out_dir: PathBuf,
}

/// `--passes`: how the expert draws a gap's pass-through x.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum PassesFlag {
    /// Densest on the side nearer the centre line (triangular); the shipped planner's data.
    NearCentre,
    /// Uniform over each gap (the data of the planners before it).
    Uniform,
    /// Near-centre, except a wide berth round the first obstacle (densest on the far side of its
    /// gaps; `PassDensity::WideFirst`).
    WideFirst,
    /// Near-centre, except uniform over the first obstacle's gaps (`PassDensity::UniformFirst`).
    UniformFirst,
}

/// `--late-gaps`: where a late decision may provisionally head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum LateGapsFlag {
    /// Any gap of the level (the late-decision planner's data).
    Any,
    /// The final gap or a neighbour of it (no turns across the arena between rows).
    Adjacent,
}

impl From<LateGapsFlag> for LateGaps {
    fn from(g: LateGapsFlag) -> Self {
        match g {
            LateGapsFlag::Any => Self::Any,
            LateGapsFlag::Adjacent => Self::Adjacent,
        }
    }
}

impl From<PassesFlag> for PassDensity {
    fn from(p: PassesFlag) -> Self {
        match p {
            PassesFlag::NearCentre => Self::NearCentre,
            PassesFlag::Uniform => Self::Uniform,
            PassesFlag::WideFirst => Self::WideFirst,
            PassesFlag::UniformFirst => Self::UniformFirst,
        }
    }
}

impl DemoArgs {
    /// The expert style of these flags.
    pub(super) fn style(&self) -> ExpertStyle {
        ExpertStyle {
            passes: self.passes.into(),
            late_share: self.late_share,
            late_levels: self.late_levels,
            late_from: self.late_from,
            delay_share: self.delay_share,
            late_gaps: self.late_gaps.into(),
        }
    }
}

/// The demonstrations of the flags followed by those of each `--extra-demos` set.
pub(super) fn make_demos(a: &DemoArgs) -> anyhow::Result<Vec<Demo>> {
    Ok(make_demos_and_sets(a)?.0)
}

/// The `--extra-demos` sets as loaded, each with its file's path.
pub(super) type ExtraSets = Vec<(PathBuf, DemoSet)>;

/// As [`make_demos`], also returning the `--extra-demos` sets as loaded, so a caller recording
/// them reads each file once.
pub(super) fn make_demos_and_sets(a: &DemoArgs) -> anyhow::Result<(Vec<Demo>, ExtraSets)> {
    if a.per_mode == 0 {
        bail!("`--per-mode` must be at least 1");
    }
    let style = a.style();
    check_style(&style, "--")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let mut demos = demonstrations_styled(a.per_mode, &style, &mut rng)?;
    let sets = a
        .extra_demos
        .iter()
        .map(|p| Ok((p.clone(), DemoSet::load(p)?)))
        .collect::<anyhow::Result<ExtraSets>>()?;
    for (path, set) in &sets {
        demos.extend(set.demonstrations(path)?);
    }
    Ok((demos, sets))
}

/// Range checks of an expert style given on the command line; `flag_prefix` is what precedes
/// the option names (`--` for `avoiding demos` / `train`, `--kde-` for `--planner kde`), so the
/// error names the flag the user typed.
pub(super) fn check_style(style: &ExpertStyle, flag_prefix: &str) -> anyhow::Result<()> {
    style.validate().map_err(|e| {
        anyhow::anyhow!(e.describe(|field| format!("{flag_prefix}{}", field.replace('_', "-"))))
    })
}

pub(super) fn demos_cmd(a: &DemoArgs) -> anyhow::Result<()> {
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
    let paths_ref: Vec<&[[f64; 2]]> = demos.iter().map(|d| d.path.as_slice()).collect();
    let admitted = admitted_shares(&paths_ref, demos.len())?;
    if a.json {
        println!(
            "{}",
            json!({"demos": demos.len(), "windows": windows, "modes_covered": covered,
                "mode_entropy": entropy, "steps_min": lens.iter().min(), "steps_max": lens.iter().max(),
                "max_abs_dx": max_dx, "max_dy": max_dy, "in_bounds": in_bounds,
                "collision_free": collision_free, "admitted": admitted_json(&admitted), "png": png})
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
        println!("{}", admitted_line(&admitted));
        println!("figure              {}", png.display());
    }
    Ok(())
}
