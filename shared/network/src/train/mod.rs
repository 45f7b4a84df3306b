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
//! coordinates. With `target = kde` ([`EpsTarget::Kde`]) the target is not the drawn ε but
//! E[ε | x_τ] under a Gaussian KDE of the training rows ([`teacher::KdeTeacher`]): the same
//! minimiser for that data, without the drawn noise's variance.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod net;
pub mod nets;
pub mod optim;
pub mod teacher;

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use jm2d_shared::NoiseSchedule;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub use config::{EpsTarget, LossWeight, NetKind, TrainConfig, TrainError, UnetShape};
pub use data::Dataset;

use crate::arch::Architecture;
use crate::model::MlpDenoiser;
use crate::norm::{MinMax, Normalization};
use crate::planner::PlannerNet;
use crate::unet::UnetArchitecture;
use nets::{MlpNet, ParamSlices, TrainNet, UnetNet};
use optim::{AdamW, learning_rate};

/// What happened during a run, besides the model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainReport {
    /// Optimiser steps taken (including those of earlier sessions of a resumed run).
    pub steps_run: usize,
    /// Mean training loss over the last min(100, steps_run) steps.
    pub final_train_loss: f64,
    /// (step, EMA validation loss) at every evaluation.
    pub val_history: Vec<(usize, f64)>,
    /// Best EMA validation loss, if validation was on.
    pub best_val_loss: Option<f64>,
    /// (step, score) of every closed-loop selection check ([`Selector`]).
    pub selection_history: Vec<(usize, f64)>,
    /// Best selection score (the returned weights when a selector ran).
    pub best_score: Option<f64>,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
    /// Set when [`RunOptions::stop_after`] ended this session before `steps`: the checkpoint
    /// holds the run, and the returned model is the EMA so far.
    pub paused_at: Option<usize>,
    /// The step a resumed session started from.
    pub resumed_from: Option<usize>,
    /// Optimiser steps per second of wall time in this session (including batch assembly,
    /// evaluations and checks).
    pub steps_per_s: f64,
    /// Training FLOPs per second (3 × forward FLOPs × batch × steps/s).
    pub gflops_per_s: f64,
    /// Rows of training / validation data.
    pub train_rows: usize,
    pub val_rows: usize,
}

/// A closed-loop check that picks the returned weights: every `every` steps (and at the end)
/// the EMA model is scored (higher is better, e.g. a success rate over rollouts); the best
/// score's weights are returned (the earliest on ties).
pub struct Selector<'a> {
    pub every: usize,
    pub score: Box<dyn FnMut(&PlannerNet) -> f64 + 'a>,
}

impl std::fmt::Debug for Selector<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Selector")
            .field("every", &self.every)
            .finish_non_exhaustive()
    }
}

/// How a run is carried out (not part of the model: nothing here changes what is learned,
/// except that a [`Selector`] chooses among the EMA snapshots).
#[derive(Debug, Default)]
pub struct RunOptions<'a> {
    /// Checkpoint file (written every `checkpoint_every` steps and when the session ends).
    pub checkpoint: Option<PathBuf>,
    /// Steps between checkpoints (0: only at the end of the session).
    pub checkpoint_every: usize,
    /// Continue from `checkpoint` if the file exists (it must come from the same configuration).
    pub resume: bool,
    /// End this session once this many steps in total have run (a run spread over sessions).
    pub stop_after: Option<usize>,
    /// Fine-tuning: start from the weights (and EMA weights) of this training checkpoint, or from
    /// the weights of this U-Net model file, of the same architecture but possibly other settings
    /// and data, with a fresh optimiser at step 0 (the normalisation is fitted to this run's data
    /// as usual). Ignored when `resume` continues this run's own checkpoint.
    pub init_from: Option<PathBuf>,
    pub selector: Option<Selector<'a>>,
    /// Threads one optimiser step runs on (0 or 1: the calling thread only). The batch is split
    /// into this many row shards, each forward and backward on its own thread, and their
    /// gradients summed: the same step as one thread up to float summation order (so a run is
    /// reproducible for a given thread count, not across counts).
    pub threads: usize,
}

