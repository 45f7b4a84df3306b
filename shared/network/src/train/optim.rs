//! AdamW (decoupled weight decay, PyTorch semantics), the EMA of the weights, and the
//! warm-up + cosine learning-rate schedule.

use crate::simd::{AdamCoeffs, adamw_ema};
use crate::train::config::TrainConfig;
use crate::train::nets::ParamSlices;

/// Learning rate at step `s` (0-based): linear warm-up to `lr` over `warmup_steps`, then cosine
/// decay to `min_lr` at the last step.
pub fn learning_rate(c: &TrainConfig, s: usize) -> f64 {
    if s < c.warmup_steps {
        return c.lr * (s + 1) as f64 / c.warmup_steps as f64;
    }
    let span = c.steps.saturating_sub(c.warmup_steps).max(1) as f64;
    let p = ((s - c.warmup_steps) as f64 / span).min(1.0);
    c.min_lr + 0.5 * (c.lr - c.min_lr) * (1.0 + (std::f64::consts::PI * p).cos())
}

/// AdamW state: first and second moments per parameter.
#[derive(Debug)]
pub struct AdamW<P: ParamSlices> {
    pub(crate) m: P,
    pub(crate) v: P,
    pub(crate) t: i32,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl<P: ParamSlices> AdamW<P> {
    pub fn new(like: &P, c: &TrainConfig) -> Self {
        Self {
            m: like.zeros_like(),
            v: like.zeros_like(),
            t: 0,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.adam_eps,
            weight_decay: c.weight_decay,
        }
    }

    /// One update of `params` with gradient `grads` at learning rate `lr`:
    /// p ← p·(1 − lr·λ) − lr·m̂/(√v̂ + ε) (λ on weight matrices and kernels only), then the EMA
    /// update ema ← d·ema + (1 − d)·p with d = min(`ema_cap`, (1 + s)/(10 + s)) at step `s`,
    /// fused in one vectorised pass.
    pub fn step(
        &mut self,
        params: &mut P,
        grads: &P,
        ema: &mut P,
        lr: f64,
        ema_cap: f64,
        s: usize,
    ) {
        self.t += 1;
        let base = AdamCoeffs {
            beta1: self.beta1 as f32,
            beta2: self.beta2 as f32,
            c1: 1.0 / (1.0 - self.beta1.powi(self.t)) as f32,
            c2: 1.0 / (1.0 - self.beta2.powi(self.t)) as f32,
            lr: lr as f32,
            eps: self.eps as f32,
            decay: (1.0 - lr * self.weight_decay) as f32,
            ema: ema_decay(ema_cap, s),
        };
        let no_decay = AdamCoeffs { decay: 1.0, ..base };
        let decays: Vec<bool> = grads.slices().iter().map(|(_, d)| *d).collect();
        let g = grads.slices();
        let tensors = params
            .slices_mut()
            .into_iter()
            .zip(g)
            .zip(self.m.slices_mut().into_iter().zip(self.v.slices_mut()))
            .zip(ema.slices_mut())
            .zip(decays);
        for ((((p, (g, _)), (m, v)), e), decays) in tensors {
            adamw_ema(p, g, m, v, e, if decays { &base } else { &no_decay });
        }
    }
}

/// The EMA decay at step `s`: min(cap, (1 + s)/(10 + s)).
pub fn ema_decay(cap: f64, s: usize) -> f32 {
    cap.min((1.0 + s as f64) / (10.0 + s as f64)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{Linear, Weights};

    #[test]
    fn adamw_first_step_moves_by_lr_and_ema_follows() {
        // With m̂ = g and v̂ = g² on step 1, AdamW moves each parameter by lr·sign(g) (ε ≈ 0),
        // after the decoupled decay p·(1 − lr·λ) on weights only.
        let c = TrainConfig {
            weight_decay: 0.1,
            adam_eps: 1e-12,
            ..TrainConfig::default()
        };
        let mut p = Weights {
            layers: vec![Linear {
                inp: 2,
                out: 1,
                weight: vec![1.0, -2.0],
                bias: vec![0.5],
            }],
        };
        let g = Weights {
            layers: vec![Linear {
                inp: 2,
                out: 1,
                weight: vec![3.0, -0.5],
                bias: vec![-1.0],
            }],
        };
        let mut e = p.clone();
        let mut opt = AdamW::new(&p, &c);
        opt.step(&mut p, &g, &mut e, 0.01, 0.999, 0);
        let w = &p.layers[0];
        assert!(
            (w.weight[0] - (1.0 * (1.0 - 0.001) - 0.01)).abs() < 1e-6,
            "{:?}",
            w.weight
        );
        assert!(
            (w.weight[1] - (-2.0 * (1.0 - 0.001) + 0.01)).abs() < 1e-6,
            "{:?}",
            w.weight
        );
        assert!((w.bias[0] - (0.5 + 0.01)).abs() < 1e-6);
        // d = min(0.999, 1/10) = 0.1 at step 0.
        let d = 0.1f32;
        assert!((e.layers[0].bias[0] - (d * 0.5 + (1.0 - d) * w.bias[0])).abs() < 1e-6);
    }

    #[test]
    fn lr_warms_up_then_decays_to_min() {
        let c = TrainConfig {
            steps: 100,
            warmup_steps: 10,
            lr: 1.0,
            min_lr: 0.1,
            ..TrainConfig::default()
        };
        assert!((learning_rate(&c, 0) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&c, 9) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&c, 10) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&c, 55) - 0.55).abs() < 1e-12);
        assert!((learning_rate(&c, 100) - 0.1).abs() < 1e-12);
    }
}
