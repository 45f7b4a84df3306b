//! Command-line flags that choose and shape the planner network (`--arch` and the U-Net's
//! shape), shared by `train avoiding`, `train maze` and `bench`.

use clap::{Args, ValueEnum};
use jm2d_network::train::{NetKind, TrainConfig, UnetShape};

/// `--arch`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ArchFlag {
    /// The residual MLP (`--hidden`, `--blocks`).
    Mlp,
    /// The temporal U-Net (Diffusion Policy's ConditionalUnet1D; `--down-dims`, `--kernel-size`, …).
    Unet,
}

impl From<ArchFlag> for NetKind {
    fn from(a: ArchFlag) -> Self {
        match a {
            ArchFlag::Mlp => NetKind::Mlp,
            ArchFlag::Unet => NetKind::Unet,
        }
    }
}

/// The U-Net's shape flags; unset flags keep the scenario's default.
#[derive(Debug, Clone, Default, Args)]
pub struct UnetFlags {
    /// U-Net channels per resolution level (comma-separated; each level below the first halves
    /// the horizon).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub down_dims: Option<Vec<usize>>,
    /// U-Net convolution kernel size (odd).
    #[arg(long)]
    pub kernel_size: Option<usize>,
    /// U-Net GroupNorm groups (must divide every entry of --down-dims).
    #[arg(long)]
    pub n_groups: Option<usize>,
    /// U-Net FiLM with bias only (default: scale and bias).
    #[arg(long)]
    pub film_bias_only: bool,
    /// Width of the sinusoidal timestep embedding (both architectures).
    #[arg(long)]
    pub time_embed_dim: Option<usize>,
}

impl UnetFlags {
    /// Applies the given flags to `config.unet` (and `time_embed_dim`), with `horizon` fixed by
    /// the scenario's plan layout.
    pub fn apply(&self, config: &mut TrainConfig, horizon: usize) {
        let u: &mut UnetShape = &mut config.unet;
        u.horizon = horizon;
        if let Some(d) = &self.down_dims {
            u.down_dims = d.clone();
        }
        if let Some(k) = self.kernel_size {
            u.kernel_size = k;
        }
        if let Some(g) = self.n_groups {
            u.n_groups = g;
        }
        if self.film_bias_only {
            u.film_scale = false;
        }
        if let Some(e) = self.time_embed_dim {
            config.time_embed_dim = e;
        }
    }
}
