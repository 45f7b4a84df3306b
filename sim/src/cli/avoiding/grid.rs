//! Runs variants × scenarios × seeds × episodes in parallel and groups them into cells.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use jm2d_avoiding::context::AvoidingContext;
use jm2d_avoiding::eval::{EpisodeResult, Summary, run_episode, run_episode_with, summarize};
use jm2d_avoiding::methods::{Method, MethodSettings};
use jm2d_avoiding::scenario::Scenario;
use jm2d_shared::rng::derive_seed;
use jm2d_sim::avoiding_service::ServicePlanner;
use rayon::prelude::*;

use super::planner::LoadedPlanner;

/// One evaluated variant (a method, or a JM2D estimator) on one scenario.
pub(super) struct Cell {
    pub(super) variant: String,
    pub(super) scenario: String,
    pub(super) summary: Summary,
    pub(super) episodes: Vec<Vec<EpisodeResult>>,
}

/// Runs `variants` × `scenarios` × seeds × episodes in parallel (rayon); returns one cell each.
/// `episodes[v]`: episodes per seed of variant `v` (a cheap baseline can run more than JM2D).
pub(super) fn run_grid(
    planner: &LoadedPlanner,
    variants: &[(String, Method, MethodSettings)],
    scenarios: &[Scenario],
    seeds: usize,
    episodes: &[usize],
    replan_every: usize,
    base_seed: u64,
) -> anyhow::Result<Vec<Cell>> {
    let tasks: Vec<(usize, usize, usize, usize)> = (0..variants.len())
        .flat_map(|v| {
            (0..scenarios.len()).flat_map(move |s| {
                (0..seeds).flat_map(move |seed| (0..episodes[v]).map(move |e| (v, s, seed, e)))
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
    for ((name, _, _), &episodes) in variants.iter().zip(episodes) {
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
