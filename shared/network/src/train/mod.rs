//! The trainer: ε-prediction MSE, AdamW, EMA weights, warm-up + cosine learning rate, held-out
//! validation loss with optional early stopping; seeded and deterministic (single-threaded faer
//! matmuls, one ChaCha8 stream for every draw).
//!
//! Why hand-written backprop instead of an autograd crate: the network is a fixed residual MLP,
//! so the backward pass is ~60 lines of faer matmuls; it reuses the serving path's fused SIMD
//! activations, and avoids candle's ~5-minute cold build on these machines. Throughput is
//! measured by `jm2d-sim bench train` (see the crate report).
//!
//! One step: draw `batch_size` training rows, a timestep τ ~ U{0..T−1} and noise ε ~ N(0, I) per
//! row, form x_τ = √ᾱ_τ x₀ + √(1−ᾱ_τ) ε in normalised units (inpainted coordinates set to their
//! clean x₀), predict ε̂ = ε_θ(x_τ, τ, cond), and minimise mean (ε̂ − ε)² over the non-inpainted
//! coordinates.

pub mod config;
pub mod data;
pub mod net;
pub mod optim;

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use jm2d_shared::NoiseSchedule;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub use config::{TrainConfig, TrainError};
pub use data::Dataset;

use crate::arch::Architecture;
use crate::embed::sinusoidal;
use crate::model::MlpDenoiser;
use crate::norm::{MinMax, Normalization};
use crate::weights::Weights;
use net::Tape;
use optim::{AdamW, learning_rate};

/// What happened during a run, besides the model.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrainReport {
    /// Optimiser steps taken.
    pub steps_run: usize,
    /// Mean training loss over the last min(100, steps_run) steps.
    pub final_train_loss: f64,
    /// (step, EMA validation loss) at every evaluation.
    pub val_history: Vec<(usize, f64)>,
    /// Best EMA validation loss (the returned weights), if validation was on.
    pub best_val_loss: Option<f64>,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
    /// Optimiser steps per second of wall time (including batch assembly and evaluations).
    pub steps_per_s: f64,
    /// Rows of training / validation data.
    pub train_rows: usize,
    pub val_rows: usize,
}

/// Trains a model on `data` (raw units; the min-max statistics are fitted here and stored in the
/// model). Stable entry point for every scenario's planner.
pub fn train(config: &TrainConfig, data: &Dataset) -> Result<MlpDenoiser, TrainError> {
    train_with_report(config, data).map(|(m, _)| m)
}

/// The architecture [`train`] builds for `config` and `data`.
pub fn architecture(config: &TrainConfig, data: &Dataset) -> Architecture {
    Architecture {
        x_dim: data.x_dim(),
        cond_dim: data.cond_dim(),
        hidden: config.hidden,
        blocks: config.blocks,
        time_embed_dim: config.time_embed_dim,
        activation: config.activation,
    }
}

/// One noised batch (inputs z = [x_τ | cond | temb(τ)] and targets ε) in normalised units.
struct BatchBuilder<'a> {
    arch: &'a Architecture,
    x: &'a [f32],
    cond: &'a [f32],
    sqrt_ab: Vec<f32>,
    sqrt_1mab: Vec<f32>,
    /// temb(τ) for every τ, T × time_embed_dim.
    temb: Vec<f32>,
    inpaint: &'a [usize],
}

impl BatchBuilder<'_> {
    /// Writes row `r` of z and target for data row `i`, timestep `t` and noise drawn from `rng`.
    fn row(&self, z: &mut [f32], target: &mut [f32], i: usize, t: usize, rng: &mut ChaCha8Rng) {
        let a = self.arch;
        let (xd, cd, ed) = (a.x_dim, a.cond_dim, a.time_embed_dim);
        let x0 = &self.x[i * xd..(i + 1) * xd];
        for d in 0..xd {
            let e: f32 = rng.sample(StandardNormal);
            target[d] = e;
            z[d] = self.sqrt_ab[t] * x0[d] + self.sqrt_1mab[t] * e;
        }
        for &d in self.inpaint {
            z[d] = x0[d];
        }
        z[xd..xd + cd].copy_from_slice(&self.cond[i * cd..(i + 1) * cd]);
        z[xd + cd..xd + cd + ed].copy_from_slice(&self.temb[t * ed..(t + 1) * ed]);
    }
}

