//! Reusable per-call scratch shared by concurrent callers, and the checks every network's
//! `predict_eps` starts with.

use std::sync::Mutex;

use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel};

/// Free scratch values: a call takes one (or makes the first, when it runs concurrently with all
/// existing ones) and gives it back, so steady-state calls do not allocate.
#[derive(Debug)]
pub(crate) struct ScratchPool<T>(Mutex<Vec<T>>);

impl<T> Default for ScratchPool<T> {
    fn default() -> Self {
        Self(Mutex::new(Vec::new()))
    }
}

/// A clone starts empty: scratch is per value, never shared between clones.
impl<T> Clone for ScratchPool<T> {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl<T> ScratchPool<T> {
    pub fn take(&self, make: impl FnOnce() -> T) -> T {
        let popped = match self.0.lock() {
            Ok(mut pool) => pool.pop(),
            // A panic elsewhere while holding the lock leaves only buffers behind: safe to reuse.
            Err(poisoned) => poisoned.into_inner().pop(),
        };
        popped.unwrap_or_else(make)
    }

    pub fn give(&self, v: T) {
        match self.0.lock() {
            Ok(mut pool) => pool.push(v),
            Err(poisoned) => poisoned.into_inner().push(v),
        }
    }
}

/// The shapes of a `predict_eps` call and its timestep against the training schedule; returns
/// the row count.
pub(crate) fn check_call(
    d: &(impl Denoiser + ?Sized),
    level: NoiseLevel,
    x: &[f32],
    cond: &[f32],
    eps: &[f32],
) -> Result<usize, DenoiseError> {
    let rows = check_shapes(d, x, cond, eps)?;
    let train_steps = d.train_schedule().train_steps();
    if level.timestep >= train_steps {
        return Err(DenoiseError::Timestep {
            timestep: level.timestep,
            train_steps,
        });
    }
    Ok(rows)
}
