//! Denoiser model files a `denoiser-worker` can serve.
//!
//! - `.toml` / `.json`: a [`GmmModelFile`], the exact denoiser of a Gaussian mixture
//!   ([`jm2d_shared::gmm::GmmDenoiser`]) with its training schedule (tests, the Donut toy);
//! - `.safetensors`: the planner's ε-network, MLP or U-Net ([`jm2d_network::load_denoiser`], format in
//!   `shared/network/FORMAT.md`).

use std::path::Path;

use jm2d_shared::gmm::{Component, Gmm, GmmDenoiser};
use jm2d_shared::schedule::ScheduleKind;
use jm2d_shared::{Denoiser, NoiseSchedule};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// An exact GMM "model": mixture components and the schedule the sampler strides.
///
/// ```toml
/// train_steps = 100
/// [schedule]
/// kind = "cosine"
/// [[components]]
/// weight = 1.0
/// mean = [0.5, -0.5]
/// std = 0.1
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GmmModelFile {
    /// Training steps T of the schedule.
    pub train_steps: usize,
    pub schedule: ScheduleKind,
    pub components: Vec<Component>,
}

/// A model file that cannot be served.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error("reading {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("parsing {path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: {message}")]
    Network { path: String, message: String },
    #[error("{0}: unknown model format (expected .toml, .json or .safetensors)")]
    Format(String),
}

impl GmmModelFile {
    /// The exact denoiser this file describes (weights normalised, shapes validated).
    pub fn denoiser(&self) -> Result<GmmDenoiser, String> {
        let gmm = Gmm::new(self.components.clone()).map_err(|e| e.to_string())?;
        let schedule =
            NoiseSchedule::new(self.schedule, self.train_steps).map_err(|e| e.to_string())?;
        Ok(GmmDenoiser::new(gmm, schedule))
    }

    pub fn to_toml(&self) -> Result<String, String> {
        toml::to_string_pretty(self).map_err(|e| e.to_string())
    }
}

/// Loads a model file by its extension.
pub fn load_denoiser(path: &Path) -> Result<Box<dyn Denoiser>, ModelError> {
    let p = path.display().to_string();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let read = || {
        std::fs::read_to_string(path).map_err(|source| ModelError::Read {
            path: p.clone(),
            source,
        })
    };
    let file: GmmModelFile = match ext {
        "toml" => toml::from_str(&read()?).map_err(|e| ModelError::Parse {
            path: p.clone(),
            message: e.to_string(),
        })?,
        "json" => serde_json::from_str(&read()?).map_err(|e| ModelError::Parse {
            path: p.clone(),
            message: e.to_string(),
        })?,
        "safetensors" => {
            let m = jm2d_network::load_denoiser(path).map_err(|e| ModelError::Network {
                path: p.clone(),
                message: e.to_string(),
            })?;
            return Ok(Box::new(m));
        }
        _ => return Err(ModelError::Format(p)),
    };
    let d = file.denoiser().map_err(|message| ModelError::Invalid {
        path: p.clone(),
        message,
    })?;
    Ok(Box::new(d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gmm_file_round_trips_and_rejects_unknown_keys() {
        let f = GmmModelFile {
            train_steps: 100,
            schedule: ScheduleKind::Cosine,
            components: vec![Component {
                weight: 2.0,
                mean: vec![0.5, -0.5],
                std: 0.1,
            }],
        };
        let text = f.to_toml().unwrap();
        let back: GmmModelFile = toml::from_str(&text).unwrap();
        assert_eq!(back, f);
        let d = back.denoiser().unwrap();
        assert_eq!(d.x_dim(), 2);
        assert!(toml::from_str::<GmmModelFile>(&format!("bogus = 1\n{text}")).is_err());
        let bad = GmmModelFile {
            components: vec![],
            ..f
        };
        assert!(bad.denoiser().unwrap_err().contains("components"));
    }
}
