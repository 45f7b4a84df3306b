//! `jm2d-sim maze bench-replan`: wall time of one replan of a maze method (default: JM2D at the
//! release's setting N = 16, N_K = 128 per plan candidate, I = 10, k refined by 3 × 512) with a
//! trained planner and the maze safety filter's potential, in-process (rayon threads).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use jm2d_maze::FilterConfig;
use jm2d_maze::controller::{PlanQuery, PlanSource};
use jm2d_maze::demos::condition;
use jm2d_maze::experiment::episode_starts;
use jm2d_maze::methods::{InProcessSource, Method, PlannerModel, k_refine};
use jm2d_shared::Jm2dConfig;
use serde_json::json;

use super::model::{LoadedPlanner, load_maze_and_planner};

/// The method and sampler settings of one replan (default: JM2D at the release's setting).
#[derive(Debug, Clone, Args)]
pub struct ReplanSampler {
    /// Method: dp, rail, gibbs or jm2d.
    #[arg(long, default_value = "jm2d")]
    pub method: String,
    /// Plan candidates N (full DDIM chains).
    #[arg(long, default_value_t = 16)]
    pub n: usize,
    /// Backup candidates N_K (per plan candidate unless --shared-k).
    #[arg(long, default_value_t = 128)]
    pub nk: usize,
    /// Diffusion steps I.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Share N_K backup candidates among all N plan candidates instead of N_K per candidate.
    #[arg(long)]
    pub shared_k: bool,
    /// Final refinement of k: iterations (0: none) of --refine-samples candidates, spread coarse
    /// to fine over the I-level k schedule.
    #[arg(long, default_value_t = 3)]
    pub refine_iterations: usize,
    #[arg(long, default_value_t = 512)]
    pub refine_samples: usize,
}

impl ReplanSampler {
    /// An in-process plan source of this method and sampler configuration with `planner`.
    pub fn source<'a>(&self, planner: &'a LoadedPlanner) -> anyhow::Result<InProcessSource<'a>> {
        let (method, config) = self.build()?;
        Ok(InProcessSource {
            method,
            model: PlannerModel::new(&planner.model, &planner.cond, planner.layout)?,
            config,
            gibbs_rounds: 1,
            rail_backup: jm2d_maze::trajopt::RailBackup::default(),
        })
    }

    /// The method and its validated sampler configuration.
    fn build(&self) -> anyhow::Result<(Method, Jm2dConfig)> {
        let method = Method::parse(&self.method)?;
        let config = Jm2dConfig {
            steps: self.steps,
            n_chains: self.n,
            n_k: self.nk,
            k_per_x: !self.shared_k,
            k_refine: k_refine(self.steps, self.refine_iterations, self.refine_samples),
            ..Jm2dConfig::default()
        };
        config.validate()?;
        Ok((method, config))
    }
}

/// Options of `maze bench-replan`.
#[derive(Debug, Args)]
pub struct BenchReplanArgs {
    /// Maze (built-in name or scenario file).
    #[arg(long, default_value = "large")]
    pub maze: String,
    /// Planner file (default: models/maze-large.safetensors for large, else models/maze.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub sampler: ReplanSampler,
    /// Measured replans (after 3 warm-up replans), from random episode starts at rest.
    #[arg(long, default_value_t = 30)]
    pub plans: usize,
    /// Wall padding w (m).
    #[arg(long, default_value_t = 0.0)]
    pub padding: f64,
    /// Seed of the starts and the sampler.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of the summary line.
    #[arg(long)]
    pub json: bool,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(a: BenchReplanArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.plans >= 1, "`--plans` must be at least 1");
    let (maze, model, planner) = load_maze_and_planner(&a.maze, a.model.as_deref())?;
    let filter = planner.filter(&maze, a.padding, FilterConfig::default(), None)?;
    let mut source = a.sampler.source(&planner)?;
    let (method, sa) = (source.method, &a.sampler);
    let starts = episode_starts(&maze, a.seed, a.plans + 3)?;
    let goal = maze.goal();
    let mut ms = Vec::with_capacity(a.plans);
    for (i, s) in starts.iter().enumerate() {
        let q = PlanQuery {
            cond: condition(s, s, goal),
            state: *s,
            seed: jm2d_shared::rng::derive_seed(a.seed, i as u64),
            filter: &filter,
        };
        let t0 = Instant::now();
        std::hint::black_box(source.propose(&q)?);
        if i >= 3 {
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms.sort_by(f64::total_cmp);
    let (p50, p99) = (quantile(&ms, 0.5), quantile(&ms, 0.99));
    let rows_per_replan = if method == Method::Jm2d {
        sa.n * sa.steps * (sa.steps + 1) / 2
    } else {
        sa.steps
    };
    let flops = planner.model.serve_flops_per_row();
    let threads = rayon::current_num_threads();
    if a.json {
        println!(
            "{}",
            json!({
                "maze": maze.name, "model": model.display().to_string(), "method": method.name(),
                "n": sa.n, "nk": sa.nk, "steps": sa.steps, "k_per_x": !sa.shared_k,
                "refine": source.config.k_refine, "plans": a.plans, "threads": threads,
                "network_rows_per_replan": rows_per_replan, "flops_per_row": flops,
                "ms_p50": p50, "ms_p99": p99,
            })
        );
    } else {
        println!(
            "{} replan on {} ({}): N = {}, N_K = {}{}, I = {}, refine {:?}; {} network rows × {:.2} MFLOP; {} plans on {threads} threads: p50 {p50:.1} ms, p99 {p99:.1} ms",
            method.name(),
            maze.name,
            model.display(),
            sa.n,
            sa.nk,
            if sa.shared_k { " shared" } else { " per plan" },
            sa.steps,
            source.config.k_refine.map(|r| (r.iterations, r.samples)),
            rows_per_replan,
            flops / 1e6,
            a.plans
        );
    }
    Ok(())
}
