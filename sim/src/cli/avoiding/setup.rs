//! What an experiment runs with: its options, protocol, method settings and scenarios.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use jm2d_avoiding::methods::{Method, MethodSettings};
use jm2d_avoiding::scenario::{BUILTIN, Scenario};

use super::demos::{LateGapsFlag, PassesFlag};

/// Which planner the methods share.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(super) enum PlannerKind {
    /// The trained ε-network of `--model` (U-Net or residual MLP).
    Model,
    /// The exact denoiser of a kernel density estimate of the demonstrations (no training).
    Kde,
}

/// Evaluation protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(super) enum Protocol {
    /// The released settings (N = 100) with 1 seed × 5 JM2D episodes and 12 episodes of each
    /// baseline per scenario, so that `avoiding eval` fits 30 minutes on a 2-core machine (a
    /// baseline plan costs ~1/250 of a JM2D plan; `--n`, `--seeds`, `--episodes` and
    /// `--baseline-episodes` override each; `ablation-u` runs N = 16, 1 seed × 8 episodes: its
    /// six variants cost 3× the chains).
    Default,
    /// The released settings: N = 100, 5 seeds × 100 trials (days on this machine: one JM2D plan
    /// at N = 100, K = 20 runs 19 040 planner rows).
    Paper,
}

/// Options of the closed-loop experiments.
#[derive(Debug, Args)]
pub(super) struct EvalArgs {
    /// Planner model file.
    #[arg(long, default_value = "models/avoiding.safetensors")]
    pub(super) model: PathBuf,
    /// Planner used by every method.
    #[arg(long, value_enum, default_value_t = PlannerKind::Model)]
    pub(super) planner: PlannerKind,
    /// Method settings (TOML, `MethodSettings`: JM2D sampler, λ, DPCC tightening, MPD step, …).
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// Protocol: sets the seeds and episodes unless given explicitly.
    #[arg(long, value_enum, default_value_t = Protocol::Default)]
    pub(super) protocol: Protocol,
    /// Evaluation seeds (mean ± std of the safe success rate is over these).
    #[arg(long)]
    pub(super) seeds: Option<usize>,
    /// Episodes per seed, method and scenario (JM2D's and, without `--baseline-episodes`, every
    /// method's).
    #[arg(long)]
    pub(super) episodes: Option<usize>,
    /// Episodes per seed and scenario of the methods other than JM2D (planner, DPCC,
    /// SafeDiffuser, MPD) in `avoiding eval`; default: the protocol's (12 / 100), or
    /// `--episodes` when only that is given.
    #[arg(long)]
    pub(super) baseline_episodes: Option<usize>,
    /// Scenario names (built-in) or paths of scenario TOML files; default: all four of Table 2.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub(super) scenarios: Vec<String>,
    /// Methods (planner, jm2d, dpcc, safediffuser, mpd); default: all (eval only).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub(super) methods: Vec<String>,
    /// Outer diffusion steps K (overrides the settings file).
    #[arg(long)]
    pub(super) steps: Option<usize>,
    /// JM2D's nested chains per plan N (overrides the settings file; default: the protocol's,
    /// 16 or 100).
    #[arg(long)]
    pub(super) n: Option<usize>,
    /// Execute this many actions of each plan before replanning (1..=8; the released code: 1).
    #[arg(long, default_value_t = 1)]
    pub(super) replan_every: usize,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Demonstrations per mode for `--planner kde` (same expert seed as `demos`).
    #[arg(long, default_value_t = 4)]
    pub(super) kde_per_mode: usize,
    /// `--planner kde`: how the demonstrations' pass-through x are drawn (as `avoiding demos
    /// --passes`), to test a data design without training a network.
    #[arg(long, value_enum, default_value_t = PassesFlag::NearCentre)]
    pub(super) kde_passes: PassesFlag,
    /// `--planner kde`: share of demonstrations whose first turn starts late (as `avoiding demos
    /// --delay-share`).
    #[arg(long, default_value_t = 0.0)]
    pub(super) kde_delay_share: f64,
    /// `--planner kde`: share of level approaches decided late (as `avoiding demos
    /// --late-share`).
    #[arg(long, default_value_t = 0.0)]
    pub(super) kde_late_share: f64,
    /// `--planner kde`: how many levels, from the first, may be approached late (1..=3; as
    /// `avoiding demos --late-levels`).
    #[arg(long, default_value_t = 1)]
    pub(super) kde_late_levels: usize,
    /// `--planner kde`: the first level that may be approached late (as `avoiding demos
    /// --late-from`).
    #[arg(long, default_value_t = 1)]
    pub(super) kde_late_from: usize,
    /// `--planner kde`: gaps a late decision may provisionally head for (as `avoiding demos
    /// --late-gaps`).
    #[arg(long, value_enum, default_value_t = LateGapsFlag::Any)]
    pub(super) kde_late_gaps: LateGapsFlag,
    /// `--planner kde`: the kernel's std (normalised plan units, > 0): how far apart two
    /// windows' states may be and still share their continuations.
    #[arg(long, default_value_t = 0.04)]
    pub(super) kde_std: f64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub(super) json: bool,
    /// Directory for the PNG of the trajectories.
    #[arg(long, default_value = "out/avoiding")]
    pub(super) out_dir: PathBuf,
    /// Run JM2D through the IPC service (started here: `jm2d-sim denoiser-worker
    /// --inpaint-avoiding` and `jm2d-sim evaluator` workers); the other methods stay in-process.
    #[arg(long)]
    pub(super) via_service: bool,
    /// Denoiser workers of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    pub(super) denoisers: usize,
    /// Potential evaluators of the service started by `--via-service`.
    #[arg(long, default_value_t = 1)]
    pub(super) evaluators: usize,
}

