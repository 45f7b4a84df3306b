//! The model-free seam: a batched ε-prediction network (or an exact stand-in).

use crate::error::DenoiseError;
use crate::schedule::NoiseSchedule;

/// The noise level of one denoiser call: the training timestep (what a network is conditioned on)
/// and its cumulative ᾱ (what a closed-form denoiser needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseLevel {
    pub timestep: usize,
    pub alpha_bar: f64,
}

/// Batched ε-prediction ε̂_θ(x_τ, τ, c).
///
/// Implementations must be row-independent (row r of the output depends only on row r of the
/// inputs): the sampler relies on it for results that do not depend on how rows are blocked.
pub trait Denoiser: Send + Sync {
    /// Width of a sample row (e.g. 64 for 32 planar actions).
    fn x_dim(&self) -> usize;
    /// Width of a condition row (0 for an unconditional model).
    fn cond_dim(&self) -> usize;
    /// The T-step schedule the model was trained with.
    fn train_schedule(&self) -> &NoiseSchedule;
    /// Predicts ε for `x` (rows × x_dim) at `level`, with conditions `cond` (rows × cond_dim),
    /// into `eps` (rows × x_dim).
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError>;
}

/// Checks the shapes of a [`Denoiser::predict_eps`] call; returns the row count.
pub fn check_shapes(
    d: &(impl Denoiser + ?Sized),
    x: &[f32],
    cond: &[f32],
    eps: &[f32],
) -> Result<usize, DenoiseError> {
    let xd = d.x_dim().max(1);
    let rows = x.len() / xd;
    let expect = |field, expected: usize, got: usize| {
        if expected == got {
            Ok(())
        } else {
            Err(DenoiseError::Shape {
                field,
                expected,
                got,
            })
        }
    };
    expect("x", rows * d.x_dim(), x.len())?;
    expect("cond", rows * d.cond_dim(), cond.len())?;
    expect("eps", x.len(), eps.len())?;
    Ok(rows)
}

/// The absent planner of model-based diffusion (MBD): x has width 0.
#[derive(Debug, Clone)]
pub struct NoPlanner {
    schedule: NoiseSchedule,
}

impl NoPlanner {
    pub fn new(schedule: NoiseSchedule) -> Self {
        Self { schedule }
    }
}

impl Default for NoPlanner {
    fn default() -> Self {
        Self {
            schedule: NoiseSchedule::cosine(100)
                .unwrap_or_else(|_| unreachable!("T = 100 is valid")),
        }
    }
}

impl Denoiser for NoPlanner {
    fn x_dim(&self) -> usize {
        0
    }
    fn cond_dim(&self) -> usize {
        0
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }
    fn predict_eps(
        &self,
        _: NoiseLevel,
        _: &[f32],
        _: &[f32],
        _: &mut [f32],
    ) -> Result<(), DenoiseError> {
        Ok(())
    }
}

/// Boxed and shared denoisers are denoisers (a binary picks its model at run time).
macro_rules! forward_denoiser {
    ($($ptr:ident)::+) => {
        impl<D: Denoiser + ?Sized> Denoiser for $($ptr)::+<D> {
            fn x_dim(&self) -> usize {
                (**self).x_dim()
            }
            fn cond_dim(&self) -> usize {
                (**self).cond_dim()
            }
            fn train_schedule(&self) -> &NoiseSchedule {
                (**self).train_schedule()
            }
            fn predict_eps(
                &self,
                level: NoiseLevel,
                x: &[f32],
                cond: &[f32],
                eps: &mut [f32],
            ) -> Result<(), DenoiseError> {
                (**self).predict_eps(level, x, cond, eps)
            }
        }
    };
}

forward_denoiser!(Box);
forward_denoiser!(std::sync::Arc);
