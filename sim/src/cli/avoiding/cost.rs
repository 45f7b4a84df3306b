//! `avoiding plan-cost`: what one JM2D plan at the released setting costs and where its time goes.
//! It runs `--plans` JM2D plans from the start state of each scenario with the planner and the
//! potential wrapped in counters (wall time inside `predict_eps` / `log_weights`, rows, calls),
//! then reports plans/s, planner rows per plan, the rows per forward (the batch every GEMM sees)
//! and the shares of the plan's wall time spent in the network, the potential and the rest
//! (reductions, reverse steps, noise). With rayon's threads running forwards side by side, the
//! inner times are summed over threads, so the shares are of thread-time.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use clap::Args;
use jm2d_avoiding::env;
use jm2d_avoiding::methods::{AvoidingPotential, Method};
use jm2d_shared::denoiser::{MeterReading, Metered};
use jm2d_shared::error::PotentialError;
use jm2d_shared::{PlanRequest, Potential};
use serde::Serialize;

use super::planner::load_planner;
use super::setup::{EvalArgs, load_scenarios, load_settings};
use crate::cli::report::Table;

/// Options of `avoiding plan-cost`.
#[derive(Debug, Args)]
pub(super) struct CostArgs {
    #[command(flatten)]
    pub(super) eval: EvalArgs,
    /// JM2D plans per scenario.
    #[arg(long, default_value_t = 3)]
    pub(super) plans: usize,
}

/// Counts calls, rows and wall time spent inside the potential.
#[derive(Debug, Default)]
struct Meter {
    calls: AtomicU64,
    rows: AtomicU64,
    nanos: AtomicU64,
}

impl Meter {
    fn record(&self, rows: usize, t0: Instant) {
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.rows.fetch_add(rows as u64, Ordering::Relaxed);
        self.nanos
            .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }
    fn seconds(&self) -> f64 {
        self.nanos.load(Ordering::Relaxed) as f64 * 1e-9
    }
}

struct MeteredPotential<'a> {
    inner: AvoidingPotential<'a>,
    meter: Meter,
}

impl Potential for MeteredPotential<'_> {
    fn x_dim(&self) -> usize {
        self.inner.x_dim()
    }
    fn k_dim(&self) -> usize {
        0
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        let t0 = Instant::now();
        let r = self.inner.log_weights(xs, nx, ks, nk, out);
        self.meter.record(nx, t0);
        r
    }
}

/// One scenario's measurement.
#[derive(Debug, Serialize)]
struct CostRow {
    scenario: String,
    plans: usize,
    plan_ms: f64,
    plans_per_s: f64,
    planner_rows_per_plan: f64,
    rows_per_forward: f64,
    /// Thread-seconds in the network / potential / elsewhere, as shares of (wall × threads).
    network_share: f64,
    potential_share: f64,
    other_share: f64,
    threads: usize,
}

pub(super) fn plan_cost_cmd(a: &CostArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.plans >= 1, "`--plans` must be at least 1");
    let planner = load_planner(&a.eval)?;
    let settings = load_settings(&a.eval)?;
    let scenarios = load_scenarios(&a.eval)?;
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for sc in &scenarios {
        let den = Metered::new(planner.den.as_ref());
        let pot = MeteredPotential {
            inner: AvoidingPotential {
                scenario: sc,
                codec: &planner.codec,
                weights: settings.weights,
            },
            meter: Meter::default(),
        };
        let cond = planner.codec.cond(&env::start_state());
        let t0 = Instant::now();
        for p in 0..a.plans {
            let req = PlanRequest {
                seed: a.eval.seed + p as u64,
                particles: 1,
                cond: cond.clone(),
            };
            jm2d_shared::baselines::conditional(&den, &pot, &settings.jm2d, &req)?;
        }
        let wall = t0.elapsed().as_secs_f64();
        let MeterReading {
            calls,
            rows: net_rows,
            seconds: net_s,
        } = den.reading();
        let pot_s = pot.meter.seconds();
        let budget = wall * threads as f64;
        rows.push(CostRow {
            scenario: sc.name.clone(),
            plans: a.plans,
            plan_ms: 1e3 * wall / a.plans as f64,
            plans_per_s: a.plans as f64 / wall,
            planner_rows_per_plan: net_rows as f64 / a.plans as f64,
            rows_per_forward: net_rows as f64 / calls.max(1) as f64,
            network_share: net_s / budget,
            potential_share: pot_s / budget,
            other_share: (1.0 - (net_s + pot_s) / budget).max(0.0),
            threads,
        });
    }
    if a.eval.json {
        println!(
            "{}",
            serde_json::json!({"rows": rows, "method": Method::Jm2d.name(),
                "settings": settings, "planner": planner.label})
        );
        return Ok(());
    }
    let mut t = Table::new(&[
        "scenario",
        "ms/plan",
        "plans/s",
        "rows/plan",
        "rows/forward",
        "network",
        "potential",
        "other",
    ]);
    for r in &rows {
        t.row(vec![
            r.scenario.clone(),
            format!("{:.0}", r.plan_ms),
            format!("{:.2}", r.plans_per_s),
            format!("{:.0}", r.planner_rows_per_plan),
            format!("{:.0}", r.rows_per_forward),
            format!("{:.2}", r.network_share),
            format!("{:.3}", r.potential_share),
            format!("{:.2}", r.other_share),
        ]);
    }
    println!(
        "One JM2D plan (K = {}, N = {}, {threads} threads; shares of thread-time)\n{t}",
        settings.jm2d.steps, settings.jm2d.n_chains
    );
    Ok(())
}
