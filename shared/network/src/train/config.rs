//! Trainer configuration (TOML/JSON via serde, unknown keys rejected, explicit defaults) and errors.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::arch::Activation;
use crate::error::{ArchError, LoadError, NormError};
use crate::io::ScheduleMeta;
use crate::unet::CondFourier;

/// Everything the trainer needs besides the data. Defaults are Diffusion-Policy-like and sized for
/// the maze planner (hidden 256, 3 residual blocks, cosine T = 100).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Which network to train.
    pub arch: NetKind,
    /// The U-Net's shape (read when `arch = "unet"`).
    pub unet: UnetShape,
    /// Hidden width of the MLP.
    pub hidden: usize,
    /// Number of residual blocks.
    pub blocks: usize,
    /// Width of the sinusoidal timestep embedding (even, ≥ 4).
    pub time_embed_dim: usize,
    /// The nonlinearity.
    pub activation: Activation,
    /// The training noise schedule (stored in the model; the sampler strides it).
    pub schedule: ScheduleMeta,
    /// Optimiser steps (upper bound; early stopping may end sooner).
    pub steps: usize,
    /// Rows per optimiser step.
    pub batch_size: usize,
    /// Peak learning rate (after warm-up).
    pub lr: f64,
    /// Learning rate at the end of the cosine decay.
    pub min_lr: f64,
    /// Linear warm-up steps from 0 to `lr`.
    pub warmup_steps: usize,
    /// AdamW decoupled weight decay, applied to weight matrices (not biases).
    pub weight_decay: f64,
    /// AdamW β₁.
    pub beta1: f64,
    /// AdamW β₂.
    pub beta2: f64,
    /// AdamW ε.
    pub adam_eps: f64,
    /// EMA decay cap; the effective decay is min(ema_decay, (1 + s)/(10 + s)) at step s.
    pub ema_decay: f64,
    /// Fraction of the rows held out for validation (0 disables validation).
    pub val_fraction: f64,
    /// Evaluate the validation loss (with the EMA weights) every this many steps.
    pub eval_every: usize,
    /// Stop after this many evaluations without a new best validation loss (0: never stop early).
    /// The returned model is the EMA at the best validation loss.
    pub patience: usize,
    /// Seed of every random draw (initialisation, split, batches, noise): same seed, same model.
    pub seed: u64,
    /// x coordinates conditioned by inpainting (Diffuser style): in the noisy input they are
    /// replaced by their clean values, and they are excluded from the loss.
    pub inpaint: Vec<usize>,
    /// Std of Gaussian noise (normalised units) added to the inpainted coordinates in the
    /// network's input during training only; sampling still inpaints the clean values. The
    /// network then learns the plans of every demonstrated state within ~this distance of the
    /// given one (noise-augmented conditioning), a broader conditional than the demonstrations'
    /// exact one. 0 (the default, Diffuser's and the release's) inpaints them clean. Omitted
    /// from the serialised config when 0 so older checkpoints keep resuming.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub inpaint_noise: f64,
    /// Extra loss weights on chosen coordinates (Diffuser's `action_weight`: 10 on a_0); every
    /// other free coordinate weighs 1. The loss stays a mean over rows × free coordinates, so
    /// without entries it is the plain masked MSE. Omitted from the serialised config when empty
    /// so checkpoints of runs without weights keep resuming.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub loss_weights: Vec<LossWeight>,
    /// What the network's ε-prediction regresses onto: the drawn noise (the default, the
    /// denoising loss) or its expectation under a KDE of the training rows (distillation, see
    /// [`crate::train::teacher`]). Omitted from the serialised config when `sampled` so older
    /// checkpoints keep resuming.
    #[serde(skip_serializing_if = "EpsTarget::is_sampled")]
    pub target: EpsTarget,
    /// Fit min-max statistics on the training rows (Diffusion Policy style). `false` stores the
    /// identity map (min −1, max 1), for data already in the sampler's units (e.g. the Donut).
    pub normalize: bool,
    /// Show an indicatif progress bar (stderr).
    pub progress: bool,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The regression target of the ε-prediction (TOML: `[target] kind = "kde"  std = 0.04
/// stride = 2`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum EpsTarget {
    /// The ε that noised the row (the denoising loss; its minimiser is E[ε | x_τ]).
    #[default]
    Sampled,
    /// E[ε | x_τ] under a Gaussian KDE of every `stride`-th training row with kernel std `std`
    /// (normalised units): the same minimiser for that smoothed data, without the drawn noise's
    /// variance. Costs 2 × components × x_dim multiply-adds per row on top of the network.
    /// Needs clean inpainted coordinates (`inpaint_noise = 0`).
    Kde {
        /// Kernel std (normalised units), in (0, 1].
        std: f64,
        /// Every `stride`-th training row is a component (≥ 1).
        stride: usize,
    },
}

impl EpsTarget {
    fn is_sampled(&self) -> bool {
        *self == EpsTarget::Sampled
    }
}

/// A loss weight on some x coordinates (TOML: `[[loss_weights]] coords = [4, 5]  weight = 10.0`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeight {
    /// x coordinates (each < x_dim, not inpainted).
    pub coords: Vec<usize>,
    /// Weight of their squared error (finite, > 0).
    pub weight: f64,
}

