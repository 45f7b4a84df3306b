//! The trainer's input: rows of x and condition in raw units.

use crate::train::config::TrainError;

/// n rows of x (n × x_dim) and of the condition (n × cond_dim), row-major, raw units.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    x: Vec<f32>,
    x_dim: usize,
    cond: Vec<f32>,
    cond_dim: usize,
}

impl Dataset {
    /// Checks that `x` and `cond` hold the same number n ≥ 2 of whole rows of finite values.
    pub fn new(
        x: Vec<f32>,
        x_dim: usize,
        cond: Vec<f32>,
        cond_dim: usize,
    ) -> Result<Self, TrainError> {
        let err = |field, reason: String| Err(TrainError::Dataset { field, reason });
        if x_dim == 0 {
            return err("x_dim", "must be at least 1".into());
        }
        if !x.len().is_multiple_of(x_dim) {
            return err(
                "x",
                format!("has {} values, not whole rows of {x_dim}", x.len()),
            );
        }
        let n = x.len() / x_dim;
        if n < 2 {
            return err("x", format!("has {n} rows, need at least 2"));
        }
        if cond.len() != n * cond_dim {
            return err(
                "cond",
                format!(
                    "has {} values, expected {n} rows × {cond_dim} = {}",
                    cond.len(),
                    n * cond_dim
                ),
            );
        }
        for (field, v) in [("x", &x), ("cond", &cond)] {
            if let Some(i) = v.iter().position(|v| !v.is_finite()) {
                return err(field, format!("holds a non-finite value at index {i}"));
            }
        }
        Ok(Self {
            x,
            x_dim,
            cond,
            cond_dim,
        })
    }

    pub fn len(&self) -> usize {
        self.x.len() / self.x_dim
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    pub fn x_dim(&self) -> usize {
        self.x_dim
    }

    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// All x rows (n × x_dim).
    pub fn x(&self) -> &[f32] {
        &self.x
    }

    /// All condition rows (n × cond_dim).
    pub fn cond(&self) -> &[f32] {
        &self.cond
    }
}
