//! The JSON of the maze experiments: one `#[derive(Serialize)]` row type per command (field
//! names are the JSON keys) inside one [`Report`]. The text tables are printed from the same
//! cells with `cli::report::Table`.

use serde::Serialize;
use serde_json::Value;

use super::eval::Cell;

/// What `maze eval`, `maze ablation-backup` and `maze ablation-samples` write and print with
/// `--json`: the rows, the resolved settings, the wall time (s) and the figures written.
#[derive(Debug, Serialize)]
pub struct Report<R: Serialize> {
    pub results: Vec<R>,
    pub config: Value,
    pub wall_s: f64,
    /// `maze eval` only: the standard deviations over seeds, one row per cell.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spread: Option<Vec<EvalSpreadRow>>,
    pub figures: Vec<String>,
}

/// One (method, padding) cell of `maze eval` (Fig. 5): means over seeds. The metrics are the
/// paper's; the earlier definitions stay as the `*_steps` / `*_step_share` columns.
#[derive(Debug, Serialize)]
pub struct EvalRow {
    pub method: &'static str,
    /// Wall padding w (m).
    pub w: f64,
    /// Share of episodes that reached the goal and never collided.
    pub safe_success: f64,
    /// Share of plan cycles in which the filter overrode the plan, over the safely successful
    /// episodes.
    pub intervention_rate: f64,
    /// Task horizon (s): mean time to the goal of the safely successful episodes.
    pub horizon: f64,
    /// The same as `intervention_rate` (the name of the previous JSON).
    pub intervention_cycles: f64,
    /// The same as `horizon` (the name of the previous JSON).
    pub task_horizon_s: f64,
    /// Earlier definition: share of all env steps that executed the backup, over all episodes.
    pub intervention_step_share: f64,
    /// Earlier definition: env steps per episode, failures counted at the episode limit.
    pub horizon_steps: f64,
    pub collisions: usize,
    pub episodes: usize,
}

impl EvalRow {
    pub fn of(c: &Cell) -> Self {
        let s = &c.summary;
        Self {
            method: c.method.name(),
            w: c.padding,
            safe_success: s.safe_success.0,
            intervention_rate: s.intervention_cycles.0,
            horizon: s.task_horizon_s.0,
            intervention_cycles: s.intervention_cycles.0,
            task_horizon_s: s.task_horizon_s.0,
            intervention_step_share: s.intervention_rate.0,
            horizon_steps: s.horizon.0,
            collisions: s.collisions,
            episodes: s.episodes,
        }
    }
}

/// The standard deviations over seeds of one `maze eval` cell, and its wall time (s).
#[derive(Debug, Serialize)]
pub struct EvalSpreadRow {
    pub method: &'static str,
    pub w: f64,
    pub safe_success_std: f64,
    pub intervention_rate_std: f64,
    pub horizon_std: f64,
    pub wall_s: f64,
}

impl EvalSpreadRow {
    pub fn of(c: &Cell) -> Self {
        let s = &c.summary;
        Self {
            method: c.method.name(),
            w: c.padding,
            safe_success_std: s.safe_success.1,
            intervention_rate_std: s.intervention_cycles.1,
            horizon_std: s.task_horizon_s.1,
            wall_s: c.wall_s,
        }
    }
}

/// One (method, backup variant) cell of `maze ablation-backup` (Table 1).
#[derive(Debug, Serialize)]
/// Metrics as in [`EvalRow`] (the paper's, earlier ones as extra columns).
pub struct BackupRow {
    pub method: &'static str,
    pub variant: &'static str,
    pub w: f64,
    pub safe_success: f64,
    /// Task horizon (s) of the safely successful episodes.
    pub horizon: f64,
    /// Share of plan cycles overridden, over the safely successful episodes.
    pub intervention_rate: f64,
    pub safe_success_std: f64,
    pub horizon_std: f64,
    pub intervention_rate_std: f64,
    /// Earlier definition: share of all env steps that executed the backup.
    pub intervention_step_share: f64,
    /// Earlier definition: env steps per episode, failures at the limit.
    pub horizon_steps: f64,
    pub collisions: usize,
    pub episodes: usize,
}

impl BackupRow {
    pub fn of(c: &Cell) -> Self {
        let s = &c.summary;
        Self {
            method: c.method.name(),
            variant: c.variant.name(),
            w: c.padding,
            safe_success: s.safe_success.0,
            horizon: s.task_horizon_s.0,
            intervention_rate: s.intervention_cycles.0,
            safe_success_std: s.safe_success.1,
            horizon_std: s.task_horizon_s.1,
            intervention_rate_std: s.intervention_cycles.1,
            intervention_step_share: s.intervention_rate.0,
            horizon_steps: s.horizon.0,
            collisions: s.collisions,
            episodes: s.episodes,
        }
    }
}

