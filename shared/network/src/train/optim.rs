//! AdamW (decoupled weight decay, PyTorch semantics), the EMA of the weights, and the
//! warm-up + cosine learning-rate schedule.

use crate::train::config::TrainConfig;
use crate::weights::Weights;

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
pub struct AdamW {
    m: Weights,
    v: Weights,
    t: i32,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl AdamW {
    pub fn new(like: &Weights, c: &TrainConfig) -> Self {
        let zero = |w: &Weights| {
            let mut z = w.clone();
            for l in &mut z.layers {
                l.weight.iter_mut().for_each(|v| *v = 0.0);
                l.bias.iter_mut().for_each(|v| *v = 0.0);
            }
            z
        };
        Self {
            m: zero(like),
            v: zero(like),
            t: 0,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.adam_eps,
            weight_decay: c.weight_decay,
        }
    }

    /// One update of `params` with gradient `grads` at learning rate `lr`:
    /// p ← p·(1 − lr·λ) − lr·m̂/(√v̂ + ε) (λ on weight matrices only).
    pub fn step(&mut self, params: &mut Weights, grads: &Weights, lr: f64) {
        self.t += 1;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let c1 = 1.0 / (1.0 - self.beta1.powi(self.t)) as f32;
        let c2 = 1.0 / (1.0 - self.beta2.powi(self.t)) as f32;
        let (lr32, eps) = (lr as f32, self.eps as f32);
        let decay = (1.0 - lr * self.weight_decay) as f32;
        let layers = params
            .layers
            .iter_mut()
            .zip(&grads.layers)
            .zip(self.m.layers.iter_mut().zip(self.v.layers.iter_mut()));
        for ((p, g), (m, v)) in layers {
            let tensors = [
                (
                    &mut p.weight,
                    &g.weight,
                    &mut m.weight,
                    &mut v.weight,
                    decay,
                ),
                (&mut p.bias, &g.bias, &mut m.bias, &mut v.bias, 1.0),
            ];
            for (p, g, m, v, decay) in tensors {
                for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = b1 * *m + (1.0 - b1) * *g;
                    *v = b2 * *v + (1.0 - b2) * *g * *g;
                    let mh = *m * c1;
                    let vh = *v * c2;
                    *p = *p * decay - lr32 * mh / (vh.sqrt() + eps);
                }
            }
        }
    }
}

/// ema ← d·ema + (1 − d)·params with d = min(cap, (1 + s)/(10 + s)) at step `s`.
pub fn ema_update(ema: &mut Weights, params: &Weights, cap: f64, s: usize) {
    let d = cap.min((1.0 + s as f64) / (10.0 + s as f64)) as f32;
    for (e, p) in ema.layers.iter_mut().zip(&params.layers) {
        for (e, p) in e
            .weight
            .iter_mut()
            .zip(&p.weight)
            .chain(e.bias.iter_mut().zip(&p.bias))
        {
            *e = d * *e + (1.0 - d) * *p;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
