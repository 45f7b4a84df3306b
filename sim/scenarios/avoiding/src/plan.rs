//! The Diffuser-style plan (Janner et al. 2022): H = 8 pairs (s_t, a_t), s = [desired xy,
//! current xy], a = Δ desired, flattened time-major into x ∈ R^48:
//! x[6t .. 6t+4] = s_t, x[6t+4 .. 6t+6] = a_t. The planner is conditioned on the current state by
//! inpainting x[0..4] = s_0 ([`Inpainting`]).
//!
//! The denoiser works in min-max normalised units ([`PlanCodec`], the same affine map as
//! `jm2d_network::MinMax`: n = 2(v − min)/(max − min) − 1, unit scale for ranges < 1e-4).

use jm2d_shared::denoiser::check_shapes;
use jm2d_shared::error::DenoiseError;
use jm2d_shared::{Denoiser, NoiseLevel, NoiseSchedule};

use crate::env::{Action, State};
use crate::expert::Demo;

/// Plan horizon.
pub const H: usize = 8;
/// Values per (s, a) pair.
pub const PAIR: usize = 6;
/// Plan width, H·(4 + 2).
pub const X_DIM: usize = H * PAIR;
/// The inpainted coordinates (s_0).
pub const COND_COORDS: [usize; 4] = [0, 1, 2, 3];

/// Index of state component `c` (0..4) of pair `t`.
pub fn s_idx(t: usize, c: usize) -> usize {
    t * PAIR + c
}
/// Index of action component `c` (0..2) of pair `t`.
pub fn a_idx(t: usize, c: usize) -> usize {
    t * PAIR + 4 + c
}

/// Current xy of pair `t` of a raw plan row.
pub fn current_xy(x: &[f64], t: usize) -> [f64; 2] {
    [x[s_idx(t, 2)], x[s_idx(t, 3)]]
}

/// The H-windows of a demonstration as raw plan rows (windows × 48, f32), appended to `out`.
pub fn windows(demo: &Demo, out: &mut Vec<f32>) -> usize {
    let n = demo.actions.len();
    if n < H {
        return 0;
    }
    for start in 0..=n - H {
        for t in start..start + H {
            out.extend(demo.states[t].iter().map(|v| *v as f32));
            out.extend(demo.actions[t].iter().map(|v| *v as f32));
        }
    }
    n - H + 1
}

/// Min-max normalisation of plan rows (per dimension; see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanCodec {
    scale: Vec<f64>,
    offset: Vec<f64>,
}

impl PlanCodec {
    /// From per-dimension limits (raw units).
    pub fn from_min_max(min: &[f32], max: &[f32]) -> Self {
        let (scale, offset) = min
            .iter()
            .zip(max)
            .map(|(lo, hi)| {
                let range = hi - lo;
                let s = if range < 1e-4 {
                    1.0
                } else {
                    2.0 / range as f64
                };
                (s, -1.0 - s * *lo as f64)
            })
            .unzip();
        Self { scale, offset }
    }

    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// normalised = scale·raw + offset, per dimension.
    pub fn scale(&self, d: usize) -> f64 {
        self.scale[d]
    }

    pub fn normalize(&self, raw: &[f64], out: &mut [f32]) {
        for (d, (o, v)) in out.iter_mut().zip(raw).enumerate() {
            *o = (self.scale[d] * v + self.offset[d]) as f32;
        }
    }

    pub fn denormalize(&self, x: &[f32], out: &mut [f64]) {
        for (d, (o, v)) in out.iter_mut().zip(x).enumerate() {
            *o = (*v as f64 - self.offset[d]) / self.scale[d];
        }
    }

    /// The normalised condition row (s_0 at the inpainted coordinates) of a raw state.
    pub fn cond(&self, s: &State) -> Vec<f32> {
        COND_COORDS
            .iter()
            .zip(s)
            .map(|(d, v)| (self.scale[*d] * v + self.offset[*d]) as f32)
            .collect()
    }
}

