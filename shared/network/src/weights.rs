//! Parameter storage in PyTorch's `nn.Linear` layout, and the tensor names of the model file.

use rand::Rng;

use crate::arch::Architecture;

/// One affine layer y = x·Wᵀ + b. `weight` is out × in row-major (PyTorch `nn.Linear.weight`),
/// `bias` has `out` entries.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Linear {
    pub fn zeros(inp: usize, out: usize) -> Self {
        Self {
            inp,
            out,
            weight: vec![0.0; inp * out],
            bias: vec![0.0; out],
        }
    }

    /// PyTorch's default `nn.Linear` initialisation: W and b ~ U(−1/√in, 1/√in).
    pub fn init(inp: usize, out: usize, rng: &mut impl Rng) -> Self {
        let bound = 1.0 / (inp as f32).sqrt();
        let mut l = Self::zeros(inp, out);
        for w in l.weight.iter_mut().chain(l.bias.iter_mut()) {
            *w = rng.random_range(-bound..bound);
        }
        l
    }
}

/// All layers in forward order: input, (fc1, fc2) per block, output.
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    pub layers: Vec<Linear>,
}

impl Weights {
    /// Layer shapes (in, out) in forward order for `arch`.
    pub fn shapes(arch: &Architecture) -> Vec<(usize, usize)> {
        let h = arch.hidden;
        let mut s = vec![(arch.in_dim(), h)];
        for _ in 0..arch.blocks {
            s.push((h, h));
            s.push((h, h));
        }
        s.push((h, arch.x_dim));
        s
    }

    /// Tensor name prefixes in forward order: `input`, `blocks.{i}.fc1`, `blocks.{i}.fc2`, `output`;
    /// each layer has `{prefix}.weight` and `{prefix}.bias`.
    pub fn names(arch: &Architecture) -> Vec<String> {
        let mut n = vec!["input".to_string()];
        for i in 0..arch.blocks {
            n.push(format!("blocks.{i}.fc1"));
            n.push(format!("blocks.{i}.fc2"));
        }
        n.push("output".to_string());
        n
    }

    pub fn zeros(arch: &Architecture) -> Self {
        Self {
            layers: Self::shapes(arch)
                .into_iter()
                .map(|(i, o)| Linear::zeros(i, o))
                .collect(),
        }
    }

    pub fn init(arch: &Architecture, rng: &mut impl Rng) -> Self {
        Self {
            layers: Self::shapes(arch)
                .into_iter()
                .map(|(i, o)| Linear::init(i, o, rng))
                .collect(),
        }
    }

    pub fn input(&self) -> &Linear {
        &self.layers[0]
    }

    pub fn output(&self) -> &Linear {
        &self.layers[self.layers.len() - 1]
    }

    /// (fc1, fc2) of residual block `i`.
    pub fn block(&self, i: usize) -> (&Linear, &Linear) {
        (&self.layers[1 + 2 * i], &self.layers[2 + 2 * i])
    }
}
