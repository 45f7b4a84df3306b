//! `avoiding eval` (Table 2), `avoiding ablation-u` (Table 3), `avoiding modes`.

use std::time::Instant;

use jm2d_avoiding::env::{self};
use jm2d_avoiding::methods::{Method, MethodSettings};
use jm2d_avoiding::modes::{Mode, N_MODES};
use jm2d_avoiding::scenario::{Scenario, admitted_shares};
use jm2d_shared::CleanEstimator;
use serde_json::json;

use super::grid::{Cell, run_grid};
use super::planner::{LoadedPlanner, load_planner};
use super::plot::plot_cells;
use super::report::{
    VariantKey, admitted_json, admitted_line, eval_config, extras_json, print_table, result_rows,
};
use super::setup::{
    EvalArgs, Protocol, Trials, load_methods, load_scenarios, load_settings, protocol,
};
use crate::cli::report::{MeanStd, Table};

/// Runs the grid and writes its trajectory PNG `out_dir/png_name`.
fn grid_and_plot(
    a: &EvalArgs,
    planner: &LoadedPlanner,
    variants: &[(String, Method, MethodSettings)],
    scenarios: &[Scenario],
    (seeds, episodes): (usize, &[usize]),
    png_name: &str,
) -> anyhow::Result<(Vec<Cell>, std::path::PathBuf)> {
    let cells = run_grid(
        planner,
        variants,
        scenarios,
        seeds,
        episodes,
        a.replan_every,
        a.seed,
    )?;
    let png = a.out_dir.join(png_name);
    std::fs::create_dir_all(&a.out_dir)?;
    plot_cells(&png, &cells, scenarios, variants.len())?;
    Ok((cells, png))
}

pub(super) fn eval_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let scenarios = load_scenarios(a)?;
    let trials = protocol(a)?;
    let (seeds, episodes) = (trials.seeds, trials.episodes);
    let methods = load_methods(a, &Method::ALL)?;
    let variants: Vec<(String, Method, MethodSettings)> = methods
        .iter()
        .map(|m| (m.name().to_string(), *m, settings.clone()))
        .collect();
    // JM2D's N nested chains make its plan ~250× a baseline's: the baselines run more episodes.
    let per_variant: Vec<usize> = methods
        .iter()
        .map(|m| match m {
            Method::Jm2d => trials.episodes,
            _ => trials.baseline_episodes,
        })
        .collect();
    let (cells, png) = grid_and_plot(
        a,
        &planner,
        &variants,
        &scenarios,
        (seeds, &per_variant),
        "eval.png",
    )?;
    let wall = started.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            json!({"results": result_rows(&cells, VariantKey::Method),
                "config": eval_config(a, &planner, &settings, trials,
                    extras_json(&cells, "method"), &png),
                "wall_s": wall})
        );
    } else {
        print_table(
            &format!(
                "Table 2 (Avoiding): safe success (mean ± std over {seeds} seeds × {episodes} episodes for JM2D, {} for the others) and violating steps per episode",
                trials.baseline_episodes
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

pub(super) fn ablation_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let scenarios = load_scenarios(a)?;
    let Trials {
        seeds, episodes, ..
    } = protocol(a)?;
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
    let (cells, png) = grid_and_plot(
        a,
        &planner,
        &variants,
        &scenarios,
        (seeds, &vec![episodes; variants.len()]),
        "ablation_u.png",
    )?;
    let wall = started.elapsed().as_secs_f64();
    // The paper's Table 3 / Fig. 8 (b, c): OA = safe success, CA = violating steps per episode,
    // each the mean (± std) over the scenarios.
    let summary: Vec<AblationRow> = variants
        .iter()
        .map(|(name, _, _)| {
            let own: Vec<&Cell> = cells.iter().filter(|c| &c.variant == name).collect();
            let of =
                |f: fn(&Cell) -> f64| MeanStd::of(&own.iter().map(|c| f(c)).collect::<Vec<_>>());
            AblationRow {
                estimator: name.clone(),
                oa: of(|c| c.summary.safe_success),
                ca_violations: of(|c| c.summary.violations),
                plan_ms: of(|c| c.summary.plan_ms).mean,
            }
        })
        .collect();
    if a.json {
        println!(
            "{}",
            json!({"results": result_rows(&cells, VariantKey::Estimator), "summary": summary,
                "config": eval_config(a, &planner, &settings,
                    Trials { seeds, episodes, baseline_episodes: episodes },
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
        let mut t = Table::new(&["estimator", "OA (safe success)", "CA (#Vio)", "ms/plan"]);
        for r in &summary {
            t.row(vec![
                r.estimator.clone(),
                format!("{:.3}", r.oa),
                format!("{:.2}", r.ca_violations),
                format!("{:.0}", r.plan_ms),
            ]);
        }
        print!("\nmean ± std over the scenarios\n{t}");
        println!(
            "\nplanner {}; wall {wall:.1} s; figure {}",
            planner.label,
            png.display()
        );
    }
    Ok(())
}

pub(super) fn modes_cmd(a: &EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let planner = load_planner(a)?;
    let settings = load_settings(a)?;
    let trials = protocol(a)?;
    let (seeds, episodes) = (trials.seeds, trials.episodes);
    let scenarios = vec![Scenario::unconstrained()];
    let variants = vec![("planner".to_string(), Method::Planner, settings.clone())];
    let cells = run_grid(
        &planner,
        &variants,
        &scenarios,
        seeds,
        &[episodes],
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
    // Which gap the successful rollouts took at each level (shares of them, left to right): where
    // a planner's modes collapse, not only how many remain.
    let gap_shares: Vec<Vec<f64>> = jm2d_avoiding::modes::GAPS
        .iter()
        .enumerate()
        .map(|(level, &gaps)| {
            let mut counts = vec![0usize; gaps];
            for m in &modes {
                counts[m.0[level]] += 1;
            }
            let n = modes.len().max(1) as f64;
            counts.iter().map(|c| *c as f64 / n).collect()
        })
        .collect();
    // Successful rollouts a Table 2 scenario admits, over all rollouts: the most an exact
    // reweighting of this planner's own plans could keep there (compare `avoiding demos`).
    let successful: Vec<&[[f64; 2]]> = cells[0]
        .episodes
        .iter()
        .flatten()
        .filter(|e| e.termination == env::Termination::Success)
        .map(|e| e.path.as_slice())
        .collect();
    let admitted = admitted_shares(&successful, s.episodes)?;
    let wall = started.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            json!({"success": s.success, "collisions": s.collisions, "episodes": s.episodes,
                "mode_entropy": s.mode_entropy, "modes_seen": ids.len(),
                "gap_shares": gap_shares,
                "admitted": admitted_json(&admitted),
                "config": eval_config(a, &planner, &settings, trials,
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
        let shares: Vec<String> = gap_shares
            .iter()
            .enumerate()
            .map(|(l, g)| {
                let g: Vec<String> = g.iter().map(|v| format!("{v:.2}")).collect();
                format!("level {}: {}", l + 1, g.join(" / "))
            })
            .collect();
        println!(
            "gaps taken by the successful rollouts (left to right): {}",
            shares.join("; ")
        );
        println!("{}", admitted_line(&admitted));
        println!(
            "planner {}; wall {wall:.1} s; figure {}",
            planner.label,
            png.display()
        );
    }
    Ok(())
}

/// A row of Table 3: one clean-sample estimator, its OA and CA over the scenarios.
#[derive(Debug, serde::Serialize)]
struct AblationRow {
    estimator: String,
    oa: MeanStd,
    ca_violations: MeanStd,
    plan_ms: f64,
}
