//! [`PlannerNet`]: any of the crate's network architectures, loaded from one model file format
//! family by [`load_denoiser`] (dispatching on the metadata key `format`).

use std::path::Path;

use jm2d_shared::{DenoiseError, Denoiser, NoiseLevel, NoiseSchedule};

use crate::error::{LoadError, NormError, SaveError};
use crate::io::{ModelFile, read_file};
use crate::model::MlpDenoiser;
use crate::norm::Normalization;
use crate::unet::UnetDenoiser;

/// A trained planner ε-network of either architecture.
// One value per loaded model (never stored in bulk), so the variants' size difference is moot.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum PlannerNet {
    Mlp(MlpDenoiser),
    Unet(UnetDenoiser),
}

/// Loads a model file of any architecture this crate knows (`jm2d-mlp-denoiser`,
/// `jm2d-unet-denoiser`; see `FORMAT.md`).
pub fn load_denoiser(path: &Path) -> Result<PlannerNet, LoadError> {
    PlannerNet::from_bytes(&read_file(path)?)
}

impl PlannerNet {
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LoadError> {
        let file = ModelFile::parse(bytes)?;
        match file.format()? {
            crate::unet::io::FORMAT_NAME => Ok(Self::Unet(UnetDenoiser::from_file(&file)?)),
            _ => Ok(Self::Mlp(MlpDenoiser::from_file(&file)?)),
        }
    }

    /// `"mlp"` or `"unet"`.
    pub fn arch_name(&self) -> &'static str {
        match self {
            Self::Mlp(_) => "mlp",
            Self::Unet(_) => "unet",
        }
    }

    /// The architecture as JSON (what the model file stores under `architecture`).
    pub fn arch_json(&self) -> serde_json::Value {
        let v = match self {
            Self::Mlp(m) => serde_json::to_value(m.architecture()),
            Self::Unet(m) => serde_json::to_value(m.architecture()),
        };
        v.unwrap_or(serde_json::Value::Null)
    }

    pub fn parameter_count(&self) -> usize {
        match self {
            Self::Mlp(m) => m.architecture().parameter_count(),
            Self::Unet(m) => m.params().len(),
        }
    }

    /// Multiply-add FLOPs of one row on the serving path.
    pub fn serve_flops_per_row(&self) -> f64 {
        match self {
            Self::Mlp(m) => m.architecture().serve_flops_per_row(),
            Self::Unet(m) => m.flops_per_row(),
        }
    }

    pub fn normalization(&self) -> &Normalization {
        match self {
            Self::Mlp(m) => m.normalization(),
            Self::Unet(m) => m.normalization(),
        }
    }

    /// Raw → normalised x rows (rows × x_dim), in place.
    pub fn normalize_x(&self, x: &mut [f32]) -> Result<(), NormError> {
        check_rows("x", x, self.x_dim())?;
        self.normalization().x.normalize(x);
        Ok(())
    }

    /// Normalised → raw x rows (rows × x_dim), in place.
    pub fn denormalize_x(&self, x: &mut [f32]) -> Result<(), NormError> {
        check_rows("x", x, self.x_dim())?;
        self.normalization().x.denormalize(x);
        Ok(())
    }

    /// Raw → normalised condition rows (rows × cond_dim), in place.
    pub fn normalize_cond(&self, cond: &mut [f32]) -> Result<(), NormError> {
        check_rows("cond", cond, self.cond_dim())?;
        self.normalization().cond.normalize(cond);
        Ok(())
    }

    pub fn save(&self, path: &Path, training: Option<&serde_json::Value>) -> Result<(), SaveError> {
        match self {
            Self::Mlp(m) => m.save(path, training),
            Self::Unet(m) => m.save(path, training),
        }
    }

    fn inner(&self) -> &dyn Denoiser {
        match self {
            Self::Mlp(m) => m,
            Self::Unet(m) => m,
        }
    }
}

/// `v` must be a whole number of rows of `width` values.
pub(crate) fn check_rows(field: &'static str, v: &[f32], width: usize) -> Result<(), NormError> {
    if width == 0 && v.is_empty() || width > 0 && v.len().is_multiple_of(width) {
        Ok(())
    } else {
        Err(NormError::Rows {
            field,
            width,
            got: v.len(),
        })
    }
}

impl Denoiser for PlannerNet {
    fn x_dim(&self) -> usize {
        self.inner().x_dim()
    }

    fn cond_dim(&self) -> usize {
        self.inner().cond_dim()
    }

    fn train_schedule(&self) -> &NoiseSchedule {
        self.inner().train_schedule()
    }

    fn flops_per_row(&self) -> Option<f64> {
        Some(self.serve_flops_per_row())
    }

    fn predict_eps(
        &self,
        level: NoiseLevel,
        x: &[f32],
        cond: &[f32],
        eps: &mut [f32],
    ) -> Result<(), DenoiseError> {
        self.inner().predict_eps(level, x, cond, eps)
    }
}
