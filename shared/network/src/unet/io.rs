//! U-Net model files: safetensors with `ConditionalUnet1D` state-dict names and PyTorch layouts
//! (see `FORMAT.md`, section "jm2d-unet-denoiser").

use std::path::Path;

use crate::error::{LoadError, SaveError};
use crate::io::{ModelFile, parse, read_file, read_tensor, serialize_model, write_file};
use crate::norm::Normalization;

use super::arch::UnetArchitecture;
use super::layout::Layout;
use super::model::UnetDenoiser;

/// Value of the metadata key `format`.
pub const FORMAT_NAME: &str = "jm2d-unet-denoiser";
/// Value of the metadata key `format_version` this crate reads and writes.
pub const FORMAT_VERSION: &str = "1";

impl UnetDenoiser {
    /// Parses a model from the bytes of a safetensors file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LoadError> {
        let file = ModelFile::parse(bytes)?;
        Self::from_file(&file)
    }

    pub(crate) fn from_file(file: &ModelFile<'_>) -> Result<Self, LoadError> {
        file.expect_format(FORMAT_NAME, FORMAT_VERSION)?;
        let arch: UnetArchitecture = parse(&file.metadata, "architecture")?;
        arch.validate()?;
        let schedule = file.schedule()?;
        let norm: Normalization = parse(&file.metadata, "normalization")?;
        norm.validate(arch.x_dim(), arch.cond_dim)?;
        let layout = Layout::new(&arch);
        let mut params = vec![0.0f32; layout.total];
        let mut expected = Vec::with_capacity(layout.tensors.len());
        for slot in &layout.tensors {
            let torch = read_tensor(&file.tensors, &slot.name, &slot.kind.torch_shape())?;
            Layout::from_torch(slot, &torch, &mut params);
            expected.push(slot.name.clone());
        }
        file.reject_unexpected(&expected)?;
        Self::new(arch, params, norm, schedule)
    }

    /// Loads a model file, checking the metadata, every tensor's presence, dtype, shape and
    /// finiteness.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        Self::from_bytes(&read_file(path)?)
    }

    /// The model as safetensors bytes (PyTorch layouts); `training` is stored verbatim under
    /// the metadata key `training`.
    pub fn to_bytes(&self, training: Option<&serde_json::Value>) -> Result<Vec<u8>, SaveError> {
        let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = self
            .layout()
            .tensors
            .iter()
            .map(|s| {
                (
                    s.name.clone(),
                    s.kind.torch_shape(),
                    Layout::to_torch(s, self.params()),
                )
            })
            .collect();
        serialize_model(
            FORMAT_NAME,
            FORMAT_VERSION,
            self.architecture(),
            jm2d_shared::Denoiser::train_schedule(self),
            self.normalization(),
            training,
            &tensors,
        )
    }

    /// Writes the model file (see [`UnetDenoiser::to_bytes`]).
    pub fn save(&self, path: &Path, training: Option<&serde_json::Value>) -> Result<(), SaveError> {
        write_file(path, &self.to_bytes(training)?)
    }
}
