//! `jm2d-sim bench`: measured throughput of the planner network (forward next to bare faer
//! matmuls of the same shapes, in the same run) and of the trainer.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use jm2d_network::gemm::{gemm, rm, rm_mut};
use jm2d_network::model::BLOCK_ROWS;
use jm2d_network::train::{Dataset, TrainConfig, train_with_report};
use jm2d_network::{Activation, Architecture, MinMax, MlpDenoiser, Normalization, Weights, simd};
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// What to benchmark.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Forward throughput of the planner network against faer matmuls of the same shapes.
    Planner(PlannerArgs),
    /// Optimiser steps per second of the trainer (hand-written backprop on faer).
    Train(TrainBenchArgs),
}

/// Options of `bench planner`.
#[derive(Debug, Args)]
pub struct PlannerArgs {
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Model file to benchmark; default: a randomly initialised network of the maze planner's
    /// shape (x_dim 64, cond_dim 10, hidden 256, 3 residual blocks, time embedding 32).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Batch sizes (rows per call), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,128,512,2048")]
    batches: Vec<usize>,
    /// Minimum measured time per batch size and variant, in milliseconds (best of 3 rounds).
    #[arg(long, default_value_t = 300)]
    min_ms: u64,
}

/// Options of `bench train`.
#[derive(Debug, Args)]
pub struct TrainBenchArgs {
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Optimiser steps to time (after 20 warm-up steps).
    #[arg(long, default_value_t = 200)]
    steps: usize,
    /// Rows per optimiser step.
    #[arg(long, default_value_t = 256)]
    batch_size: usize,
    /// Hidden width (the maze planner uses 256).
    #[arg(long, default_value_t = 256)]
    hidden: usize,
    /// Residual blocks (the maze planner uses 3).
    #[arg(long, default_value_t = 3)]
    blocks: usize,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Planner(a) => planner(a),
        BenchCommand::Train(a) => train_bench(a),
    }
}

fn maze_shape() -> Architecture {
    Architecture {
        x_dim: 64,
        cond_dim: 10,
        hidden: 256,
        blocks: 3,
        time_embed_dim: 32,
        activation: Activation::Silu,
    }
}

fn random_model(arch: Architecture) -> anyhow::Result<MlpDenoiser> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let w = Weights::init(&arch, &mut rng);
    let norm = Normalization {
        x: MinMax::identity(arch.x_dim),
        cond: MinMax::identity(arch.cond_dim),
    };
    Ok(MlpDenoiser::new(
        arch,
        w,
        norm,
        NoiseSchedule::cosine(100)?,
    )?)
}

/// Repeats `f` until `min` has passed; returns calls per second. Best of `rounds` rounds.
fn rate(min: Duration, rounds: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut best = 0.0f64;
    for _ in 0..rounds {
        let start = Instant::now();
        let mut calls = 0u64;
        while start.elapsed() < min {
            f();
            calls += 1;
        }
        best = best.max(calls as f64 / start.elapsed().as_secs_f64());
    }
    best
}

/// The forward's matmuls alone (same shapes, layouts, row blocks and `Par::Seq`), no bias,
/// activation or timestep fold: the ceiling the forward is compared against.
struct GemmOnly {
    arch: Architecture,
    w: Weights,
    h: Vec<f32>,
    a: Vec<f32>,
    u: Vec<f32>,
}

impl GemmOnly {
    fn run(&mut self, x: &[f32], cond: &[f32], eps: &mut [f32]) {
        let ar = &self.arch;
        let (hd, xd, cd) = (ar.hidden, ar.x_dim, ar.cond_dim);
        let rows_total = x.len() / xd;
        let mut start = 0;
        while start < rows_total {
            let rows = BLOCK_ROWS.min(rows_total - start);
            let xb = &x[start * xd..(start + rows) * xd];
            let cb = &cond[start * cd..(start + rows) * cd];
            let w_in = rm(&self.w.input().weight, hd, ar.in_dim());
            gemm(
                rm_mut(&mut self.h, rows, hd),
                false,
                rm(xb, rows, xd),
                w_in.subcols(0, xd).transpose(),
            );
            if cd > 0 {
                gemm(
                    rm_mut(&mut self.h, rows, hd),
                    true,
                    rm(cb, rows, cd),
                    w_in.subcols(xd, cd).transpose(),
                );
            }
            for b in 0..ar.blocks {
                let (f1, f2) = self.w.block(b);
                gemm(
                    rm_mut(&mut self.u, rows, hd),
                    false,
                    rm(&self.a, rows, hd),
                    rm(&f1.weight, hd, hd).transpose(),
                );
                gemm(
                    rm_mut(&mut self.h, rows, hd),
                    true,
                    rm(&self.u, rows, hd),
                    rm(&f2.weight, hd, hd).transpose(),
                );
            }
            let o = self.w.output();
            gemm(
                rm_mut(&mut eps[start * xd..(start + rows) * xd], rows, xd),
                false,
                rm(&self.a, rows, hd),
                rm(&o.weight, xd, hd).transpose(),
            );
            start += rows;
        }
    }
}

