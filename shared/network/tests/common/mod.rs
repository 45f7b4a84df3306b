//! Helpers shared by the integration tests: a random model and an independent f64 reference
//! forward pass written from the architecture's documented formula.
#![allow(dead_code)]

use jm2d_network::embed::sinusoidal;
use jm2d_network::{Activation, Architecture, MinMax, MlpDenoiser, Normalization, Weights};
use jm2d_shared::NoiseSchedule;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub fn arch(x_dim: usize, cond_dim: usize, hidden: usize, blocks: usize) -> Architecture {
    Architecture {
        x_dim,
        cond_dim,
        hidden,
        blocks,
        time_embed_dim: 16,
        activation: Activation::Silu,
    }
}

pub fn random_model(arch: &Architecture, seed: u64) -> MlpDenoiser {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let w = Weights::init(arch, &mut rng);
    let norm = Normalization {
        x: MinMax {
            min: vec![-2.0; arch.x_dim],
            max: vec![3.0; arch.x_dim],
        },
        cond: MinMax {
            min: vec![0.0; arch.cond_dim],
            max: vec![1.0; arch.cond_dim],
        },
    };
    MlpDenoiser::new(
        arch.clone(),
        w,
        norm,
        NoiseSchedule::cosine(100).expect("T = 100"),
    )
    .expect("valid model")
}

/// Deterministic pseudo-random values in [−1.5, 1.5).
pub fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 3.0 - 1.5
        })
        .collect()
}

fn act(a: Activation, v: f64) -> f64 {
    match a {
        Activation::Silu => v / (1.0 + (-v).exp()),
        Activation::Mish => v * v.exp().ln_1p().tanh(),
    }
}

fn lin(w: &jm2d_network::Linear, x: &[f64]) -> Vec<f64> {
    (0..w.out)
        .map(|o| {
            w.bias[o] as f64
                + (0..w.inp)
                    .map(|i| w.weight[o * w.inp + i] as f64 * x[i])
                    .sum::<f64>()
        })
        .collect()
}

/// f64 reference: z = [x | cond | temb(t)], h = W_in z + b; h += fc2(σ(fc1(σ(h)))); out(σ(h)).
pub fn reference_eps(m: &MlpDenoiser, t: usize, x: &[f32], cond: &[f32]) -> Vec<f64> {
    let a = m.architecture();
    let w = m.weights();
    let mut temb = vec![0.0f32; a.time_embed_dim];
    sinusoidal(t, &mut temb);
    let z: Vec<f64> = x
        .iter()
        .chain(cond)
        .chain(&temb)
        .map(|v| *v as f64)
        .collect();
    let silu = |v: f64| act(a.activation, v);
    let mut h = lin(w.input(), &z);
    for b in 0..a.blocks {
        let (f1, f2) = w.block(b);
        let u: Vec<f64> = lin(f1, &h.iter().map(|v| silu(*v)).collect::<Vec<_>>())
            .into_iter()
            .map(silu)
            .collect();
        let d = lin(f2, &u);
        for (h, d) in h.iter_mut().zip(d) {
            *h += d;
        }
    }
    lin(w.output(), &h.iter().map(|v| silu(*v)).collect::<Vec<_>>())
}