/// Trains an MLP on `data` (raw units; the min-max statistics are fitted here and stored in the
/// model). Stable entry point for every scenario's MLP planner.
pub fn train(config: &TrainConfig, data: &Dataset) -> Result<MlpDenoiser, TrainError> {
    train_with_report(config, data).map(|(m, _)| m)
}

/// [`train`], also returning what happened. `config.arch` must be `mlp` (see [`train_planner`]).
pub fn train_with_report(
    config: &TrainConfig,
    data: &Dataset,
) -> Result<(MlpDenoiser, TrainReport), TrainError> {
    match train_planner(config, data, RunOptions::default())? {
        (PlannerNet::Mlp(m), r) => Ok((m, r)),
        (PlannerNet::Unet(_), _) => Err(TrainError::Config {
            field: "arch",
            value: "unet".into(),
            reason: "train_with_report returns an MLP; use train_planner".into(),
        }),
    }
}

/// The MLP architecture [`train`] builds for `config` and `data`.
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

/// The U-Net architecture `config.unet` gives for `data` (plan rows of `horizon` steps).
pub fn unet_architecture(
    config: &TrainConfig,
    data: &Dataset,
) -> Result<UnetArchitecture, TrainError> {
    let u = &config.unet;
    let bad = |reason: String| TrainError::Config {
        field: "unet.horizon",
        value: u.horizon.to_string(),
        reason,
    };
    if u.horizon == 0 {
        return Err(bad(
            "must be set for arch = \"unet\" (x_dim = horizon × values per step)".into(),
        ));
    }
    if !data.x_dim().is_multiple_of(u.horizon) {
        return Err(bad(format!("must divide x_dim = {}", data.x_dim())));
    }
    let arch = UnetArchitecture {
        horizon: u.horizon,
        transition_dim: data.x_dim() / u.horizon,
        cond_dim: data.cond_dim(),
        down_dims: u.down_dims.clone(),
        kernel_size: u.kernel_size,
        n_groups: u.n_groups,
        time_embed_dim: config.time_embed_dim,
        film_scale: u.film_scale,
        cond_fourier: u.cond_fourier.clone(),
    };
    arch.validate()?;
    Ok(arch)
}

/// Trains the architecture `config.arch` names, with checkpoints, resume and closed-loop
/// selection as `opts` asks.
pub fn train_planner(
    config: &TrainConfig,
    data: &Dataset,
    opts: RunOptions<'_>,
) -> Result<(PlannerNet, TrainReport), TrainError> {
    config.validate(data.x_dim())?;
    let schedule: NoiseSchedule = config
        .schedule
        .build()
        .map_err(|reason| TrainError::Config {
            field: "schedule",
            value: format!("{:?}", config.schedule),
            reason,
        })?;
    match config.arch {
        NetKind::Mlp => {
            let arch = architecture(config, data);
            arch.validate()?;
            run(
                &MlpNet::new(arch, schedule.train_steps()),
                config,
                data,
                schedule,
                opts,
            )
        }
        NetKind::Unet => {
            let arch = unet_architecture(config, data)?;
            run(&UnetNet::new(arch), config, data, schedule, opts)
        }
    }
}

/// The starting weights of a fine-tuning run: a training checkpoint's params and EMA, or a U-Net
/// model file's weights for both.
fn init_weights(path: &std::path::Path) -> Result<checkpoint::Weights, TrainError> {
    if let Some(w) = checkpoint::load_weights(path)? {
        return Ok(w);
    }
    let not_usable = |reason: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    match crate::planner::load_denoiser(path) {
        Ok(PlannerNet::Unet(u)) => Ok(checkpoint::Weights {
            params: u.params().to_vec(),
            ema: u.params().to_vec(),
        }),
        Ok(PlannerNet::Mlp(_)) => Err(not_usable(
            "an MLP model file cannot seed fine-tuning (its serving layout is not the trainer's); pass the run's training checkpoint".into(),
        )),
        Err(e) => Err(not_usable(format!(
            "neither a training checkpoint nor a model file: {e}"
        ))),
    }
}

