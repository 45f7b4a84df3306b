//! `jm2d-sim bench`: measured throughput of the planner network (forward next to bare faer
//! matmuls of the same shapes, in the same run) and of the trainer.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use jm2d_network::gemm::{gemm, rm, rm_mut};
use jm2d_network::model::BLOCK_ROWS;
use jm2d_network::train::{Dataset, RunOptions, TrainConfig, train_planner};
use jm2d_network::unet::Layout;
use jm2d_network::{
    Activation, Architecture, MinMax, MlpDenoiser, Normalization, PlannerNet, UnetArchitecture,
    UnetDenoiser, Weights, load_denoiser, simd,
};
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::net_flags::{ArchFlag, UnetFlags};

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
    /// Model file to benchmark (either architecture); default: randomly initialised networks
    /// of every architecture in `--arch`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Architectures to benchmark without `--model`: `mlp` has the maze planner's shape (x_dim
    /// 64, cond_dim 10, hidden 256, 3 residual blocks, time embedding 32), `unet` the shape of
    /// `--horizon`, `--transition-dim`, `--cond-dim` and the U-Net flags (default: the shipped
    /// Avoiding planner's, 8 × 6, unconditional, down_dims 32,64,128).
    #[arg(long, value_enum, value_delimiter = ',', num_args = 1.., default_value = "mlp,unet")]
    arch: Vec<ArchFlag>,
    #[command(flatten)]
    shape: UnetBenchShape,
    /// Batch sizes (rows per call), comma-separated.
    #[arg(long, value_delimiter = ',', num_args = 1.., default_value = "1,8,32,128,512,2048")]
    batches: Vec<usize>,
    /// Minimum measured time per batch size and variant, in milliseconds (best of 3 rounds).
    #[arg(long, default_value_t = 300)]
    min_ms: u64,
}

/// The random U-Net's plan layout and shape (`bench planner`, `bench train`).
#[derive(Debug, Args)]
pub struct UnetBenchShape {
    /// U-Net plan steps.
    #[arg(long, default_value_t = 8)]
    horizon: usize,
    /// U-Net values per plan step.
    #[arg(long, default_value_t = 6)]
    transition_dim: usize,
    /// U-Net global condition width.
    #[arg(long, default_value_t = 0)]
    cond_dim: usize,
    #[command(flatten)]
    unet: UnetFlags,
}

impl UnetBenchShape {
    fn architecture(&self) -> anyhow::Result<UnetArchitecture> {
        let mut c = TrainConfig::default();
        self.unet.apply(&mut c, self.horizon)?;
        let a = UnetArchitecture {
            horizon: self.horizon,
            transition_dim: self.transition_dim,
            cond_dim: self.cond_dim,
            down_dims: c.unet.down_dims,
            kernel_size: c.unet.kernel_size,
            n_groups: c.unet.n_groups,
            time_embed_dim: c.time_embed_dim,
            film_scale: c.unet.film_scale,
            cond_fourier: c.unet.cond_fourier.clone(),
        };
        a.validate()?;
        Ok(a)
    }
}

/// Options of `bench train`.
#[derive(Debug, Args)]
pub struct TrainBenchArgs {
    /// Architecture to train (`unet`: the shape of the U-Net flags below).
    #[arg(long, value_enum, default_value_t = ArchFlag::Mlp)]
    arch: ArchFlag,
    #[command(flatten)]
    shape: UnetBenchShape,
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

fn random_unet(arch: UnetArchitecture) -> anyhow::Result<UnetDenoiser> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let params = Layout::new(&arch).init(&mut rng);
    let norm = Normalization::identity(arch.x_dim(), arch.cond_dim);
    Ok(UnetDenoiser::new(
        arch,
        params,
        norm,
        NoiseSchedule::cosine(100)?,
    )?)
}

/// A U-Net forward's GEMMs alone (same shapes, row blocks and `Par::Seq`; FiLM GEMMs only when
/// a condition makes them per-sample): the ceiling its forward is compared against.
struct UnetGemmOnly {
    /// (output steps, im2col width, output channels) per convolution.
    convs: Vec<(usize, usize, usize)>,
    films: Vec<(usize, usize)>,
    block: usize,
    a: Vec<f32>,
    w: Vec<f32>,
    y: Vec<f32>,
}