/// ns per element of an activation pass over a 256 × 256 block right after a faer matmul, for
/// the fused polynomial SiLU, a libm-`expf` SiLU, and a libm SiLU without `vzeroupper` after the
/// matmul (the AVX→SSE transition case of DESIGN §7).
fn activation_study(min: Duration) -> serde_json::Value {
    let n = 256usize;
    let w: Vec<f32> = (0..n * n)
        .map(|i| ((i % 97) as f32 - 48.0) * 1e-3)
        .collect();
    let x: Vec<f32> = (0..n * n)
        .map(|i| ((i % 89) as f32 - 44.0) * 1e-2)
        .collect();
    let bias = vec![0.01f32; n];
    let mut y = vec![0.0f32; n * n];
    let elems = (n * n) as f64;
    let gemm_rate = rate(min, 2, || {
        gemm(
            rm_mut(&mut y, n, n),
            false,
            rm(&x, n, n),
            rm(&w, n, n).transpose(),
        )
    });
    let with = |variant: u8, y: &mut Vec<f32>| {
        rate(min, 2, || {
            if variant == 2 {
                // Bare faer call: no vzeroupper afterwards.
                faer::linalg::matmul::matmul(
                    rm_mut(y, n, n),
                    faer::Accum::Replace,
                    rm(&x, n, n),
                    rm(&w, n, n).transpose(),
                    1.0f32,
                    faer::Par::Seq,
                );
            } else {
                gemm(
                    rm_mut(y, n, n),
                    false,
                    rm(&x, n, n),
                    rm(&w, n, n).transpose(),
                );
            }
            if variant == 0 {
                simd::bias_silu(y, &bias);
            } else {
                for row in y.chunks_exact_mut(n) {
                    for (v, b) in row.iter_mut().zip(&bias) {
                        *v = simd::silu_libm(*v + *b);
                    }
                }
            }
            black_box(&y);
        })
    };
    let per_elem = |r: f64| ((1.0 / r - 1.0 / gemm_rate) * 1e9 / elems).max(0.0);
    let poly = per_elem(with(0, &mut y));
    let libm = per_elem(with(1, &mut y));
    let libm_dirty = per_elem(with(2, &mut y));
    json!({"poly_silu_ns_per_elem": poly, "libm_silu_ns_per_elem": libm,
           "libm_silu_no_vzeroupper_ns_per_elem": libm_dirty})
}

