//! The two trainable architectures behind one seam ([`TrainNet`]), so the training loop, the
//! optimiser, the EMA and checkpoints are written once.

use crate::arch::Architecture;
use crate::embed::sinusoidal;
use crate::model::MlpDenoiser;
use crate::norm::Normalization;
use crate::planner::PlannerNet;
use crate::unet::net::{self as unet_net, Timesteps};
use crate::unet::{Layout, UnetArchitecture, UnetDenoiser};
use crate::weights::Weights;
use jm2d_shared::NoiseSchedule;

use super::config::TrainError;
use super::net::{self as mlp_net, Tape as MlpTape};

/// A parameter set seen as an ordered list of tensors (the optimiser walks these in lockstep
/// over parameters, gradients, moments and EMA).
pub trait ParamSlices: Clone + Send {
    /// Every tensor with whether AdamW's weight decay applies to it.
    fn slices(&self) -> Vec<(&[f32], bool)>;
    fn slices_mut(&mut self) -> Vec<&mut [f32]>;
    /// Same shapes, all zeros.
    fn zeros_like(&self) -> Self;
    /// Every value, concatenated (for checkpoints).
    fn flat(&self) -> Vec<f32> {
        self.slices()
            .iter()
            .flat_map(|(s, _)| s.iter().copied())
            .collect()
    }
    /// Overwrites every value from [`ParamSlices::flat`]'s layout; false on a length mismatch.
    fn set_flat(&mut self, v: &[f32]) -> bool {
        let total: usize = self.slices().iter().map(|(s, _)| s.len()).sum();
        if total != v.len() {
            return false;
        }
        let mut at = 0;
        for s in self.slices_mut() {
            s.copy_from_slice(&v[at..at + s.len()]);
            at += s.len();
        }
        true
    }
}

impl ParamSlices for Weights {
    fn slices(&self) -> Vec<(&[f32], bool)> {
        self.layers
            .iter()
            .flat_map(|l| [(&l.weight[..], true), (&l.bias[..], false)])
            .collect()
    }

    fn slices_mut(&mut self) -> Vec<&mut [f32]> {
        self.layers
            .iter_mut()
            .flat_map(|l| [&mut l.weight[..], &mut l.bias[..]])
            .collect()
    }

    fn zeros_like(&self) -> Self {
        let mut z = self.clone();
        for s in z.slices_mut() {
            s.iter_mut().for_each(|v| *v = 0.0);
        }
        z
    }
}

/// The U-Net's flat parameters, cut along its [`Layout`]'s tensors.
#[derive(Debug, Clone)]
pub struct FlatParams {
    pub data: Vec<f32>,
    /// (length, decays) per tensor, in layout order (tensors are contiguous).
    pub tensors: std::sync::Arc<Vec<(usize, bool)>>,
}

impl ParamSlices for FlatParams {
    fn slices(&self) -> Vec<(&[f32], bool)> {
        let mut out = Vec::with_capacity(self.tensors.len());
        let mut rest = &self.data[..];
        for &(len, decays) in self.tensors.iter() {
            let (a, b) = rest.split_at(len);
            out.push((a, decays));
            rest = b;
        }
        out
    }

    fn slices_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out = Vec::with_capacity(self.tensors.len());
        let mut rest = &mut self.data[..];
        for &(len, _) in self.tensors.iter() {
            let (a, b) = rest.split_at_mut(len);
            out.push(a);
            rest = b;
        }
        out
    }

    fn zeros_like(&self) -> Self {
        Self {
            data: vec![0.0; self.data.len()],
            tensors: self.tensors.clone(),
        }
    }
}

/// A trainable ε-network: forward on noised rows with per-row timesteps, backward, and the
/// served model made from trained parameters.
pub trait TrainNet {
    type Params: ParamSlices + Sync;
    type Tape: Send;
    fn init(&self, rng: &mut rand_chacha::ChaCha8Rng) -> Self::Params;
    fn tape(&self, capacity: usize) -> Self::Tape;
    /// ε̂ for `rows` rows of x_τ (rows × x_dim), cond (rows × cond_dim), τ per row.
    fn forward<'t>(
        &self,
        p: &Self::Params,
        tape: &'t mut Self::Tape,
        rows: usize,
        x: &[f32],
        cond: &[f32],
        taus: &[usize],
    ) -> &'t [f32];
    /// Gradients of the last forward with output gradient `dy` into `grads` (overwritten).
    fn backward(
        &self,
        p: &Self::Params,
        tape: &mut Self::Tape,
        rows: usize,
        dy: &[f32],
        grads: &mut Self::Params,
    );
    /// The served model of `p`.
    fn model(
        &self,
        p: Self::Params,
        norm: Normalization,
        schedule: NoiseSchedule,
    ) -> Result<PlannerNet, TrainError>;
    /// Multiply-add FLOPs of one training row's forward pass.
    fn forward_flops_per_row(&self) -> f64;
}