/// The trainable architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NetKind {
    /// The residual MLP (`hidden`, `blocks`, `activation`).
    #[default]
    Mlp,
    /// The temporal U-Net (`unet`; Mish throughout).
    Unet,
}

/// Shape of the U-Net (see [`crate::UnetArchitecture`]); the time embedding width is the
/// config's `time_embed_dim`, the channels per step are x_dim / `horizon`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnetShape {
    /// Plan steps per row (0: unset, an error for `arch = "unet"`).
    pub horizon: usize,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    /// FiLM with scale and bias (true) or bias only.
    pub film_scale: bool,
    /// Fixed Fourier features of condition columns in the global feature (none by default).
    /// Not written when absent, so the configuration key of earlier checkpoints is unchanged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cond_fourier: Option<CondFourier>,
}

impl Default for UnetShape {
    fn default() -> Self {
        Self {
            horizon: 0,
            down_dims: vec![32, 64, 128],
            kernel_size: 5,
            n_groups: 8,
            film_scale: true,
            cond_fourier: None,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            arch: NetKind::Mlp,
            unet: UnetShape::default(),
            hidden: 256,
            blocks: 3,
            time_embed_dim: 32,
            activation: Activation::Silu,
            schedule: ScheduleMeta::Cosine { train_steps: 100 },
            steps: 20_000,
            batch_size: 256,
            lr: 1e-3,
            min_lr: 1e-5,
            warmup_steps: 500,
            weight_decay: 1e-6,
            beta1: 0.9,
            beta2: 0.999,
            adam_eps: 1e-8,
            ema_decay: 0.999,
            val_fraction: 0.05,
            eval_every: 500,
            patience: 0,
            seed: 0,
            inpaint: Vec::new(),
            inpaint_noise: 0.0,
            loss_weights: Vec::new(),
            target: EpsTarget::Sampled,
            normalize: true,
            progress: true,
        }
    }
}