fn planner(args: PlannerArgs) -> anyhow::Result<()> {
    let model = match &args.model {
        Some(p) => MlpDenoiser::load(p).with_context(|| format!("loading {}", p.display()))?,
        None => random_model(maze_shape())?,
    };
    let arch = model.architecture().clone();
    let (xd, cd, hd) = (arch.x_dim, arch.cond_dim, arch.hidden);
    let flops = arch.serve_flops_per_row();
    let min = Duration::from_millis(args.min_ms);
    let mut gemm_only = GemmOnly {
        arch: arch.clone(),
        w: model.weights().clone(),
        h: vec![0.0; BLOCK_ROWS * hd],
        a: vec![0.1; BLOCK_ROWS * hd],
        u: vec![0.0; BLOCK_ROWS * hd],
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut rows_out = Vec::new();
    for &b in &args.batches {
        anyhow::ensure!(b > 0, "--batches: batch sizes must be at least 1");
        let x: Vec<f32> = (0..b * xd).map(|_| rng.random_range(-1.0..1.0)).collect();
        let c: Vec<f32> = (0..b * cd).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut eps = vec![0.0f32; b * xd];
        let level = NoiseLevel {
            timestep: 50,
            alpha_bar: model.train_schedule().alpha_bar(50),
        };
        let mut err = None;
        // Interleave the two variants so load from other processes hits both alike.
        let (mut fwd, mut mm) = (0.0f64, 0.0f64);
        for _ in 0..3 {
            fwd = fwd.max(rate(min, 1, || {
                if let Err(e) = model.predict_eps(level, &x, &c, &mut eps) {
                    err = Some(e);
                }
            }));
            mm = mm.max(rate(min, 1, || gemm_only.run(&x, &c, &mut eps)));
        }
        if let Some(e) = err {
            return Err(e.into());
        }
        let rows_per_s = fwd * b as f64;
        let gflops = rows_per_s * flops / 1e9;
        let gemm_gflops = mm * b as f64 * flops / 1e9;
        rows_out.push(
            json!({"batch": b, "rows_per_s": rows_per_s, "gflops": gflops,
                             "gemm_gflops": gemm_gflops, "ratio": gflops / gemm_gflops}),
        );
    }
    let activation = activation_study(min);
    let out = json!({
        "rows": rows_out,
        "threads": 1,
        "model": {"x_dim": xd, "cond_dim": cd, "hidden": hd, "blocks": arch.blocks,
                  "time_embed_dim": arch.time_embed_dim, "flops_per_row": flops,
                  "source": args.model.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "random maze shape".into())},
        "activation": activation,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "planner forward: x_dim {xd}, cond_dim {cd}, hidden {hd}, {} blocks, {:.0} FLOP/row, 1 thread (Par::Seq)",
        arch.blocks, flops
    );
    println!(
        "{:>6} {:>14} {:>10} {:>12} {:>7}",
        "batch", "rows/s", "GFLOP/s", "gemm GFLOP/s", "ratio"
    );
    for r in &rows_out {
        println!(
            "{:>6} {:>14.0} {:>10.1} {:>12.1} {:>7.2}",
            r["batch"].as_u64().unwrap_or(0),
            r["rows_per_s"].as_f64().unwrap_or(f64::NAN),
            r["gflops"].as_f64().unwrap_or(f64::NAN),
            r["gemm_gflops"].as_f64().unwrap_or(f64::NAN),
            r["ratio"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!(
        "activation after a 256×256 matmul, ns/element: fused polynomial SiLU {:.2}, libm SiLU {:.2}, libm SiLU without vzeroupper {:.2}",
        activation["poly_silu_ns_per_elem"]
            .as_f64()
            .unwrap_or(f64::NAN),
        activation["libm_silu_ns_per_elem"]
            .as_f64()
            .unwrap_or(f64::NAN),
        activation["libm_silu_no_vzeroupper_ns_per_elem"]
            .as_f64()
            .unwrap_or(f64::NAN)
    );
    Ok(())
}

fn train_bench(args: TrainBenchArgs) -> anyhow::Result<()> {
    let arch = Architecture {
        hidden: args.hidden,
        blocks: args.blocks,
        ..maze_shape()
    };
    let n = 4096;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let x: Vec<f32> = (0..n * arch.x_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let c: Vec<f32> = (0..n * arch.cond_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let data = Dataset::new(x, arch.x_dim, c, arch.cond_dim)?;
    let config = |steps| TrainConfig {
        hidden: arch.hidden,
        blocks: arch.blocks,
        time_embed_dim: arch.time_embed_dim,
        steps,
        batch_size: args.batch_size,
        val_fraction: 0.0,
        progress: false,
        ..TrainConfig::default()
    };
    // Subtract a short run so set-up (initialisation, split) does not count.
    let warm = 20;
    let t0 = Instant::now();
    train_with_report(&config(warm), &data)?;
    let short = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let (_, report) = train_with_report(&config(warm + args.steps), &data)?;
    let long = t1.elapsed().as_secs_f64();
    let steps_per_s = args.steps as f64 / (long - short).max(1e-9);
    let flops_per_step = 3.0 * arch.flops_per_row() * args.batch_size as f64;
    let out = json!({
        "steps_per_s": steps_per_s,
        "rows_per_s": steps_per_s * args.batch_size as f64,
        "gflops": steps_per_s * flops_per_step / 1e9,
        "batch_size": args.batch_size,
        "hidden": arch.hidden, "blocks": arch.blocks, "x_dim": arch.x_dim, "cond_dim": arch.cond_dim,
        "threads": 1,
        "final_train_loss": report.final_train_loss,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "trainer: {:.1} steps/s at batch {} ({:.0} rows/s, ≈{:.1} GFLOP/s counting backward as 2× forward), 1 thread",
            steps_per_s,
            args.batch_size,
            steps_per_s * args.batch_size as f64,
            steps_per_s * flops_per_step / 1e9
        );
    }
    Ok(())
}