/// [`train`], also returning what happened.
pub fn train_with_report(
    config: &TrainConfig,
    data: &Dataset,
) -> Result<(MlpDenoiser, TrainReport), TrainError> {
    config.validate(data.x_dim())?;
    let arch = architecture(config, data);
    arch.validate()?;
    let schedule: NoiseSchedule = config
        .schedule
        .build()
        .map_err(|reason| TrainError::Config {
            field: "schedule",
            value: format!("{:?}", config.schedule),
            reason,
        })?;
    let t_max = schedule.train_steps();
    let (xd, cd) = (arch.x_dim, arch.cond_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);

    // Split, then fit the statistics on the training rows only.
    let n = data.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let n_val = if config.val_fraction > 0.0 {
        ((n as f64 * config.val_fraction).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let (val_idx, train_idx) = order.split_at(n_val);
    let gather = |idx: &[usize], src: &[f32], w: usize| -> Vec<f32> {
        idx.iter()
            .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
            .collect()
    };
    let (mut xt, mut ct) = (
        gather(train_idx, data.x(), xd),
        gather(train_idx, data.cond(), cd),
    );
    let (mut xv, mut cv) = (
        gather(val_idx, data.x(), xd),
        gather(val_idx, data.cond(), cd),
    );
    let norm = if config.normalize {
        Normalization {
            x: MinMax::fit("x", &xt, xd)?,
            cond: MinMax::fit("cond", &ct, cd)?,
        }
    } else {
        Normalization::identity(xd, cd)
    };
    for (mm, v) in [
        (&norm.x, &mut xt),
        (&norm.x, &mut xv),
        (&norm.cond, &mut ct),
        (&norm.cond, &mut cv),
    ] {
        mm.normalize(v);
    }

    let mut temb = vec![0.0f32; t_max * arch.time_embed_dim];
    for (t, row) in temb.chunks_exact_mut(arch.time_embed_dim).enumerate() {
        sinusoidal(t, row);
    }
    let sqrt_ab: Vec<f32> = (0..t_max)
        .map(|t| schedule.alpha_bar(t).sqrt() as f32)
        .collect();
    let sqrt_1mab: Vec<f32> = (0..t_max)
        .map(|t| (1.0 - schedule.alpha_bar(t)).sqrt() as f32)
        .collect();
    let mut free = vec![true; xd];
    for &d in &config.inpaint {
        free[d] = false;
    }
    let builder = |x, cond| BatchBuilder {
        arch: &arch,
        x,
        cond,
        sqrt_ab: sqrt_ab.clone(),
        sqrt_1mab: sqrt_1mab.clone(),
        temb: temb.clone(),
        inpaint: &config.inpaint,
    };
    let train_b = builder(&xt, &ct);
    let val_b = builder(&xv, &cv);

    let mut params = Weights::init(&arch, &mut rng);
    let mut ema = params.clone();
    let mut best = ema.clone();
    let mut grads = Weights::zeros(&arch);
    let mut opt = AdamW::new(&params, config);
    let bs = config.batch_size;
    let mut tape = Tape::new(&arch, bs);
    let mut target = vec![0.0f32; bs * xd];
    let mut dy = vec![0.0f32; bs * xd];
    let (ind, n_train) = (arch.in_dim(), train_idx.len());

    // Fixed validation noise: one (τ, ε) per validation row, drawn once, so that evaluations
    // compare like with like.
    let mut val_rng = ChaCha8Rng::seed_from_u64(jm2d_shared::rng::derive_seed(config.seed, 1));
    let val_t: Vec<usize> = (0..n_val).map(|_| val_rng.random_range(0..t_max)).collect();
    let mut val_tape = Tape::new(&arch, bs.min(n_val.max(1)));
    let val_loss = |w: &Weights, val_tape: &mut Tape| -> f64 {
        let mut vr = val_rng.clone();
        let cap = val_tape.capacity();
        let (mut total, mut start) = (0.0, 0);
        let mut vt = vec![0.0f32; cap * xd];
        while start < n_val {
            let rows = cap.min(n_val - start);
            for r in 0..rows {
                let z = &mut val_tape.input_mut()[r * ind..(r + 1) * ind];
                val_b.row(
                    z,
                    &mut vt[r * xd..(r + 1) * xd],
                    start + r,
                    val_t[start + r],
                    &mut vr,
                );
            }
            net::forward(&arch, w, val_tape, rows);
            total += net::mse(&arch, val_tape, rows, &vt, &free, None) * rows as f64;
            start += rows;
        }
        total / n_val.max(1) as f64
    };

    let bar = if config.progress {
        let b = ProgressBar::new(config.steps as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} {per_sec} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let started = Instant::now();
    let mut recent: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let mut report = TrainReport {
        steps_run: 0,
        final_train_loss: f64::NAN,
        val_history: Vec::new(),
        best_val_loss: None,
        stopped_early: false,
        steps_per_s: 0.0,
        train_rows: n_train,
        val_rows: n_val,
    };
    let mut since_best = 0usize;
    for step in 0..config.steps {
        for r in 0..bs {
            let i = rng.random_range(0..n_train);
            let t = rng.random_range(0..t_max);
            let z = &mut tape.input_mut()[r * ind..(r + 1) * ind];
            train_b.row(z, &mut target[r * xd..(r + 1) * xd], i, t, &mut rng);
        }
        net::forward(&arch, &params, &mut tape, bs);
        let loss = net::mse(&arch, &tape, bs, &target, &free, Some(&mut dy));
        if !loss.is_finite() {
            bar.abandon();
            return Err(TrainError::Diverged { step });
        }
        net::backward(&arch, &params, &mut tape, bs, &dy, &mut grads);
        let lr = learning_rate(config, step);
        opt.step(&mut params, &grads, &mut ema, lr, config.ema_decay, step);
        report.steps_run = step + 1;
        recent.push_back(loss);
        if recent.len() > 100 {
            recent.pop_front();
        }
        let last = step + 1 == config.steps;
        if n_val > 0 && ((step + 1) % config.eval_every == 0 || last) {
            let v = val_loss(&ema, &mut val_tape);
            report.val_history.push((step + 1, v));
            tracing::info!(
                step = step + 1,
                train_loss = loss,
                val_loss = v,
                "evaluation"
            );
            if report.best_val_loss.is_none_or(|b| v < b) {
                report.best_val_loss = Some(v);
                best.clone_from(&ema);
                since_best = 0;
            } else {
                since_best += 1;
                if config.patience > 0 && since_best >= config.patience {
                    report.stopped_early = true;
                    break;
                }
            }
        }
        if step % 20 == 0 || last {
            let mean = recent.iter().sum::<f64>() / recent.len() as f64;
            let val = report
                .val_history
                .last()
                .map(|(_, v)| format!(" val {v:.4}"))
                .unwrap_or_default();
            bar.set_message(format!("loss {mean:.4}{val}"));
            bar.set_position(step as u64 + 1);
        }
    }
    bar.finish();
    report.final_train_loss = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
    report.steps_per_s = report.steps_run as f64 / started.elapsed().as_secs_f64();
    let weights = if n_val > 0 { best } else { ema };
    let model = MlpDenoiser::new(arch, weights, norm, schedule)?;
    Ok((model, report))
}