pub(super) fn load_settings(a: &EvalArgs) -> anyhow::Result<MethodSettings> {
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
    // Both protocols run the released N = 100 (`MethodSettings::default`); `--n` overrides it
    // and a settings file's N.
    if let Some(n) = a.n {
        s.jm2d.n_chains = n;
    }
    s.jm2d.validate()?;
    s.weights
        .validate()
        .map_err(|e| anyhow::anyhow!("settings `weights`: {e}"))?;
    Ok(s)
}

/// The methods of `--methods`, or `default` when none are given; an unknown name is an error that
/// lists the known ones.
pub(super) fn load_methods(a: &EvalArgs, default: &[Method]) -> anyhow::Result<Vec<Method>> {
    if a.methods.is_empty() {
        return Ok(default.to_vec());
    }
    a.methods
        .iter()
        .map(|m| {
            Method::parse(m).with_context(|| {
                format!("unknown method `{m}` (planner, jm2d, dpcc, safediffuser, mpd)")
            })
        })
        .collect()
}

pub(super) fn load_scenarios(a: &EvalArgs) -> anyhow::Result<Vec<Scenario>> {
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

/// Seeds and episodes per seed of one experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Trials {
    pub(super) seeds: usize,
    /// JM2D's episodes per seed and scenario (every method's outside `avoiding eval`).
    pub(super) episodes: usize,
    /// The other methods' episodes per seed and scenario in `avoiding eval`.
    pub(super) baseline_episodes: usize,
}

pub(super) fn protocol(a: &EvalArgs) -> anyhow::Result<Trials> {
    let (s, e, b) = match a.protocol {
        Protocol::Default => (1, 5, 12),
        Protocol::Paper => (5, 100, 100),
    };
    let seeds = a.seeds.unwrap_or(s);
    let episodes = a.episodes.unwrap_or(e);
    let baseline_episodes = a.baseline_episodes.or(a.episodes).unwrap_or(b);
    for (flag, v) in [
        ("--seeds", seeds),
        ("--episodes", episodes),
        ("--baseline-episodes", baseline_episodes),
    ] {
        if v == 0 {
            bail!("`{flag}` must be at least 1 (got 0)");
        }
    }
    Ok(Trials {
        seeds,
        episodes,
        baseline_episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        a: EvalArgs,
    }

    fn trials(args: &[&str]) -> anyhow::Result<Trials> {
        let cli = Cli::try_parse_from(std::iter::once("t").chain(args.iter().copied()))?;
        protocol(&cli.a)
    }

    #[test]
    fn protocols_set_jm2d_and_baseline_episodes_and_flags_override_them() {
        let t = |seeds, episodes, baseline_episodes| Trials {
            seeds,
            episodes,
            baseline_episodes,
        };
        assert_eq!(trials(&[]).unwrap(), t(1, 5, 12));
        assert_eq!(trials(&["--protocol", "paper"]).unwrap(), t(5, 100, 100));
        // `--episodes` alone sets every method's count; `--baseline-episodes` the others'.
        assert_eq!(trials(&["--episodes", "3"]).unwrap(), t(1, 3, 3));
        assert_eq!(
            trials(&["--episodes", "3", "--baseline-episodes", "7"]).unwrap(),
            t(1, 3, 7)
        );
        let e = trials(&["--baseline-episodes", "0"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--baseline-episodes"), "{e}");
    }
}