/// One sample size of `maze ablation-samples` (Fig. 6): JM2D at N = N_K = `n`.
#[derive(Debug, Serialize)]
pub struct SamplesRow {
    pub method: &'static str,
    pub n: usize,
    pub nk: usize,
    pub w: f64,
    /// Share of plan cycles overridden, over the safely successful episodes (as [`EvalRow`]).
    pub intervention_rate: f64,
    pub intervention_rate_std: f64,
    pub safe_success: f64,
    /// Task horizon (s) of the safely successful episodes.
    pub horizon: f64,
    /// Earlier definition: share of all env steps that executed the backup.
    pub intervention_step_share: f64,
    pub collisions: usize,
    pub episodes: usize,
    pub wall_s: f64,
    /// Wall time per environment step (ms), over the cell's episodes.
    pub ms_per_env_step: f64,
}

impl SamplesRow {
    pub fn of(c: &Cell, ms_per_env_step: f64) -> Self {
        let s = &c.summary;
        Self {
            method: "jm2d",
            n: c.n,
            nk: c.n,
            w: c.padding,
            intervention_rate: s.intervention_cycles.0,
            intervention_rate_std: s.intervention_cycles.1,
            safe_success: s.safe_success.0,
            horizon: s.task_horizon_s.0,
            intervention_step_share: s.intervention_rate.0,
            collisions: s.collisions,
            episodes: s.episodes,
            wall_s: c.wall_s,
            ms_per_env_step,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `intervention_rate` / `horizon` carry the paper's definitions (cycles overridden, task
    /// time in s, both over safely successful episodes); the earlier ones are the extra columns.
    #[test]
    fn rows_report_the_papers_metrics_under_the_kept_keys() {
        use jm2d_maze::experiment::{SeedMetrics, Summary};
        use jm2d_maze::methods::Method;
        let m = SeedMetrics {
            safe_success: 0.5,
            intervention_rate: 0.11,
            horizon: 1200.0,
            collisions: 0,
            episodes: 4,
            intervention_cycles: 0.33,
            task_horizon_s: 4.5,
            successes: 2,
        };
        let cell = Cell {
            method: Method::Jm2d,
            padding: 0.25,
            variant: jm2d_maze::BackupVariant::HighQuality,
            n: 16,
            summary: Summary::of(vec![m]),
            episodes: Vec::new(),
            wall_s: 1.0,
        };
        let e = EvalRow::of(&cell);
        assert_eq!((e.intervention_rate, e.horizon), (0.33, 4.5));
        assert_eq!((e.intervention_cycles, e.task_horizon_s), (0.33, 4.5));
        assert_eq!((e.intervention_step_share, e.horizon_steps), (0.11, 1200.0));
        let b = BackupRow::of(&cell);
        assert_eq!((b.intervention_rate, b.horizon), (0.33, 4.5));
        assert_eq!((b.intervention_step_share, b.horizon_steps), (0.11, 1200.0));
        let s = SamplesRow::of(&cell, 2.0);
        assert_eq!((s.intervention_rate, s.horizon), (0.33, 4.5));
        assert_eq!(s.intervention_step_share, 0.11);
    }

    /// The keys consumers read (README, issue Done-when) stay as they were.
    #[test]
    fn report_keys_are_the_documented_ones() {
        let row = EvalSpreadRow {
            method: "jm2d",
            w: 0.2,
            safe_success_std: 0.0,
            intervention_rate_std: 0.1,
            horizon_std: 3.0,
            wall_s: 1.0,
        };
        let r = Report::<EvalSpreadRow> {
            results: vec![],
            config: Value::Null,
            wall_s: 2.0,
            spread: Some(vec![row]),
            figures: vec!["a.png".into()],
        };
        let v = serde_json::to_value(&r).unwrap();
        for k in ["results", "config", "wall_s", "spread", "figures"] {
            assert!(v.get(k).is_some(), "{k}: {v}");
        }
        let s = &v["spread"][0];
        for k in [
            "method",
            "w",
            "safe_success_std",
            "intervention_rate_std",
            "horizon_std",
        ] {
            assert!(s.get(k).is_some(), "{k}: {s}");
        }
        let none = Report::<EvalRow> {
            results: vec![],
            config: Value::Null,
            wall_s: 0.0,
            spread: None,
            figures: vec![],
        };
        assert!(serde_json::to_value(&none).unwrap().get("spread").is_none());
    }
}
