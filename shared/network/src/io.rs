//! Model files: safetensors with PyTorch-layout tensors and JSON metadata (see `FORMAT.md`).

use std::collections::HashMap;
use std::path::Path;

use jm2d_shared::NoiseSchedule;
use jm2d_shared::schedule::ScheduleKind;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::arch::Architecture;
use crate::error::{LoadError, SaveError};
use crate::model::MlpDenoiser;
use crate::norm::Normalization;
use crate::weights::{Linear, Weights};

/// Value of the metadata key `format`.
pub const FORMAT_NAME: &str = "jm2d-mlp-denoiser";
/// Value of the metadata key `format_version` this crate reads and writes.
pub const FORMAT_VERSION: &str = "1";

/// The training schedule as stored in the metadata key `schedule`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ScheduleMeta {
    Cosine {
        train_steps: usize,
    },
    LinearBeta {
        train_steps: usize,
        beta_start: f64,
        beta_end: f64,
    },
}

impl ScheduleMeta {
    pub fn from_schedule(s: &NoiseSchedule) -> Self {
        match s.kind() {
            ScheduleKind::Cosine => Self::Cosine {
                train_steps: s.train_steps(),
            },
            ScheduleKind::LinearBeta {
                beta_start,
                beta_end,
            } => Self::LinearBeta {
                train_steps: s.train_steps(),
                beta_start,
                beta_end,
            },
        }
    }

    pub fn build(&self) -> Result<NoiseSchedule, String> {
        match *self {
            Self::Cosine { train_steps } => NoiseSchedule::cosine(train_steps),
            Self::LinearBeta {
                train_steps,
                beta_start,
                beta_end,
            } => NoiseSchedule::linear_beta(train_steps, beta_start, beta_end),
        }
        .map_err(|e| e.to_string())
    }
}

pub(crate) fn meta<'a>(
    m: &'a HashMap<String, String>,
    key: &'static str,
) -> Result<&'a str, LoadError> {
    m.get(key)
        .map(String::as_str)
        .ok_or(LoadError::MissingMetadata { key })
}

pub(crate) fn parse<T: serde::de::DeserializeOwned>(
    m: &HashMap<String, String>,
    key: &'static str,
) -> Result<T, LoadError> {
    serde_json::from_str(meta(m, key)?).map_err(|e| LoadError::BadMetadata {
        key,
        reason: e.to_string(),
    })
}

/// Reads a tensor as f32 (F32 as is, F64 rounded), checking its shape.
pub(crate) fn read_tensor(
    st: &SafeTensors<'_>,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, LoadError> {
    let view = st.tensor(name).map_err(|_| LoadError::MissingTensor {
        name: name.to_string(),
    })?;
    if view.shape() != shape {
        return Err(LoadError::Shape {
            name: name.to_string(),
            expected: shape.to_vec(),
            got: view.shape().to_vec(),
        });
    }
    let bytes = view.data();
    let values: Vec<f32> = match view.dtype() {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F64 => bytes
            .chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
            .collect(),
        other => {
            return Err(LoadError::Dtype {
                name: name.to_string(),
                got: format!("{other:?}"),
            });
        }
    };
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(LoadError::NonFinite {
            name: name.to_string(),
            index,
        });
    }
    Ok(values)
}

/// A parsed safetensors model file: its metadata and tensors (shared by every architecture).
pub(crate) struct ModelFile<'a> {
    pub metadata: HashMap<String, String>,
    pub tensors: SafeTensors<'a>,
}

impl<'a> ModelFile<'a> {
    pub fn parse(bytes: &'a [u8]) -> Result<Self, LoadError> {
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| LoadError::Format(e.to_string()))?;
        let tensors =
            SafeTensors::deserialize(bytes).map_err(|e| LoadError::Format(e.to_string()))?;
        Ok(Self {
            metadata: header.metadata().clone().unwrap_or_default(),
            tensors,
        })
    }

    /// The metadata key `format`.
    pub fn format(&self) -> Result<&str, LoadError> {
        meta(&self.metadata, "format")
    }

    pub fn expect_format(&self, name: &str, version: &str) -> Result<(), LoadError> {
        let format = self.format()?;
        if format != name {
            return Err(LoadError::BadMetadata {
                key: "format",
                reason: format!("expected \"{name}\", got \"{format}\""),
            });
        }
        let got = meta(&self.metadata, "format_version")?;
        if got != version {
            return Err(LoadError::BadMetadata {
                key: "format_version",
                reason: format!("this build reads version {version}, got \"{got}\""),
            });
        }
        Ok(())
    }

    pub fn schedule(&self) -> Result<NoiseSchedule, LoadError> {
        parse::<ScheduleMeta>(&self.metadata, "schedule")?
            .build()
            .map_err(|reason| LoadError::BadMetadata {
                key: "schedule",
                reason,
            })
    }

    /// Fails on the first tensor (in name order) that is not in `expected`.
    pub fn reject_unexpected(&self, expected: &[String]) -> Result<(), LoadError> {
        let mut present = self.tensors.names();
        present.sort();
        match present.iter().find(|n| !expected.iter().any(|e| e == *n)) {
            Some(extra) => Err(LoadError::UnexpectedTensor {
                name: extra.to_string(),
            }),
            None => Ok(()),
        }
    }
}

