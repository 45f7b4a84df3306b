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
    /// Multiply-add FLOPs of one row's ε-prediction, if known (networks know theirs). The
    /// backends size their row blocks with it ([`crate::backend::min_split_rows`]): a network
    /// costing 4× more per row pays off on a second core at a quarter of the rows. `None` for
    /// stand-ins whose cost is not FLOP-bound (closed forms, KDEs).
    fn flops_per_row(&self) -> Option<f64> {
        None
    }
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
            fn flops_per_row(&self) -> Option<f64> {
                (**self).flops_per_row()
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

/// What a [`Metered`] denoiser has seen since it was made or [`Metered::reset`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeterReading {
    /// `predict_eps` calls (batched forwards).
    pub calls: u64,
    /// Rows over all calls.
    pub rows: u64,
    /// Wall time inside the calls, summed over threads (s).
    pub seconds: f64,
}

/// A denoiser wrapper that counts calls and rows and sums the wall time spent inside
/// `predict_eps` (benchmarks: rows per plan, batch per forward, the network's share of a plan).
#[derive(Debug)]
pub struct Metered<'a, D: ?Sized> {
    inner: &'a D,
    calls: std::sync::atomic::AtomicU64,
    rows: std::sync::atomic::AtomicU64,
    nanos: std::sync::atomic::AtomicU64,
}

impl<'a, D: Denoiser + ?Sized> Metered<'a, D> {
    pub fn new(inner: &'a D) -> Self {
        Self {
            inner,
            calls: Default::default(),
            rows: Default::default(),
            nanos: Default::default(),
        }
    }

    pub fn reading(&self) -> MeterReading {
        use std::sync::atomic::Ordering::Relaxed;
        MeterReading {
            calls: self.calls.load(Relaxed),
            rows: self.rows.load(Relaxed),
            seconds: self.nanos.load(Relaxed) as f64 * 1e-9,
        }
    }

    pub fn reset(&self) {
        use std::sync::atomic::Ordering::Relaxed;
        self.calls.store(0, Relaxed);
        self.rows.store(0, Relaxed);
        self.nanos.store(0, Relaxed);
    }
}

impl<D: Denoiser + ?Sized> Denoiser for Metered<'_, D> {
    fn x_dim(&self) -> usize {
        self.inner.x_dim()
    }
    fn cond_dim(&self) -> usize {
        self.inner.cond_dim()
    }
    fn train_schedule(&self) -> &NoiseSchedule {
        self.inner.train_schedule()
    }
    fn flops_per_row(&self) -> Option<f64> {
        self.inner.flops_per_row()
    }
    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        use std::sync::atomic::Ordering::Relaxed;
        let t0 = std::time::Instant::now();
        let r = self.inner.predict_eps(level, x, cond, eps);
        self.calls.fetch_add(1, Relaxed);
        self.rows
            .fetch_add((x.len() / self.inner.x_dim().max(1)) as u64, Relaxed);
        self.nanos
            .fetch_add(t0.elapsed().as_nanos() as u64, Relaxed);
        r
    }
}

#[cfg(test)]
mod metered_tests {
    use super::*;
    use crate::gmm::{Component, Gmm, GmmDenoiser};

    #[test]
    fn metered_counts_calls_and_rows_and_passes_the_output_through() {
        let gmm = Gmm::new(vec![Component {
            weight: 1.0,
            mean: vec![0.2, -0.1],
            std: 0.5,
        }])
        .expect("valid");
        let den = GmmDenoiser::new(gmm, NoiseSchedule::cosine(10).expect("valid"));
        let m = Metered::new(&den);
        let level = NoiseLevel {
            timestep: 5,
            alpha_bar: 0.5,
        };
        let x = [0.1f32, 0.3, -0.2, 0.4, 0.0, 1.0];
        let (mut a, mut b) = ([0.0f32; 6], [0.0f32; 6]);
        den.predict_eps(level, &x, &[], &mut a).expect("ok");
        m.predict_eps(level, &x, &[], &mut b).expect("ok");
        m.predict_eps(level, &x[..2], &[], &mut b[..2]).expect("ok");
        assert_eq!(a[2..], b[2..]);
        let r = m.reading();
        assert_eq!((r.calls, r.rows), (2, 4));
        m.reset();
        assert_eq!(m.reading().rows, 0);
    }
}