/// The actions a_0..a_{H−1} of a raw plan row.
pub fn actions(x: &[f64]) -> Vec<Action> {
    (0..H).map(|t| [x[a_idx(t, 0)], x[a_idx(t, 1)]]).collect()
}

/// Conditions a denoiser by inpainting (Diffuser's `apply_conditioning`): the condition row holds
/// the known (normalised) values of `coords`; they replace those coordinates of the noisy input
/// before the inner network is called, and for them the returned ε is
/// ε = (x − √ᾱ·s)/√(1 − ᾱ), so that the Tweedie estimate there is exactly s (and every reverse
/// step keeps them consistent). The inner denoiser must have been trained the same way (the
/// trainer's `inpaint` option) and have cond_dim 0.
#[derive(Debug, Clone)]
pub struct Inpainting<D> {
    inner: D,
    coords: Vec<usize>,
    /// The inner network's global condition, computed from the inpainted state (see
    /// [`LagCond`]); `None` for an inner network without a condition.
    lag: Option<LagCond>,
}

/// The lag of a raw state, desired − current (m, x then y): the plant's velocity, since the
/// current position follows the desired one through a first-order lag.
pub fn lag_of(s: &[f64]) -> [f64; 2] {
    [s[0] - s[2], s[1] - s[3]]
}

/// The lag desired − current of s_0 as an explicit condition of the planner network (cond_dim
/// 2, in the network's own min-max units). Why: inpainted, the lag is the difference of two
/// input coordinates 0.01 m apart (~0.04 normalised units), and a network fed only s_0 learns
/// to follow it less sharply than its data does (measured with `avoiding plan`: from the
/// crossing between the first two rows the trained nets head against their momentum 4–8 times
/// in 24 where the KDE of their data does 1–3), so between rows its closed loop loses its
/// heading and drifts straight, into the second row's centre gap. Given as its own condition,
/// normalised to [−1, 1], the lag is a first-class input.
#[derive(Debug, Clone, PartialEq)]
pub struct LagCond {
    /// The plan's codec (for the raw state of a normalised s_0).
    plan: PlanCodec,
    /// Raw lag (m) → the network's condition units.
    cond: PlanCodec,
}

impl LagCond {
    /// From the plan's codec and the network's condition limits (raw m, 2 values each).
    pub fn new(plan: PlanCodec, cond_min: &[f32], cond_max: &[f32]) -> Result<Self, DenoiseError> {
        for (field, v) in [("cond_min", cond_min), ("cond_max", cond_max)] {
            if v.len() != 2 {
                return Err(DenoiseError::Shape {
                    field,
                    expected: 2,
                    got: v.len(),
                });
            }
        }
        if plan.dim() < COND_COORDS.len() {
            return Err(DenoiseError::Shape {
                field: "plan codec",
                expected: X_DIM,
                got: plan.dim(),
            });
        }
        Ok(Self {
            plan,
            cond: PlanCodec::from_min_max(cond_min, cond_max),
        })
    }

    /// The condition row (2) of a normalised s_0 row (4).
    fn of_normalised_state(&self, s: &[f32], out: &mut [f32]) {
        // s_0 is the plan's first four coordinates (COND_COORDS = 0..4), so the plan codec's
        // leading dimensions denormalise it.
        let mut raw = [0.0f64; 4];
        self.plan.denormalize(s, &mut raw);
        self.cond.normalize(&lag_of(&raw), out);
    }
}

impl<D: Denoiser> Inpainting<D> {
    /// Errors when a coordinate is outside the inner x or the inner model takes a condition.
    pub fn new(inner: D, coords: Vec<usize>) -> Result<Self, DenoiseError> {
        if inner.cond_dim() != 0 {
            return Err(DenoiseError::Shape {
                field: "inner.cond_dim",
                expected: 0,
                got: inner.cond_dim(),
            });
        }
        if let Some(c) = coords.iter().find(|c| **c >= inner.x_dim()) {
            return Err(DenoiseError::Shape {
                field: "coords",
                expected: inner.x_dim(),
                got: *c,
            });
        }
        Ok(Self {
            inner,
            coords,
            lag: None,
        })
    }