/// Safetensors bytes of a model: `tensors` as (name, shape, values) in F32, and the metadata
/// keys every format shares (`format`, `format_version`, `architecture`, `schedule`,
/// `normalization`, optional `training`).
pub(crate) fn serialize_model(
    format: &str,
    version: &str,
    arch: &impl Serialize,
    schedule: &NoiseSchedule,
    norm: &Normalization,
    training: Option<&serde_json::Value>,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
) -> Result<Vec<u8>, SaveError> {
    let fmt = |e: &dyn std::fmt::Display| SaveError::Format(e.to_string());
    let mut md = HashMap::new();
    md.insert("format".to_string(), format.to_string());
    md.insert("format_version".to_string(), version.to_string());
    md.insert(
        "architecture".to_string(),
        serde_json::to_string(arch).map_err(|e| fmt(&e))?,
    );
    md.insert(
        "schedule".to_string(),
        serde_json::to_string(&ScheduleMeta::from_schedule(schedule)).map_err(|e| fmt(&e))?,
    );
    md.insert(
        "normalization".to_string(),
        serde_json::to_string(norm).map_err(|e| fmt(&e))?,
    );
    if let Some(t) = training {
        md.insert("training".to_string(), t.to_string());
    }
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::with_capacity(tensors.len());
    for ((name, shape, _), data) in tensors.iter().zip(&bytes) {
        let v = TensorView::new(Dtype::F32, shape.clone(), data).map_err(|e| fmt(&e))?;
        views.push((name.clone(), v));
    }
    safetensors::serialize(views, Some(md)).map_err(|e| fmt(&e))
}

/// Reads a whole model file into memory.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, LoadError> {
    std::fs::read(path).map_err(|source| LoadError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes model bytes to `path`.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SaveError> {
    std::fs::write(path, bytes).map_err(|source| SaveError::Io {
        path: path.to_path_buf(),
        source,
    })
}

impl MlpDenoiser {
    /// Parses a model from the bytes of a safetensors file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LoadError> {
        Self::from_file(&ModelFile::parse(bytes)?)
    }

    pub(crate) fn from_file(file: &ModelFile<'_>) -> Result<Self, LoadError> {
        file.expect_format(FORMAT_NAME, FORMAT_VERSION)?;
        let (m, st) = (&file.metadata, &file.tensors);
        let arch: Architecture = parse(m, "architecture")?;
        arch.validate()?;
        let schedule = file.schedule()?;
        let norm: Normalization = parse(m, "normalization")?;
        norm.validate(arch.x_dim, arch.cond_dim)?;

        let names = Weights::names(&arch);
        let shapes = Weights::shapes(&arch);
        let mut expected: Vec<String> = Vec::with_capacity(2 * names.len());
        let mut layers = Vec::with_capacity(names.len());
        for (prefix, (inp, out)) in names.iter().zip(&shapes) {
            let (wn, bn) = (format!("{prefix}.weight"), format!("{prefix}.bias"));
            let weight = read_tensor(st, &wn, &[*out, *inp])?;
            let bias = read_tensor(st, &bn, &[*out])?;
            layers.push(Linear {
                inp: *inp,
                out: *out,
                weight,
                bias,
            });
            expected.push(wn);
            expected.push(bn);
        }
        file.reject_unexpected(&expected)?;
        Self::new(arch, Weights { layers }, norm, schedule)
    }

    /// Loads a model file (format in `shared/network/FORMAT.md`), checking the metadata, every
    /// tensor's presence, dtype, shape and finiteness.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        Self::from_bytes(&read_file(path)?)
    }

    /// The model as safetensors bytes; `training` (if any) is stored verbatim under the metadata
    /// key `training` (free-form JSON describing how the model was made).
    pub fn to_bytes(&self, training: Option<&serde_json::Value>) -> Result<Vec<u8>, SaveError> {
        let arch = self.architecture();
        let mut bufs: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
        for (prefix, layer) in Weights::names(arch).iter().zip(&self.weights().layers) {
            bufs.push((
                format!("{prefix}.weight"),
                vec![layer.out, layer.inp],
                layer.weight.clone(),
            ));
            bufs.push((
                format!("{prefix}.bias"),
                vec![layer.out],
                layer.bias.clone(),
            ));
        }
        serialize_model(
            FORMAT_NAME,
            FORMAT_VERSION,
            arch,
            jm2d_shared::Denoiser::train_schedule(self),
            self.normalization(),
            training,
            &bufs,
        )
    }

    /// Writes the model file (see [`MlpDenoiser::to_bytes`]).
    pub fn save(&self, path: &Path, training: Option<&serde_json::Value>) -> Result<(), SaveError> {
        write_file(path, &self.to_bytes(training)?)
    }
}
