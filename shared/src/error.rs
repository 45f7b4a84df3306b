//! Typed errors of the engine. Every variant names the offending field and, where there is one,
//! the limit it broke, so that a caller (or a service client far away) can act on it.

use thiserror::Error;

/// A configuration or request that the engine refuses. Nothing is silently clamped.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// A count that must be at least 1 was 0.
    #[error("`{field}` must be at least 1, got 0")]
    Zero { field: &'static str },
    /// A value outside its documented range.
    #[error("`{field}` = {value} is outside the allowed range [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// Two things that must agree in size do not.
    #[error("`{field}` has length/width {got}, expected {expected}")]
    DimensionMismatch {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    /// NaN or ±∞ where a finite number is required.
    #[error("`{field}` holds a non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    /// The buffers a request needs exceed the configured memory limit.
    #[error(
        "request needs {needed} bytes of sample buffers, over the limit `max_buffer_bytes` = {limit}"
    )]
    MemoryLimit { needed: u64, limit: u64 },
    /// A combination of settings that has no meaning (e.g. `n_k` > 1 with no model-based variable).
    #[error("`{field}`: {reason}")]
    Unsupported { field: &'static str, reason: String },
}

/// Failure of a [`crate::Denoiser`] call.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DenoiseError {
    #[error("denoiser input `{field}` has {got} values, expected {expected}")]
    Shape {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("timestep {timestep} is outside the model's training schedule of {train_steps} steps")]
    Timestep { timestep: usize, train_steps: usize },
    #[error("denoiser failed: {0}")]
    Other(String),
}

/// Failure of a [`crate::Potential`] evaluation (not infeasibility: that is a log-weight of −∞).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PotentialError {
    #[error("potential input `{field}` has {got} values, expected {expected}")]
    Shape {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("potential returned NaN for pair {pair}")]
    NaN { pair: usize },
    #[error("scenario context could not be decoded: {0}")]
    Context(String),
    #[error("potential failed: {0}")]
    Other(String),
}

/// Failure of a JM2D (or baseline) sampling run.
#[derive(Debug, Error)]
pub enum SampleError {
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Denoise(#[from] DenoiseError),
    #[error(transparent)]
    Potential(#[from] PotentialError),
    /// A backend (e.g. the IPC service) could not produce the step's candidates.
    #[error("step backend failed: {0}")]
    Backend(Box<dyn std::error::Error + Send + Sync>),
}

/// Checks that every value of `values` is finite, naming `field` otherwise.
pub fn check_finite(field: &'static str, values: &[f32]) -> Result<(), ConfigError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ConfigError::NonFinite { field, index }),
        None => Ok(()),
    }
}

/// Checks `value` ∈ [min, max] (and finite), naming `field` otherwise.
pub fn check_range(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    }
}

/// Checks `value` ≥ 1, naming `field` otherwise.
pub fn check_nonzero(field: &'static str, value: usize) -> Result<(), ConfigError> {
    if value == 0 {
        Err(ConfigError::Zero { field })
    } else {
        Ok(())
    }
}