    /// s_0 inpainted at [`COND_COORDS`] and its lag given to the inner network as its
    /// condition (inner cond_dim 2, trained on [`lag_of`] of each window's s_0).
    pub fn with_lag(inner: D, lag: LagCond) -> Result<Self, DenoiseError> {
        if inner.cond_dim() != 2 {
            return Err(DenoiseError::Shape {
                field: "inner.cond_dim",
                expected: 2,
                got: inner.cond_dim(),
            });
        }
        if inner.x_dim() != X_DIM {
            return Err(DenoiseError::Shape {
                field: "inner.x_dim",
                expected: X_DIM,
                got: inner.x_dim(),
            });
        }
        Ok(Self {
            inner,
            coords: COND_COORDS.to_vec(),
            lag: Some(lag),
        })
    }

    pub fn inner(&self) -> &D {
        &self.inner
    }
}

impl<D: Denoiser> Denoiser for Inpainting<D> {
    fn x_dim(&self) -> usize {
        self.inner.x_dim()
    }
    fn cond_dim(&self) -> usize {
        self.coords.len()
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
        let rows = check_shapes(self, x, cond, eps)?;
        let (xd, cd) = (self.x_dim(), self.coords.len());
        let mut xin = x.to_vec();
        for r in 0..rows {
            for (j, c) in self.coords.iter().enumerate() {
                xin[r * xd + c] = cond[r * cd + j];
            }
        }
        let inner_cond: Vec<f32> = match &self.lag {
            None => Vec::new(),
            Some(lag) => {
                let mut out = vec![0.0f32; rows * 2];
                for (s, o) in cond.chunks_exact(cd).zip(out.chunks_exact_mut(2)) {
                    lag.of_normalised_state(s, o);
                }
                out
            }
        };
        self.inner.predict_eps(level, &xin, &inner_cond, eps)?;
        let sa = level.alpha_bar.sqrt();
        let sb = (1.0 - level.alpha_bar).max(f64::MIN_POSITIVE).sqrt();
        for r in 0..rows {
            for (j, c) in self.coords.iter().enumerate() {
                let i = r * xd + c;
                eps[i] = ((x[i] as f64 - sa * cond[r * cd + j] as f64) / sb) as f32;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
    use jm2d_shared::reverse::tweedie;

    #[test]
    fn codec_roundtrip_and_limits_map_to_unit_interval() {
        let c = PlanCodec::from_min_max(&[0.0, -2.0, 5.0], &[1.0, 2.0, 5.0]);
        let raw = [0.25, 2.0, 5.5];
        let mut n = [0.0f32; 3];
        c.normalize(&raw, &mut n);
        assert!((n[0] + 0.5).abs() < 1e-6 && (n[1] - 1.0).abs() < 1e-6);
        assert!(
            (n[2] - (-0.5)).abs() < 1e-6,
            "degenerate range keeps unit scale"
        );
        let mut back = [0.0; 3];
        c.denormalize(&n, &mut back);
        for (a, b) in raw.iter().zip(&back) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn inpainting_makes_tweedie_exact_on_known_coordinates() {
        let gmm = Gmm::new(vec![Component {
            weight: 1.0,
            mean: vec![0.3, -0.2, 0.1],
            std: 0.2,
        }])
        .expect("valid");
        let den = Inpainting::new(
            GmmDenoiser::new(gmm, NoiseSchedule::cosine(100).expect("valid")),
            vec![0, 2],
        )
        .expect("valid");
        let level = NoiseLevel {
            timestep: 50,
            alpha_bar: 0.4,
        };
        let x = [1.3f32, -0.4, 0.8, -0.1, 0.2, 0.5];
        let cond = [0.7f32, -0.6, 0.2, 0.9];
        let mut eps = [0.0f32; 6];
        den.predict_eps(level, &x, &cond, &mut eps).expect("ok");
        let mut x0 = [0.0f32; 6];
        tweedie(&x, &eps, level.alpha_bar, None, &mut x0);
        assert!((x0[0] - 0.7).abs() < 1e-5 && (x0[2] + 0.6).abs() < 1e-5);
        assert!((x0[3] - 0.2).abs() < 1e-5 && (x0[5] - 0.9).abs() < 1e-5);
        // The free coordinate is the inner denoiser's, row-independent.
        let mut e1 = [0.0f32; 3];
        den.predict_eps(level, &x[..3], &cond[..2], &mut e1)
            .expect("ok");
        assert_eq!(e1[1], eps[1]);
    }

    /// Echoes its condition into ε coordinates 10 and 11 (everything else 0).
    struct CondEcho(NoiseSchedule);
    impl Denoiser for CondEcho {
        fn x_dim(&self) -> usize {
            X_DIM
        }
        fn cond_dim(&self) -> usize {
            2
        }
        fn train_schedule(&self) -> &NoiseSchedule {
            &self.0
        }
        fn predict_eps(
            &self,
            _: NoiseLevel,
            _: &[f32],
            cond: &[f32],
            eps: &mut [f32],
        ) -> Result<(), DenoiseError> {
            eps.iter_mut().for_each(|e| *e = 0.0);
            for (r, c) in cond.chunks_exact(2).enumerate() {
                eps[r * X_DIM + 10] = c[0];
                eps[r * X_DIM + 11] = c[1];
            }
            Ok(())
        }
    }

    #[test]
    fn the_lag_condition_is_desired_minus_current_in_the_networks_units() {
        let (lo, hi) = (vec![0.2f32; X_DIM], vec![0.8f32; X_DIM]);
        let codec = PlanCodec::from_min_max(&lo, &hi);
        let lag = LagCond::new(codec.clone(), &[-0.01, -0.02], &[0.01, 0.02]).expect("lag");
        let den = Inpainting::with_lag(CondEcho(NoiseSchedule::cosine(20).expect("valid")), lag)
            .expect("valid");
        assert_eq!(den.cond_dim(), 4, "the caller still gives s_0");
        // Two states: moving right and up (lag +0.005, +0.01), and left (−0.01, 0).
        let states = [[0.50, 0.10, 0.495, 0.09], [0.40, 0.30, 0.41, 0.30]];
        let cond: Vec<f32> = states.iter().flat_map(|s| codec.cond(s)).collect();
        let x = vec![0.0f32; 2 * X_DIM];
        let mut eps = vec![0.0f32; 2 * X_DIM];
        let level = NoiseLevel {
            timestep: 3,
            alpha_bar: 0.5,
        };
        den.predict_eps(level, &x, &cond, &mut eps).expect("ok");
        // Raw lag ↦ 2 (v − min)/(max − min) − 1 over the condition limits.
        for (r, want) in [[0.5f32, 0.5], [-1.0, 0.0]].iter().enumerate() {
            for k in 0..2 {
                let got = eps[r * X_DIM + 10 + k];
                assert!(
                    (got - want[k]).abs() < 1e-4,
                    "row {r} lag {k}: {got} vs {}",
                    want[k]
                );
            }
        }
        // An inner network without a condition is refused, and so is a wrong limit width.
        let gmm = Gmm::new(vec![Component {
            weight: 1.0,
            mean: vec![0.0; X_DIM],
            std: 0.2,
        }])
        .expect("valid");
        let plain = GmmDenoiser::new(gmm, NoiseSchedule::cosine(20).expect("valid"));
        let lag = LagCond::new(codec.clone(), &[-0.01, -0.02], &[0.01, 0.02]).expect("lag");
        assert!(matches!(
            Inpainting::with_lag(plain, lag),
            Err(DenoiseError::Shape {
                field: "inner.cond_dim",
                ..
            })
        ));
        assert!(matches!(
            LagCond::new(codec, &[-0.01], &[0.01, 0.02]),
            Err(DenoiseError::Shape {
                field: "cond_min",
                ..
            })
        ));
    }
}
