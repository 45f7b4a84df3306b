//! The model-based seam: the interaction potential V(x, k) and the prior p0(k).

use crate::error::PotentialError;
use crate::rows::{rows, rows_mut};

/// log-weights of (x̂0, k̂0) pairs: ℓ(x, k) = log V(x, k) + log p0(k), with −∞ for infeasible pairs
/// (V = 0 or k outside the support of p0).
///
/// A potential is bound to its scenario context (observation, obstacles, padding); an evaluator
/// process builds one per request from the request's opaque context bytes.
pub trait Potential: Send + Sync {
    /// Width of a plan row x (0 for model-based diffusion alone).
    fn x_dim(&self) -> usize;
    /// Width of a model-based row k (0 for conditional generation, Cor. 1).
    fn k_dim(&self) -> usize;
    /// For `xs` (nx × x_dim) and `ks` (nk × k_dim), writes `out[j·nk + l]` = ℓ(x_j, k_l)
    /// (nx × nk, row-major). The counts are explicit because a width may be 0. Must not write NaN.
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError>;
}

/// Checks the shapes of a [`Potential::log_weights`] call; returns (nx, nk).
pub fn check_pair_shapes(
    p: &(impl Potential + ?Sized),
    xs: &[f32],
    ks: &[f32],
    out: &[f64],
    nx: usize,
    nk: usize,
) -> Result<(), PotentialError> {
    let expect = |field, expected: usize, got: usize| {
        if expected == got {
            Ok(())
        } else {
            Err(PotentialError::Shape {
                field,
                expected,
                got,
            })
        }
    };
    expect("xs", nx * p.x_dim(), xs.len())?;
    expect("ks", nk * p.k_dim(), ks.len())?;
    expect("out", nx * nk, out.len())
}

/// Fills `out[j·nk + l]` = `f(x_j, k_l)` for the row views x_j of `xs` (nx × x_dim) and k_l of `ks`
/// (nk × k_dim), after checking the shapes against `p`: a potential written with it reads as its
/// formula. `f` returns ℓ = log V + log p0(k), −∞ for an infeasible pair, never NaN.
pub fn pairwise<P: Potential + ?Sized>(
    p: &P,
    xs: &[f32],
    nx: usize,
    ks: &[f32],
    nk: usize,
    out: &mut [f64],
    f: impl Fn(&[f32], &[f32]) -> f64,
) -> Result<(), PotentialError> {
    check_pair_shapes(p, xs, ks, out, nx, nk)?;
    let (xd, kd) = (p.x_dim(), p.k_dim());
    for (x, out_row) in rows(xs, xd, nx).zip(rows_mut(out, nk, nx)) {
        for (k, o) in rows(ks, kd, nk).zip(out_row.iter_mut()) {
            *o = f(x, k);
        }
    }
    Ok(())
}

/// A potential with the plan fixed: k ↦ ℓ(x*, k). Used for k | x (sequential, Gibbs, repair).
#[derive(Debug)]
pub struct FixedX<'a, P: ?Sized> {
    pub inner: &'a P,
    pub x: Vec<f32>,
}

impl<P: Potential + ?Sized> Potential for FixedX<'_, P> {
    fn x_dim(&self) -> usize {
        0
    }
    fn k_dim(&self) -> usize {
        self.inner.k_dim()
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        if nx == 0 {
            return Ok(());
        }
        // x has width 0 here: every row of the block is the same fixed plan.
        self.inner.log_weights(&self.x, 1, ks, nk, &mut out[..nk])?;
        let (first, rest) = out.split_at_mut(nk);
        for chunk in rest.chunks_mut(nk) {
            chunk.copy_from_slice(first);
        }
        Ok(())
    }
}

/// A potential with the model-based variable fixed: x ↦ ℓ(x, k*). Used for x | k (Gibbs).
#[derive(Debug)]
pub struct FixedK<'a, P: ?Sized> {
    pub inner: &'a P,
    pub k: Vec<f32>,
}

impl<P: Potential + ?Sized> Potential for FixedK<'_, P> {
    fn x_dim(&self) -> usize {
        self.inner.x_dim()
    }
    fn k_dim(&self) -> usize {
        0
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        let mut one = vec![0.0; nx];
        self.inner.log_weights(xs, nx, &self.k, 1, &mut one)?;
        for (row, v) in out.chunks_mut(nk).zip(&one) {
            row.iter_mut().for_each(|o| *o = *v);
        }
        Ok(())
    }
}

/// V ≡ 1 and a flat prior: plain (unconstrained) sampling through the JM2D machinery.
#[derive(Debug, Clone, Copy)]
pub struct Uninformative {
    pub x_dim: usize,
    pub k_dim: usize,
}

impl Potential for Uninformative {
    fn x_dim(&self) -> usize {
        self.x_dim
    }
    fn k_dim(&self) -> usize {
        self.k_dim
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        pairwise(self, xs, nx, ks, nk, out, |_, _| 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ℓ(x, k) = x₀·k₀ + x₁ − k₁ on 2-D x and k, written with `pairwise`.
    struct Bilinear;

    impl Potential for Bilinear {
        fn x_dim(&self) -> usize {
            2
        }
        fn k_dim(&self) -> usize {
            2
        }
        fn log_weights(
            &self,
            xs: &[f32],
            nx: usize,
            ks: &[f32],
            nk: usize,
            out: &mut [f64],
        ) -> Result<(), PotentialError> {
            pairwise(self, xs, nx, ks, nk, out, |x, k| {
                (x[0] * k[0] + x[1] - k[1]) as f64
            })
        }
    }

    #[test]
    fn pairwise_is_row_major_over_pairs_and_checks_shapes() {
        let xs = [1.0f32, 2.0, 3.0, 4.0];
        let ks = [10.0f32, 1.0, 20.0, 2.0, 30.0, 3.0];
        let mut out = [0.0; 6];
        Bilinear
            .log_weights(&xs, 2, &ks, 3, &mut out)
            .expect("shapes");
        assert_eq!(out, [11.0, 20.0, 29.0, 33.0, 62.0, 91.0]);
        let e = Bilinear.log_weights(&xs, 2, &ks[..4], 3, &mut out);
        assert_eq!(
            e,
            Err(PotentialError::Shape {
                field: "ks",
                expected: 6,
                got: 4
            })
        );
        // Zero-width k (conditional generation): every pair of a row gets the row's value.
        let u = Uninformative { x_dim: 2, k_dim: 0 };
        let mut out = [1.0; 2];
        u.log_weights(&xs, 2, &[], 1, &mut out).expect("shapes");
        assert_eq!(out, [0.0, 0.0]);
    }
}
