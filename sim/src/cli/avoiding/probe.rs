//! `avoiding plan`: what the methods propose from one given state under one scenario — each
//! proposal's planned current positions s_1 … s_7, where it heads, and its violation g (what
//! JM2D's weights see) — for looking into a closed-loop failure (which continuations the planner
//! offers at a decision point) without running an episode.

use anyhow::{bail, ensure};
use clap::Args;
use jm2d_avoiding::methods::{self, AvoidingPotential, Method};
use jm2d_avoiding::plan::{H, current_xy};
use serde::Serialize;

use super::planner::load_planner;
use super::setup::{EvalArgs, load_methods, load_scenarios, load_settings};
use crate::cli::report::Table;

/// Options of `avoiding plan`.
#[derive(Debug, Args)]
pub(super) struct ProbeArgs {
    #[command(flatten)]
    pub(super) eval: EvalArgs,
    /// The state: desired x, desired y, current x, current y (m).
    #[arg(long, num_args = 4, allow_negative_numbers = true, required = true)]
    pub(super) state: Vec<f64>,
    /// Proposals per method (plan seeds seed … seed + proposals − 1).
    #[arg(long, default_value_t = 8)]
    pub(super) proposals: usize,
}

/// One proposal.
#[derive(Debug, Serialize)]
struct ProposalRow {
    method: &'static str,
    seed: u64,
    /// Planned current positions s_1 and s_{H−1} (m).
    first: [f64; 2],
    last: [f64; 2],
    /// Lateral heading: x of s_{H−1} minus the current x (m).
    heading_x: f64,
    /// Violation g of s_1 … s_{H−1} (m; 0 = admitted by the scenario).
    violation: f64,
}

pub(super) fn probe_cmd(a: &ProbeArgs) -> anyhow::Result<()> {
    ensure!(a.proposals >= 1, "`--proposals` must be at least 1");
    let state: [f64; 4] = match a.state.as_slice() {
        [dx, dy, cx, cy] if a.state.iter().all(|v| v.is_finite()) => [*dx, *dy, *cx, *cy],
        other => {
            bail!("`--state` needs four finite numbers (desired x y, current x y), got {other:?}")
        }
    };
    let scenarios = load_scenarios(&a.eval)?;
    let [scenario] = scenarios.as_slice() else {
        bail!(
            "`avoiding plan` takes one scenario (`--scenarios NAME`), got {}",
            scenarios.len()
        );
    };
    let methods = load_methods(&a.eval, &[Method::Planner, Method::Jm2d])?;
    let settings = load_settings(&a.eval)?;
    let planner = load_planner(&a.eval)?;
    let pot = AvoidingPotential {
        scenario,
        codec: &planner.codec,
        weights: settings.weights,
    };
    let mut rows = Vec::new();
    for &m in &methods {
        for seed in a.eval.seed..a.eval.seed + a.proposals as u64 {
            let p = methods::plan(
                m,
                planner.den.as_ref(),
                &planner.codec,
                scenario,
                &settings,
                &state,
                seed,
            )?;
            let last = current_xy(&p.raw, H - 1);
            rows.push(ProposalRow {
                method: m.name(),
                seed,
                first: current_xy(&p.raw, 1),
                last,
                heading_x: last[0] - state[2],
                violation: pot.violation_raw(&p.raw),
            });
        }
    }
    if a.eval.json {
        let out = serde_json::json!({
            "planner": planner.label, "scenario": scenario.name, "state": state,
            "n": settings.jm2d.n_chains, "steps": settings.jm2d.steps, "proposals": rows,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} from desired ({:.3}, {:.3}), current ({:.3}, {:.3}) under {} (N = {}, K = {}):",
        planner.label,
        state[0],
        state[1],
        state[2],
        state[3],
        scenario.name,
        settings.jm2d.n_chains,
        settings.jm2d.steps
    );
    let xy = |p: [f64; 2]| format!("({:.3}, {:.3})", p[0], p[1]);
    let mut table = Table::new(&["method", "seed", "s_1", "s_7", "heading x", "g m"]);
    for r in &rows {
        table.row(vec![
            r.method.to_string(),
            r.seed.to_string(),
            xy(r.first),
            xy(r.last),
            format!("{:+.3}", r.heading_x),
            format!("{:.4}", r.violation),
        ]);
    }
    print!("{table}");
    for &m in &methods {
        let of: Vec<&ProposalRow> = rows.iter().filter(|r| r.method == m.name()).collect();
        let admitted = of.iter().filter(|r| r.violation == 0.0).count();
        println!(
            "{}: {admitted} / {} proposals admitted (g = 0)",
            m.name(),
            of.len()
        );
    }
    Ok(())
}
