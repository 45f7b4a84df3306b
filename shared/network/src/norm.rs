//! Min-max normalisation to [−1, 1] per dimension (Diffusion Policy's `LinearNormalizer` in
//! `limits` mode): the sampler works in normalised units, the model file stores the statistics.

use serde::{Deserialize, Serialize};

use crate::error::NormError;

/// Ranges narrower than this map with unit scale instead of blowing up (Diffusion Policy's
/// `range_eps = 1e-4`): value `min` maps to −1 and differences are kept.
pub const RANGE_EPS: f32 = 1e-4;

/// Per-dimension limits of one field (x or cond), raw units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MinMax {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl MinMax {
    /// Limits that make normalisation the identity map (min = −1, max = 1).
    pub fn identity(dim: usize) -> Self {
        Self {
            min: vec![-1.0; dim],
            max: vec![1.0; dim],
        }
    }

    /// Per-dimension min and max of `rows` (n × dim, row-major). `n = 0` gives the identity.
    pub fn fit(field: &'static str, rows: &[f32], dim: usize) -> Result<Self, NormError> {
        if dim == 0 {
            return Ok(Self::identity(0));
        }
        if !rows.len().is_multiple_of(dim) {
            return Err(NormError::Rows {
                field,
                width: dim,
                got: rows.len(),
            });
        }
        if rows.is_empty() {
            return Ok(Self::identity(dim));
        }
        let mut min = vec![f32::INFINITY; dim];
        let mut max = vec![f32::NEG_INFINITY; dim];
        for (i, v) in rows.iter().enumerate() {
            if !v.is_finite() {
                return Err(NormError::NonFinite { field, index: i });
            }
            let d = i % dim;
            min[d] = min[d].min(*v);
            max[d] = max[d].max(*v);
        }
        Ok(Self { min, max })
    }

    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// Checks lengths (= `dim`), finiteness and min ≤ max.
    pub fn validate(&self, field: &'static str, dim: usize) -> Result<(), NormError> {
        for (name, v) in [("min", &self.min), ("max", &self.max)] {
            if v.len() != dim {
                return Err(NormError::Length {
                    field: if name == "min" {
                        field
                    } else {
                        max_name(field)
                    },
                    expected: dim,
                    got: v.len(),
                });
            }
        }
        for (i, (lo, hi)) in self.min.iter().zip(&self.max).enumerate() {
            if !lo.is_finite() || !hi.is_finite() {
                return Err(NormError::NonFinite { field, index: i });
            }
            if lo > hi {
                return Err(NormError::Inverted {
                    field,
                    index: i,
                    min: *lo,
                    max: *hi,
                });
            }
        }
        Ok(())
    }

    /// (scale, offset) of dimension `d`: normalised = scale·raw + offset.
    fn affine(&self, d: usize) -> (f32, f32) {
        let range = self.max[d] - self.min[d];
        let scale = if range < RANGE_EPS { 1.0 } else { 2.0 / range };
        (scale, -1.0 - scale * self.min[d])
    }

    /// Raw → normalised, in place, for rows of width `dim()`.
    pub fn normalize(&self, rows: &mut [f32]) {
        let dim = self.dim();
        if dim == 0 {
            return;
        }
        for row in rows.chunks_exact_mut(dim) {
            for (d, v) in row.iter_mut().enumerate() {
                let (s, o) = self.affine(d);
                *v = s * *v + o;
            }
        }
    }

    /// Normalised → raw, in place, for rows of width `dim()`.
    pub fn denormalize(&self, rows: &mut [f32]) {
        let dim = self.dim();
        if dim == 0 {
            return;
        }
        for row in rows.chunks_exact_mut(dim) {
            for (d, v) in row.iter_mut().enumerate() {
                let (s, o) = self.affine(d);
                *v = (*v - o) / s;
            }
        }
    }
}

fn max_name(field: &'static str) -> &'static str {
    match field {
        "x_min" => "x_max",
        "cond_min" => "cond_max",
        other => other,
    }
}

/// The statistics of both fields, as stored in the model metadata key `normalization`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub x: MinMax,
    pub cond: MinMax,
}

impl Normalization {
    pub fn identity(x_dim: usize, cond_dim: usize) -> Self {
        Self {
            x: MinMax::identity(x_dim),
            cond: MinMax::identity(cond_dim),
        }
    }

    pub fn validate(&self, x_dim: usize, cond_dim: usize) -> Result<(), NormError> {
        self.x.validate("x_min", x_dim)?;
        self.cond.validate("cond_min", cond_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_maps_limits_to_unit_interval_and_back() {
        let rows = [0.0, 10.0, 2.0, 10.0, 1.0, 10.0];
        let mm = MinMax::fit("x", &rows, 2).expect("finite rows");
        let mut n = rows;
        mm.normalize(&mut n);
        assert_eq!(n, [-1.0, -1.0, 1.0, -1.0, 0.0, -1.0]);
        mm.denormalize(&mut n);
        for (a, b) in n.iter().zip(&rows) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn inverted_and_short_limits_are_named() {
        let mm = MinMax {
            min: vec![1.0],
            max: vec![0.0],
        };
        assert!(matches!(
            mm.validate("x_min", 1),
            Err(NormError::Inverted { index: 0, .. })
        ));
        assert!(matches!(
            mm.validate("x_min", 2),
            Err(NormError::Length {
                field: "x_min",
                expected: 2,
                got: 1
            })
        ));
    }
}