/// The residual MLP: the trainer feeds z = [x_τ | cond | temb(τ)].
#[derive(Debug)]
pub struct MlpNet {
    pub arch: Architecture,
    /// temb(τ) for every τ, T × time_embed_dim.
    temb: Vec<f32>,
}

impl MlpNet {
    pub fn new(arch: Architecture, train_steps: usize) -> Self {
        let e = arch.time_embed_dim;
        let mut temb = vec![0.0f32; train_steps * e];
        for (t, row) in temb.chunks_exact_mut(e).enumerate() {
            sinusoidal(t, row);
        }
        Self { arch, temb }
    }
}

impl TrainNet for MlpNet {
    type Params = Weights;
    type Tape = MlpTape;

    fn init(&self, rng: &mut rand_chacha::ChaCha8Rng) -> Weights {
        Weights::init(&self.arch, rng)
    }

    fn tape(&self, capacity: usize) -> MlpTape {
        MlpTape::new(&self.arch, capacity)
    }

    fn forward<'t>(
        &self,
        p: &Weights,
        tape: &'t mut MlpTape,
        rows: usize,
        x: &[f32],
        cond: &[f32],
        taus: &[usize],
    ) -> &'t [f32] {
        let a = &self.arch;
        let (xd, cd, ed, ind) = (a.x_dim, a.cond_dim, a.time_embed_dim, a.in_dim());
        for r in 0..rows {
            let z = &mut tape.input_mut()[r * ind..(r + 1) * ind];
            z[..xd].copy_from_slice(&x[r * xd..(r + 1) * xd]);
            z[xd..xd + cd].copy_from_slice(&cond[r * cd..(r + 1) * cd]);
            z[xd + cd..].copy_from_slice(&self.temb[taus[r] * ed..(taus[r] + 1) * ed]);
        }
        mlp_net::forward(a, p, tape, rows);
        &tape.output()[..rows * xd]
    }

    fn backward(
        &self,
        p: &Weights,
        tape: &mut MlpTape,
        rows: usize,
        dy: &[f32],
        grads: &mut Weights,
    ) {
        mlp_net::backward(&self.arch, p, tape, rows, dy, grads);
    }

    fn model(
        &self,
        p: Weights,
        norm: Normalization,
        schedule: NoiseSchedule,
    ) -> Result<PlannerNet, TrainError> {
        Ok(PlannerNet::Mlp(MlpDenoiser::new(
            self.arch.clone(),
            p,
            norm,
            schedule,
        )?))
    }

    fn forward_flops_per_row(&self) -> f64 {
        self.arch.flops_per_row()
    }
}

/// The temporal U-Net.
#[derive(Debug)]
pub struct UnetNet {
    pub arch: UnetArchitecture,
    pub layout: Layout,
    tensors: std::sync::Arc<Vec<(usize, bool)>>,
}

impl UnetNet {
    pub fn new(arch: UnetArchitecture) -> Self {
        let layout = Layout::new(&arch);
        let tensors = layout
            .tensors
            .iter()
            .map(|t| (t.kind.len(), t.kind.decays()))
            .collect();
        Self {
            arch,
            layout,
            tensors: std::sync::Arc::new(tensors),
        }
    }
}

impl TrainNet for UnetNet {
    type Params = FlatParams;
    type Tape = unet_net::Tape;

    fn init(&self, rng: &mut rand_chacha::ChaCha8Rng) -> FlatParams {
        FlatParams {
            data: self.layout.init(rng),
            tensors: self.tensors.clone(),
        }
    }

    fn tape(&self, capacity: usize) -> unet_net::Tape {
        unet_net::Tape::new(&self.arch, &self.layout, capacity)
    }

    fn forward<'t>(
        &self,
        p: &FlatParams,
        tape: &'t mut unet_net::Tape,
        rows: usize,
        x: &[f32],
        cond: &[f32],
        taus: &[usize],
    ) -> &'t [f32] {
        unet_net::forward(
            &self.arch,
            &self.layout,
            &p.data,
            tape,
            rows,
            x,
            cond,
            Timesteps::PerSample(&taus[..rows]),
        );
        &tape.output()[..rows * self.arch.x_dim()]
    }

    fn backward(
        &self,
        p: &FlatParams,
        tape: &mut unet_net::Tape,
        _rows: usize,
        dy: &[f32],
        grads: &mut FlatParams,
    ) {
        unet_net::backward(&self.arch, &self.layout, &p.data, tape, dy, &mut grads.data);
    }

    fn model(
        &self,
        p: FlatParams,
        norm: Normalization,
        schedule: NoiseSchedule,
    ) -> Result<PlannerNet, TrainError> {
        Ok(PlannerNet::Unet(UnetDenoiser::new(
            self.arch.clone(),
            p.data,
            norm,
            schedule,
        )?))
    }

    fn forward_flops_per_row(&self) -> f64 {
        let e = self.arch.time_embed_dim as f64;
        self.layout.conv_flops() + self.layout.film_flops() + 2.0 * 8.0 * e * e
    }
}