impl UnetGemmOnly {
    /// `block`: samples per forward block (the serving block, or the training batch).
    fn new(m: &UnetDenoiser, block: usize) -> Self {
        let lay = m.layout();
        let convs: Vec<_> = lay
            .convs()
            .iter()
            .map(|c| (c.t_out, c.cols(), c.out))
            .collect();
        let films: Vec<_> = if m.architecture().cond_dim > 0 {
            lay.films().iter().map(|l| (l.inp, l.out)).collect()
        } else {
            Vec::new()
        };
        let max_a = convs
            .iter()
            .map(|c| c.0 * c.1)
            .chain(films.iter().map(|f| f.0))
            .max()
            .unwrap_or(1);
        let max_y = convs
            .iter()
            .map(|c| c.0 * c.2)
            .chain(films.iter().map(|f| f.1))
            .max()
            .unwrap_or(1);
        let max_w = convs
            .iter()
            .map(|c| c.1 * c.2)
            .chain(films.iter().map(|f| f.0 * f.1))
            .max()
            .unwrap_or(1);
        Self {
            convs,
            films,
            block,
            a: vec![0.1; block * max_a],
            w: vec![0.01; max_w],
            y: vec![0.0; block * max_y],
        }
    }

    fn run(&mut self, samples: usize) {
        let mut start = 0;
        while start < samples {
            let n = self.block.min(samples - start);
            for &(t, k, o) in &self.convs {
                let rows = n * t;
                gemm(
                    rm_mut(&mut self.y, rows, o),
                    false,
                    rm(&self.a, rows, k),
                    rm(&self.w, o, k).transpose(),
                );
            }
            for &(k, o) in &self.films {
                gemm(
                    rm_mut(&mut self.y, n, o),
                    false,
                    rm(&self.a, n, k),
                    rm(&self.w, o, k).transpose(),
                );
            }
            black_box(&self.y);
            start += n;
        }
    }
}