/// Noised batches in normalised units: x_τ = √ᾱ_τ x₀ + √(1−ᾱ_τ) ε with inpainted coordinates
/// clean, target ε.
struct BatchBuilder<'a> {
    x_dim: usize,
    cond_dim: usize,
    x: &'a [f32],
    cond: &'a [f32],
    sqrt_ab: &'a [f32],
    sqrt_1mab: &'a [f32],
    inpaint: &'a [usize],
    /// Std of the noise on the inpainted coordinates (0: clean; validation rows always clean).
    inpaint_noise: f32,
}

impl BatchBuilder<'_> {
    /// Writes x_τ, cond and target rows for data row `i` at timestep `t`, noise from `rng`.
    fn row(
        &self,
        xt: &mut [f32],
        cond: &mut [f32],
        target: &mut [f32],
        i: usize,
        t: usize,
        rng: &mut ChaCha8Rng,
    ) {
        let (xd, cd) = (self.x_dim, self.cond_dim);
        let x0 = &self.x[i * xd..(i + 1) * xd];
        for d in 0..xd {
            let e: f32 = rng.sample(StandardNormal);
            target[d] = e;
            xt[d] = self.sqrt_ab[t] * x0[d] + self.sqrt_1mab[t] * e;
        }
        for &d in self.inpaint {
            xt[d] = x0[d];
            if self.inpaint_noise > 0.0 {
                let e: f32 = rng.sample(StandardNormal);
                xt[d] += self.inpaint_noise * e;
            }
        }
        cond.copy_from_slice(&self.cond[i * cd..(i + 1) * cd]);
    }
}

/// Σ w_d (ŷ − y)² over rows × coordinates, divided by rows × (coordinates with w_d > 0);
/// dL/dŷ into `dy` when given. `weights` has one entry per coordinate (x_dim): 0 excludes it
/// (inpainted), 1 is the plain MSE (so all-0/1 weights give the masked MSE exactly).
pub fn weighted_mse(y: &[f32], target: &[f32], weights: &[f32], dy: Option<&mut [f32]>) -> f64 {
    let xd = weights.len();
    let rows = y.len() / xd.max(1);
    let count = (rows * weights.iter().filter(|w| **w > 0.0).count()).max(1) as f64;
    let mut sum = 0.0f64;
    for (i, (p, t)) in y.iter().zip(target).enumerate() {
        let w = weights[i % xd];
        if w > 0.0 {
            let d = (*p - *t) as f64;
            sum += w as f64 * d * d;
        }
    }
    if let Some(dy) = dy {
        let s = (2.0 / count) as f32;
        for (i, ((g, p), t)) in dy.iter_mut().zip(y).zip(target).enumerate() {
            let w = weights[i % xd];
            *g = if w > 0.0 { s * w * (*p - *t) } else { 0.0 };
        }
    }
    sum / count
}

/// Per-coordinate loss weights (x_dim): 0 on inpainted coordinates, the config's
/// `loss_weights` where given, 1 elsewhere.
fn coordinate_weights(config: &TrainConfig, x_dim: usize) -> Vec<f32> {
    let mut w = vec![1.0f32; x_dim];
    for lw in &config.loss_weights {
        for &d in &lw.coords {
            w[d] = lw.weight as f32;
        }
    }
    for &d in &config.inpaint {
        w[d] = 0.0;
    }
    w
}

/// Everything that evolves during a run (checkpointed).
struct Run<P: ParamSlices> {
    params: P,
    ema: P,
    best_val: P,
    best_score: P,
    opt: AdamW<P>,
    since_best: usize,
    recent: std::collections::VecDeque<f64>,
    report: TrainReport,
}

impl<P: ParamSlices> Run<P> {
    fn tensors(&self) -> checkpoint::Tensors {
        checkpoint::Tensors {
            params: self.params.flat(),
            ema: self.ema.flat(),
            best_val: self.best_val.flat(),
            best_score: self.best_score.flat(),
            adam_m: self.opt.m.flat(),
            adam_v: self.opt.v.flat(),
        }
    }

