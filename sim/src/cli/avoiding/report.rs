//! Tables and JSON of the experiments.

use std::path::Path;

use jm2d_avoiding::methods::MethodSettings;
use jm2d_avoiding::scenario::Scenario;
use serde::Serialize;
use serde_json::json;

use crate::cli::report::{MeanStd, Table};

use super::grid::Cell;
use super::planner::LoadedPlanner;
use super::setup::{EvalArgs, Trials};

/// Which column names a cell's variant in the JSON rows: `method` (Table 2) or `estimator`
/// (Table 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum VariantKey {
    Method,
    Estimator,
}

/// A `results` row: one variant on one scenario (the fields kept stable for scripts).
#[derive(Debug, Serialize)]
pub(super) struct ResultRow<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    method: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    estimator: Option<&'a str>,
    scenario: &'a str,
    /// Mean over seeds of the per-seed safe success rate, and its std.
    safe_success: f64,
    safe_success_std: f64,
    /// Violating steps per episode.
    violations: f64,
    episodes: usize,
    success: f64,
    collisions: usize,
    /// Wall time per plan (ms, with the other episodes running on the same cores).
    plan_ms: f64,
}

/// The `admitted` JSON object: scenario name → share of rollouts it admits.
pub(super) fn admitted_json(shares: &[(String, f64)]) -> serde_json::Value {
    shares
        .iter()
        .map(|(name, share)| (name.clone(), json!(share)))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// One line: the share of rollouts each Table 2 scenario admits.
pub(super) fn admitted_line(shares: &[(String, f64)]) -> String {
    let cells: Vec<String> = shares
        .iter()
        .map(|(name, share)| format!("{name} {share:.3}"))
        .collect();
    format!(
        "admitted by the Table 2 scenarios (share of rollouts safe there): {}",
        cells.join(", ")
    )
}

pub(super) fn result_rows(cells: &[Cell], key: VariantKey) -> Vec<ResultRow<'_>> {
    cells
        .iter()
        .map(|c| {
            let s = &c.summary;
            let v = Some(c.variant.as_str());
            ResultRow {
                method: v.filter(|_| key == VariantKey::Method),
                estimator: v.filter(|_| key == VariantKey::Estimator),
                scenario: &c.scenario,
                safe_success: s.safe_success,
                safe_success_std: s.safe_success_std,
                violations: s.violations,
                episodes: s.episodes,
                success: s.success,
                collisions: s.collisions,
                plan_ms: s.plan_ms,
            }
        })
        .collect()
}

/// Table 2 / 3 layout: one row per variant, "SSucc. mean ± std" and "#Vio" per scenario, then the
/// per-cell diagnostics.
pub(super) fn print_table(title: &str, first: &str, cells: &[Cell], scenarios: &[Scenario]) {
    println!("{title}");
    let mut header = vec![first.to_string()];
    for sc in scenarios {
        header.push(format!("{} SSucc.", sc.name));
        header.push("#Vio".into());
    }
    let mut table = Table::new(&header);
    let mut variants: Vec<&str> = Vec::new();
    for c in cells {
        if !variants.contains(&c.variant.as_str()) {
            variants.push(&c.variant);
        }
    }
    for v in variants {
        let mut row = vec![v.to_string()];
        for sc in scenarios {
            match cells
                .iter()
                .find(|c| c.variant == v && c.scenario == sc.name)
            {
                Some(c) => {
                    let s = &c.summary;
                    let ss = MeanStd {
                        mean: s.safe_success,
                        std: s.safe_success_std,
                    };
                    row.push(format!("{ss:.2}"));
                    row.push(format!("{:.2}", s.violations));
                }
                None => row.extend([String::new(), String::new()]),
            }
        }
        table.row(row);
    }
    println!("{table}");
    let mut diag = Table::new(&[
        "variant", "scenario", "success", "collide", "clipped", "repairs", "no-feas.", "qp-fail",
        "ms/plan",
    ]);
    for c in cells {
        let s = &c.summary;
        diag.row(vec![
            c.variant.clone(),
            c.scenario.clone(),
            format!("{:.2}", s.success),
            s.collisions.to_string(),
            s.clipped_actions.to_string(),
            s.repaired_plans.to_string(),
            s.failed_repairs.to_string(),
            s.projection_failures.to_string(),
            format!("{:.0}", s.plan_ms),
        ]);
    }
    print!("{diag}");
}

/// The `config` object of the JSON output; per-cell diagnostics (collisions, clipped actions,
/// repairs, QP failures, mode entropy) go under `diagnostics` so that `results` keeps exactly the
/// fields of the issue.
pub(super) fn eval_config(
    a: &EvalArgs,
    planner: &LoadedPlanner,
    settings: &MethodSettings,
    trials: Trials,
    diagnostics: serde_json::Value,
    png: &Path,
) -> serde_json::Value {
    json!({"planner": planner.label, "settings": settings, "seeds": trials.seeds,
        "episodes_per_seed": trials.episodes,
        "baseline_episodes_per_seed": trials.baseline_episodes, "replan_every": a.replan_every, "seed": a.seed,
        "protocol": format!("{:?}", a.protocol).to_lowercase(),
        "threads": rayon::current_num_threads(), "png": png, "diagnostics": diagnostics})
}

pub(super) fn extras_json(cells: &[Cell], key: &str) -> serde_json::Value {
    serde_json::Value::Array(
        cells
            .iter()
            .map(|c| json!({key: c.variant, "scenario": c.scenario, "summary": c.summary}))
            .collect(),
    )
}