/// The GEMM-only ceiling of `model` at `samples` rows per call, with forward blocks of `block`
/// samples: calls per second.
fn gemm_ceiling(model: &PlannerNet, samples: usize, block: usize, min: Duration) -> f64 {
    match model {
        PlannerNet::Mlp(m) => {
            let arch = m.architecture().clone();
            let hd = arch.hidden;
            let mut g = GemmOnly {
                arch: arch.clone(),
                w: m.weights().clone(),
                h: vec![0.0; BLOCK_ROWS * hd],
                a: vec![0.1; BLOCK_ROWS * hd],
                u: vec![0.0; BLOCK_ROWS * hd],
            };
            let x = vec![0.1f32; samples * arch.x_dim];
            let c = vec![0.1f32; samples * arch.cond_dim];
            let mut eps = vec![0.0f32; samples * arch.x_dim];
            rate(min, 1, || g.run(&x, &c, &mut eps))
        }
        PlannerNet::Unet(u) => {
            let mut g = UnetGemmOnly::new(u, block);
            rate(min, 1, || g.run(samples))
        }
    }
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

/// The shape of `model` as JSON (the model file's `architecture`, plus counts).
fn model_json(model: &PlannerNet, source: &str) -> serde_json::Value {
    json!({"arch": model.arch_name(), "shape": model.arch_json(),
           "parameters": model.parameter_count(), "flops_per_row": model.serve_flops_per_row(),
           "source": source})
}

fn planner(args: PlannerArgs) -> anyhow::Result<()> {
    let models: Vec<(PlannerNet, String)> = match &args.model {
        Some(p) => vec![(
            load_denoiser(p).with_context(|| format!("loading {}", p.display()))?,
            p.display().to_string(),
        )],
        None => {
            let mut v = Vec::new();
            for a in &args.arch {
                match a {
                    ArchFlag::Mlp => v.push((
                        PlannerNet::Mlp(random_model(maze_shape())?),
                        "random maze-shaped MLP".to_string(),
                    )),
                    ArchFlag::Unet => v.push((
                        PlannerNet::Unet(random_unet(args.shape.architecture()?)?),
                        "random U-Net".to_string(),
                    )),
                }
            }
            v
        }
    };
    let min = Duration::from_millis(args.min_ms);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut rows_out = Vec::new();
    for (model, source) in &models {
        let (xd, cd) = (model.x_dim(), model.cond_dim());
        let flops = model.serve_flops_per_row();
        let block = match model {
            PlannerNet::Unet(u) => u.block_samples(),
            PlannerNet::Mlp(_) => BLOCK_ROWS,
        };
        let desc = model_json(model, source);
        for &b in &args.batches {
            anyhow::ensure!(b > 0, "--batches: batch sizes must be at least 1");
            let x: Vec<f32> = (0..b * xd).map(|_| rng.random_range(-1.0..1.0)).collect();
            let c: Vec<f32> = (0..b * cd).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut eps = vec![0.0f32; b * xd];
            // A mid-schedule level (the cost does not depend on it; T is 20 for the Avoiding
            // planner, 100 for the maze one).
            let t = model.train_schedule().train_steps() / 2;
            let level = NoiseLevel {
                timestep: t,
                alpha_bar: model.train_schedule().alpha_bar(t),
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
                mm = mm.max(gemm_ceiling(model, b, block, min));
            }
            if let Some(e) = err {
                return Err(e.into());
            }
            let rows_per_s = fwd * b as f64;
            let gflops = rows_per_s * flops / 1e9;
            let gemm_gflops = mm * b as f64 * flops / 1e9;
            rows_out.push(json!({"arch": model.arch_name(), "model": desc, "batch": b,
                "rows_per_s": rows_per_s, "gflops": gflops, "gemm_gflops": gemm_gflops,
                "ratio": gflops / gemm_gflops}));
        }
    }
    let activation = activation_study(min);
    let out = json!({
        "rows": rows_out,
        "threads": 1,
        "model": models.first().map(|(m, s)| model_json(m, s)),
        "activation": activation,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    for (model, source) in &models {
        println!(
            "{} forward ({source}): {}, {} parameters, {:.0} FLOP/row, 1 thread (Par::Seq)",
            model.arch_name(),
            model.arch_json(),
            model.parameter_count(),
            model.serve_flops_per_row()
        );
    }
    println!(
        "{:>5} {:>6} {:>14} {:>10} {:>12} {:>7}",
        "arch", "batch", "rows/s", "GFLOP/s", "gemm GFLOP/s", "ratio"
    );
    for r in &rows_out {
        println!(
            "{:>5} {:>6} {:>14.0} {:>10.1} {:>12.1} {:>7.2}",
            r["arch"].as_str().unwrap_or("?"),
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
    let (x_dim, cond_dim) = match args.arch {
        ArchFlag::Mlp => (maze_shape().x_dim, maze_shape().cond_dim),
        ArchFlag::Unet => {
            let a = args.shape.architecture()?;
            (a.x_dim(), a.cond_dim)
        }
    };
    let n = 4096;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let x: Vec<f32> = (0..n * x_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let c: Vec<f32> = (0..n * cond_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let data = Dataset::new(x, x_dim, c, cond_dim)?;
    let mut base = TrainConfig {
        arch: args.arch.into(),
        hidden: args.hidden,
        blocks: args.blocks,
        time_embed_dim: maze_shape().time_embed_dim,
        batch_size: args.batch_size,
        val_fraction: 0.0,
        progress: false,
        ..TrainConfig::default()
    };
    if args.arch == ArchFlag::Unet {
        args.shape.unet.apply(&mut base, args.shape.horizon)?;
    }
    let config = |steps| TrainConfig {
        steps,
        ..base.clone()
    };
    // Subtract a short run so set-up (initialisation, split) does not count.
    let warm = 20;
    let t0 = Instant::now();
    train_planner(&config(warm), &data, RunOptions::default())?;
    let short = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let (model, report) = train_planner(&config(warm + args.steps), &data, RunOptions::default())?;
    let long = t1.elapsed().as_secs_f64();
    let steps_per_s = args.steps as f64 / (long - short).max(1e-9);
    // Forward FLOPs of a training row (per-row timesteps: FiLM per row), backward as 2×.
    let fwd_flops = match &model {
        PlannerNet::Mlp(m) => m.architecture().flops_per_row(),
        PlannerNet::Unet(u) => jm2d_network::train::nets::TrainNet::forward_flops_per_row(
            &jm2d_network::train::nets::UnetNet::new(u.architecture().clone()),
        ),
    };
    let flops_per_step = 3.0 * fwd_flops * args.batch_size as f64;
    let gflops = steps_per_s * flops_per_step / 1e9;
    // Same-run ceiling: the forward's GEMMs at the training batch, as GFLOP/s of the model's
    // serving FLOPs (the GEMM-shaped part of its work).
    let min = Duration::from_millis(300);
    let calls = gemm_ceiling(&model, args.batch_size, args.batch_size, min);
    let gemm_gflops = calls * args.batch_size as f64 * model.serve_flops_per_row() / 1e9;
    let out = json!({
        "arch": model.arch_name(),
        "model": model_json(&model, "random data"),
        "steps_per_s": steps_per_s,
        "rows_per_s": steps_per_s * args.batch_size as f64,
        "gflops": gflops,
        "gemm_gflops": gemm_gflops,
        "gemm_share": gflops / gemm_gflops,
        "batch_size": args.batch_size,
        "threads": 1,
        "final_train_loss": report.final_train_loss,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "trainer ({}, {} parameters): {:.1} steps/s at batch {} ({:.0} rows/s, ≈{:.1} GFLOP/s counting backward as 2× forward) = {:.2} of the same-run GEMM rate on the forward's shapes ({:.1} GFLOP/s), 1 thread",
            model.arch_name(),
            model.parameter_count(),
            steps_per_s,
            args.batch_size,
            steps_per_s * args.batch_size as f64,
            gflops,
            gflops / gemm_gflops,
            gemm_gflops
        );
    }
    Ok(())
}