    fn restore(
        &mut self,
        path: &std::path::Path,
        t: &checkpoint::Tensors,
    ) -> Result<(), TrainError> {
        let ok = self.params.set_flat(&t.params)
            && self.ema.set_flat(&t.ema)
            && self.best_val.set_flat(&t.best_val)
            && self.best_score.set_flat(&t.best_score)
            && self.opt.m.set_flat(&t.adam_m)
            && self.opt.v.set_flat(&t.adam_v);
        if ok {
            Ok(())
        } else {
            Err(TrainError::Checkpoint {
                path: path.to_path_buf(),
                reason: "its tensors do not fit this architecture".into(),
            })
        }
    }

    fn save(
        &self,
        path: &std::path::Path,
        config: &TrainConfig,
        step: usize,
        rng: &ChaCha8Rng,
    ) -> Result<(), TrainError> {
        let state = checkpoint::RunState {
            step,
            adam_t: self.opt.t,
            rng_word_pos: rng.get_word_pos().to_string(),
            since_best: self.since_best,
            // JSON has no NaN: the loss so far stands in for the not-yet-final one.
            report: TrainReport {
                final_train_loss: self.recent.iter().sum::<f64>() / self.recent.len().max(1) as f64,
                ..self.report.clone()
            },
            recent: self.recent.iter().copied().collect(),
        };
        checkpoint::save(path, config, &state, &self.tensors())
    }
}

/// Rows `start .. start + count` of a batch of `rows`, in `shards` near-equal parts (at most
/// `rows` parts, none empty).
fn row_shards(rows: usize, shards: usize) -> Vec<(usize, usize)> {
    let k = shards.clamp(1, rows.max(1));
    let (base, extra) = (rows / k, rows % k);
    let mut at = 0;
    (0..k)
        .map(|i| {
            let n = base + usize::from(i < extra);
            let s = (at, n);
            at += n;
            s
        })
        .collect()
}

/// One shard's share of a batch step: its rows of the inputs and targets, its tape and its
/// gradient buffer (`dy` rows of the shard).
struct Shard<'b, T, P> {
    rows: usize,
    x: &'b [f32],
    cond: &'b [f32],
    taus: &'b [usize],
    target: &'b [f32],
    dy: &'b mut [f32],
    tape: &'b mut T,
    grads: &'b mut P,
}

/// Forward, loss and backward of one shard; the loss and `dy` are scaled by `share` (its rows /
/// the batch's) so that the shards' sums are the whole batch's mean loss and gradient.
fn shard_step<N: TrainNet>(
    net: &N,
    params: &N::Params,
    weights: &[f32],
    share: f64,
    sh: Shard<'_, N::Tape, N::Params>,
) -> f64 {
    let y = net.forward(params, sh.tape, sh.rows, sh.x, sh.cond, sh.taus);
    let loss = weighted_mse(y, sh.target, weights, Some(&mut *sh.dy));
    let f = share as f32;
    sh.dy.iter_mut().for_each(|g| *g *= f);
    net.backward(params, sh.tape, sh.rows, sh.dy, sh.grads);
    loss * share
}