/// Failure of a training run.
#[derive(Debug, Error)]
pub enum TrainError {
    #[error("train config `{field}` = {value} is invalid: {reason}")]
    Config {
        field: &'static str,
        value: String,
        reason: String,
    },
    #[error("training data: {0}")]
    Data(#[from] NormError),
    #[error("training data: `{field}` {reason}")]
    Dataset { field: &'static str, reason: String },
    #[error("architecture: {0}")]
    Arch(#[from] ArchError),
    #[error("the training loss became non-finite at step {step}")]
    Diverged { step: usize },
    #[error("assembling the trained model: {0}")]
    Build(#[from] LoadError),
    #[error("training checkpoint {path}: {reason}")]
    Checkpoint {
        path: std::path::PathBuf,
        reason: String,
    },
}

impl TrainConfig {
    /// Checks every field against its limit; `x_dim` is needed for `inpaint`.
    pub fn validate(&self, x_dim: usize) -> Result<(), TrainError> {
        let bad = |field: &'static str, value: String, reason: &str| {
            Err(TrainError::Config {
                field,
                value,
                reason: reason.to_string(),
            })
        };
        if self.steps == 0 {
            return bad("steps", "0".into(), "must be at least 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "0".into(), "must be at least 1");
        }
        if self.eval_every == 0 {
            return bad("eval_every", "0".into(), "must be at least 1");
        }
        let unit = |field, v: f64, lo: f64, hi: f64, lo_open: bool, hi_open: bool| {
            let ok = v.is_finite()
                && if lo_open { v > lo } else { v >= lo }
                && if hi_open { v < hi } else { v <= hi };
            if ok {
                Ok(())
            } else {
                let l = if lo_open { '(' } else { '[' };
                let h = if hi_open { ')' } else { ']' };
                bad(
                    field,
                    v.to_string(),
                    &format!("must be in {l}{lo}, {hi}{h}"),
                )
            }
        };
        unit("lr", self.lr, 0.0, 10.0, true, false)?;
        unit("min_lr", self.min_lr, 0.0, self.lr, false, false)?;
        unit("weight_decay", self.weight_decay, 0.0, 1.0, false, false)?;
        unit("beta1", self.beta1, 0.0, 1.0, false, true)?;
        unit("beta2", self.beta2, 0.0, 1.0, false, true)?;
        unit("adam_eps", self.adam_eps, 0.0, 1.0, true, false)?;
        unit("ema_decay", self.ema_decay, 0.0, 1.0, false, true)?;
        unit("val_fraction", self.val_fraction, 0.0, 0.5, false, false)?;
        unit("inpaint_noise", self.inpaint_noise, 0.0, 1.0, false, false)?;
        if self.inpaint_noise > 0.0 && self.inpaint.is_empty() {
            return bad(
                "inpaint_noise",
                self.inpaint_noise.to_string(),
                "needs inpainted coordinates (`inpaint`) to act on",
            );
        }
        if let EpsTarget::Kde { std, stride } = self.target {
            unit("target.std", std, 0.0, 1.0, true, false)?;
            if stride == 0 {
                return bad("target.stride", "0".into(), "must be at least 1");
            }
            if self.inpaint_noise > 0.0 {
                return bad(
                    "inpaint_noise",
                    self.inpaint_noise.to_string(),
                    "must be 0 with a KDE target (the teacher conditions on clean inpainted values)",
                );
            }
        }
        let mut seen = vec![false; x_dim];
        for &d in &self.inpaint {
            if d >= x_dim {
                return bad(
                    "inpaint",
                    d.to_string(),
                    &format!("coordinate must be < x_dim = {x_dim}"),
                );
            }
            if seen[d] {
                return bad("inpaint", d.to_string(), "listed twice");
            }
            seen[d] = true;
        }
        let mut weighted = vec![false; x_dim];
        for w in &self.loss_weights {
            unit("loss_weights.weight", w.weight, 0.0, 1e6, true, false)?;
            for &d in &w.coords {
                if d >= x_dim {
                    return bad(
                        "loss_weights.coords",
                        d.to_string(),
                        &format!("coordinate must be < x_dim = {x_dim}"),
                    );
                }
                if seen[d] {
                    return bad(
                        "loss_weights.coords",
                        d.to_string(),
                        "is inpainted (excluded from the loss), so it cannot carry a weight",
                    );
                }
                if weighted[d] {
                    return bad("loss_weights.coords", d.to_string(), "weighted twice");
                }
                weighted[d] = true;
            }
        }
        if self.inpaint.len() == x_dim {
            return bad(
                "inpaint",
                format!("{} coordinates", x_dim),
                "inpainting every coordinate leaves nothing to learn",
            );
        }
        Ok(())
    }
}
