//! Command-line flags that choose and shape the planner network (`--arch` and the U-Net's
//! shape), shared by `train avoiding`, `train maze` and `bench`.

use clap::{Args, ValueEnum};
use jm2d_network::train::{NetKind, TrainConfig, UnetShape};
use jm2d_network::unet::CondFourier;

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

/// Default octaves of condition Fourier features: 2^−2 … 2^3 cycles per normalised unit, i.e.
/// on the large maze (x over 9.2 m ↦ 2 units) periods from 18 m down to 0.29 m, finer than a cell.
pub const FOURIER_OCTAVES: usize = 6;
/// Default log2 of the lowest Fourier frequency (cycles per normalised unit).
pub const FOURIER_LOWEST_OCTAVE: i32 = -2;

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
    /// U-Net: add fixed Fourier features (sin, cos) of these condition columns to the global
    /// feature, comma-separated (maze Diffusion Policy layout: 0,1 previous position, 4,5
    /// position, 8,9 target — its default, since without them the planner does not learn
    /// which way is free from where it stands).
    #[arg(long, value_delimiter = ',', num_args = 1.., conflicts_with = "no_cond_fourier")]
    pub cond_fourier: Option<Vec<usize>>,
    /// U-Net: no condition Fourier features, also where the scenario's default has them.
    #[arg(long)]
    pub no_cond_fourier: bool,
    /// Octaves per column of the condition Fourier features [default: 6].
    #[arg(long)]
    pub fourier_octaves: Option<usize>,
    /// log2 of the lowest condition Fourier frequency, in cycles per normalised unit (the
    /// condition is scaled to [−1, 1]); −2 = one cycle per 4 units.
    /// [default: −2].
    #[arg(long, allow_negative_numbers = true)]
    pub fourier_lowest_octave: Option<i32>,
}

impl UnetFlags {
    /// Fourier features of `columns` with the octave flags.
    pub fn fourier(&self, columns: &[usize]) -> CondFourier {
        CondFourier {
            columns: columns.to_vec(),
            octaves: self.fourier_octaves.unwrap_or(FOURIER_OCTAVES),
            lowest_octave: self.fourier_lowest_octave.unwrap_or(FOURIER_LOWEST_OCTAVE),
        }
    }

    /// Applies the given flags to `config.unet` (and `time_embed_dim`), with `horizon` fixed by
    /// the scenario's plan layout. Octave flags for a network without Fourier features are an
    /// error rather than ignored.
    pub fn apply(&self, config: &mut TrainConfig, horizon: usize) -> anyhow::Result<()> {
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
        if self.no_cond_fourier {
            u.cond_fourier = None;
        } else if let Some(columns) = &self.cond_fourier {
            u.cond_fourier = Some(self.fourier(columns));
        }
        if let Some(e) = self.time_embed_dim {
            config.time_embed_dim = e;
        }
        let octave_flag = self.fourier_octaves.is_some() || self.fourier_lowest_octave.is_some();
        anyhow::ensure!(
            !octave_flag || config.unet.cond_fourier.is_some(),
            "--fourier-octaves / --fourier-lowest-octave need condition Fourier features: pass --cond-fourier COLUMNS (this network has none{})",
            if self.no_cond_fourier {
                ": --no-cond-fourier is given"
            } else {
                ""
            }
        );
        Ok(())
    }
}