fn run<N: TrainNet + Sync>(
    net: &N,
    config: &TrainConfig,
    data: &Dataset,
    schedule: NoiseSchedule,
    mut opts: RunOptions<'_>,
) -> Result<(PlannerNet, TrainReport), TrainError> {
    let t_max = schedule.train_steps();
    let (xd, cd) = (data.x_dim(), data.cond_dim());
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
    let sqrt_ab: Vec<f32> = (0..t_max)
        .map(|t| schedule.alpha_bar(t).sqrt() as f32)
        .collect();
    let sqrt_1mab: Vec<f32> = (0..t_max)
        .map(|t| (1.0 - schedule.alpha_bar(t)).sqrt() as f32)
        .collect();
    let loss_weights = coordinate_weights(config, xd);
    let builder = |x, cond, inpaint_noise| BatchBuilder {
        x_dim: xd,
        cond_dim: cd,
        x,
        cond,
        sqrt_ab: &sqrt_ab,
        sqrt_1mab: &sqrt_1mab,
        inpaint: &config.inpaint,
        inpaint_noise,
    };
    let train_b = builder(&xt, &ct, config.inpaint_noise as f32);
    let teacher = match config.target {
        EpsTarget::Sampled => None,
        EpsTarget::Kde { std, stride } => {
            let t = teacher::KdeTeacher::new(&xt, xd, stride, std, &config.inpaint)?;
            tracing::info!(
                components = t.components(),
                std,
                "regressing onto the KDE's E[eps | x_t]"
            );
            Some(t)
        }
    };
    let alpha_bar: Vec<f64> = (0..t_max).map(|t| schedule.alpha_bar(t)).collect();
    let mut batch_ab = vec![0.0f64; config.batch_size];
    // Validation measures the network as it samples: with the conditioning clean.
    let val_b = builder(&xv, &cv, 0.0);

    let params = net.init(&mut rng);
    let bs = config.batch_size;
    let n_train = train_idx.len();
    let mut run = Run {
        ema: params.clone(),
        best_val: params.clone(),
        best_score: params.clone(),
        opt: AdamW::new(&params, config),
        params,
        since_best: 0,
        recent: std::collections::VecDeque::new(),
        report: TrainReport {
            steps_run: 0,
            final_train_loss: f64::NAN,
            val_history: Vec::new(),
            best_val_loss: None,
            selection_history: Vec::new(),
            best_score: None,
            stopped_early: false,
            paused_at: None,
            resumed_from: None,
            steps_per_s: 0.0,
            gflops_per_s: 0.0,
            train_rows: n_train,
            val_rows: n_val,
        },
    };
    let mut grads = run.params.zeros_like();
    let shards = row_shards(bs, opts.threads);
    let mut tapes: Vec<N::Tape> = shards.iter().map(|&(_, n)| net.tape(n)).collect();
    // The first shard's gradients go to `grads`; the others' here, then are added to it.
    let mut more_grads: Vec<N::Params> = (1..shards.len()).map(|_| grads.zeros_like()).collect();
    let (mut bx, mut bc) = (vec![0.0f32; bs * xd], vec![0.0f32; bs * cd]);
    let mut target = vec![0.0f32; bs * xd];
    let mut dy = vec![0.0f32; bs * xd];
    let mut taus = vec![0usize; bs];

    let mut start_step = 0;
    if let (true, Some(path)) = (opts.resume, &opts.checkpoint)
        && path.is_file()
    {
        let (state, t) = checkpoint::load(path, config)?;
        run.restore(path, &t)?;
        run.opt.t = state.adam_t;
        run.since_best = state.since_best;
        run.recent = state.recent.into_iter().collect();
        run.report = state.report;
        let pos: u128 = state
            .rng_word_pos
            .parse()
            .map_err(|_| TrainError::Checkpoint {
                path: path.clone(),
                reason: "bad rng_word_pos".into(),
            })?;
        rng.set_word_pos(pos);
        start_step = state.step;
        run.report.resumed_from = Some(start_step);
        run.report.paused_at = None;
        tracing::info!(step = start_step, path = %path.display(), "resuming training");
    } else if let Some(path) = &opts.init_from {
        let t = init_weights(path)?;
        let ok = run.params.set_flat(&t.params)
            && run.ema.set_flat(&t.ema)
            && run.best_val.set_flat(&t.ema)
            && run.best_score.set_flat(&t.ema);
        if !ok {
            return Err(TrainError::Checkpoint {
                path: path.clone(),
                reason: "its weights do not fit this architecture (fine-tuning keeps the network's shape)".into(),
            });
        }
        tracing::info!(path = %path.display(), "fine-tuning from these weights");
    }

    // Fixed validation noise: one (τ, ε) per validation row, drawn once, so that evaluations
    // compare like with like.
    let mut val_rng = ChaCha8Rng::seed_from_u64(jm2d_shared::rng::derive_seed(config.seed, 1));
    let val_t: Vec<usize> = (0..n_val).map(|_| val_rng.random_range(0..t_max)).collect();
    let val_cap = bs.min(n_val.max(1));
    let mut val_tape = net.tape(val_cap);
    let val_loss = |w: &N::Params, val_tape: &mut N::Tape| -> f64 {
        let mut vr = val_rng.clone();
        let (mut total, mut start) = (0.0, 0);
        let mut vx = vec![0.0f32; val_cap * xd];
        let mut vc = vec![0.0f32; val_cap * cd];
        let mut vt = vec![0.0f32; val_cap * xd];
        while start < n_val {
            let rows = val_cap.min(n_val - start);
            for r in 0..rows {
                val_b.row(
                    &mut vx[r * xd..(r + 1) * xd],
                    &mut vc[r * cd..(r + 1) * cd],
                    &mut vt[r * xd..(r + 1) * xd],
                    start + r,
                    val_t[start + r],
                    &mut vr,
                );
            }
            let y = net.forward(w, val_tape, rows, &vx, &vc, &val_t[start..start + rows]);
            total += weighted_mse(y, &vt[..rows * xd], &loss_weights, None) * rows as f64;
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
        b.set_position(start_step as u64);
        b
    } else {
        ProgressBar::hidden()
    };
    let started = Instant::now();
    let mut steps_this_session = 0usize;
    let mut step = start_step;
    while step < config.steps {
        if opts.stop_after.is_some_and(|s| step >= s) {
            run.report.paused_at = Some(step);
            break;
        }
        for r in 0..bs {
            let i = rng.random_range(0..n_train);
            let t = rng.random_range(0..t_max);
            taus[r] = t;
            train_b.row(
                &mut bx[r * xd..(r + 1) * xd],
                &mut bc[r * cd..(r + 1) * cd],
                &mut target[r * xd..(r + 1) * xd],
                i,
                t,
                &mut rng,
            );
        }
        if let Some(teacher) = &teacher {
            // The drawn ε stays drawn (the rng stream is the same as a sampled-target run's);
            // only what the loss compares against changes.
            for (ab, &t) in batch_ab.iter_mut().zip(&taus) {
                *ab = alpha_bar[t];
            }
            teacher.eps(&batch_ab, &bx, &mut target, opts.threads);
        }
        let loss = {
            let (params, weights) = (&run.params, &loss_weights[..]);
            let mut parts = Vec::with_capacity(shards.len());
            let (mut dy_rest, mut tape_rest) = (&mut dy[..], &mut tapes[..]);
            let mut grad_rest = std::iter::once(&mut grads).chain(more_grads.iter_mut());
            for &(a, n) in &shards {
                let (dy_s, d) = dy_rest.split_at_mut(n * xd);
                let (tape_s, t) = tape_rest
                    .split_first_mut()
                    .unwrap_or_else(|| unreachable!("one tape per shard"));
                dy_rest = d;
                tape_rest = t;
                let grads_s = grad_rest
                    .next()
                    .unwrap_or_else(|| unreachable!("one gradient buffer per shard"));
                parts.push(Shard {
                    rows: n,
                    x: &bx[a * xd..(a + n) * xd],
                    cond: &bc[a * cd..(a + n) * cd],
                    taus: &taus[a..a + n],
                    target: &target[a * xd..(a + n) * xd],
                    dy: dy_s,
                    tape: tape_s,
                    grads: grads_s,
                });
            }
            let share = |n: usize| n as f64 / bs as f64;
            let mut parts = parts.into_iter();
            let first = parts
                .next()
                .unwrap_or_else(|| unreachable!("at least one shard"));
            std::thread::scope(|scope| {
                let others: Vec<_> = parts
                    .map(|sh| {
                        let w = share(sh.rows);
                        scope.spawn(move || shard_step(net, params, weights, w, sh))
                    })
                    .collect();
                let w = share(first.rows);
                let mut loss = shard_step(net, params, weights, w, first);
                for h in others {
                    loss += h.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
                }
                loss
            })
        };
        if !loss.is_finite() {
            bar.abandon();
            return Err(TrainError::Diverged { step });
        }
        for g in &more_grads {
            for (dst, (src, _)) in grads.slices_mut().into_iter().zip(g.slices()) {
                dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
            }
        }
        let lr = learning_rate(config, step);
        run.opt.step(
            &mut run.params,
            &grads,
            &mut run.ema,
            lr,
            config.ema_decay,
            step,
        );
        step += 1;
        steps_this_session += 1;
        run.report.steps_run = step;
        run.recent.push_back(loss);
        if run.recent.len() > 100 {
            run.recent.pop_front();
        }
        let last = step == config.steps;
        if n_val > 0 && (step % config.eval_every == 0 || last) {
            let v = val_loss(&run.ema, &mut val_tape);
            run.report.val_history.push((step, v));
            tracing::info!(step, train_loss = loss, val_loss = v, "evaluation");
            if run.report.best_val_loss.is_none_or(|b| v < b) {
                run.report.best_val_loss = Some(v);
                run.best_val.clone_from(&run.ema);
                run.since_best = 0;
            } else {
                run.since_best += 1;
                if config.patience > 0 && run.since_best >= config.patience {
                    run.report.stopped_early = true;
                    last_selection(net, &mut run, &mut opts, &norm, &schedule, step)?;
                    break;
                }
            }
        }
        if opts
            .selector
            .as_ref()
            .is_some_and(|s| step % s.every.max(1) == 0 || last)
        {
            last_selection(net, &mut run, &mut opts, &norm, &schedule, step)?;
        }
        if let Some(path) = &opts.checkpoint
            && opts.checkpoint_every > 0
            && step % opts.checkpoint_every == 0
            && !last
        {
            run.save(path, config, step, &rng)?;
        }
        if step % 20 == 0 || last {
            let mean = run.recent.iter().sum::<f64>() / run.recent.len() as f64;
            let val = run
                .report
                .val_history
                .last()
                .map(|(_, v)| format!(" val {v:.4}"))
                .unwrap_or_default();
            let sel = run
                .report
                .selection_history
                .last()
                .map(|(_, v)| format!(" score {v:.3}"))
                .unwrap_or_default();
            bar.set_message(format!("loss {mean:.4}{val}{sel}"));
            bar.set_position(step as u64);
        }
    }
    bar.finish();
    if let Some(path) = &opts.checkpoint {
        run.save(path, config, step, &rng)?;
    }
    let r = &mut run.report;
    r.final_train_loss = run.recent.iter().sum::<f64>() / run.recent.len().max(1) as f64;
    r.steps_per_s = steps_this_session as f64 / started.elapsed().as_secs_f64().max(1e-9);
    r.gflops_per_s = r.steps_per_s * 3.0 * net.forward_flops_per_row() * bs as f64 / 1e9;
    let report = run.report.clone();
    let weights = if report.paused_at.is_some() {
        run.ema
    } else if report.best_score.is_some() {
        run.best_score
    } else if n_val > 0 {
        run.best_val
    } else {
        run.ema
    };
    Ok((net.model(weights, norm, schedule)?, report))
}

/// Scores the current EMA with the selector (if any) and keeps it when it is the best so far.
fn last_selection<N: TrainNet>(
    net: &N,
    run: &mut Run<N::Params>,
    opts: &mut RunOptions<'_>,
    norm: &Normalization,
    schedule: &NoiseSchedule,
    step: usize,
) -> Result<(), TrainError> {
    let Some(sel) = opts.selector.as_mut() else {
        return Ok(());
    };
    if run
        .report
        .selection_history
        .last()
        .is_some_and(|(s, _)| *s == step)
    {
        return Ok(());
    }
    let model = net.model(run.ema.clone(), norm.clone(), schedule.clone())?;
    let score = (sel.score)(&model);
    tracing::info!(step, score, "closed-loop selection check");
    run.report.selection_history.push((step, score));
    if run.report.best_score.is_none_or(|b| score > b) {
        run.report.best_score = Some(score);
        run.best_score.clone_from(&run.ema);
    }
    Ok(())
}
