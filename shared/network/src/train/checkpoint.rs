//! Training checkpoints: everything a run needs to continue bit-identically (parameters, EMA,
//! the best snapshots, AdamW moments, the random stream's position, the report so far), in one
//! safetensors file whose metadata also holds the run's configuration, so a resume with a
//! different configuration is refused instead of silently mixing two runs.

use std::collections::HashMap;
use std::path::Path;

use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use super::TrainReport;
use super::config::{TrainConfig, TrainError};

/// Value of the metadata key `format`.
pub const FORMAT_NAME: &str = "jm2d-train-checkpoint";

/// The scalar state of a run (JSON in the metadata key `state`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    /// Optimiser steps completed.
    pub step: usize,
    /// AdamW's step counter.
    pub adam_t: i32,
    /// The ChaCha8 stream's word position (decimal string: u128 does not fit JSON numbers).
    pub rng_word_pos: String,
    pub since_best: usize,
    pub report: TrainReport,
    /// The last ≤ 100 training losses (for the running mean).
    pub recent: Vec<f64>,
}

/// Flat tensors of a checkpoint, by name.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tensors {
    pub params: Vec<f32>,
    pub ema: Vec<f32>,
    pub best_val: Vec<f32>,
    pub best_score: Vec<f32>,
    pub adam_m: Vec<f32>,
    pub adam_v: Vec<f32>,
}

fn err(path: &Path, reason: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// The configuration as compared on resume: `steps` may not change either (the learning-rate
/// schedule depends on it); only `progress` may.
fn config_key(c: &TrainConfig) -> Result<String, serde_json::Error> {
    let mut c = c.clone();
    c.progress = false;
    serde_json::to_string(&c)
}

/// Writes a checkpoint atomically (temporary file + rename), so a stop mid-write keeps the
/// previous one.
pub fn save(
    path: &Path,
    config: &TrainConfig,
    state: &RunState,
    t: &Tensors,
) -> Result<(), TrainError> {
    let mut md = HashMap::new();
    md.insert("format".to_string(), FORMAT_NAME.to_string());
    md.insert(
        "config".to_string(),
        config_key(config).map_err(|e| err(path, e))?,
    );
    md.insert(
        "state".to_string(),
        serde_json::to_string(state).map_err(|e| err(path, e))?,
    );
    let named = [
        ("params", &t.params),
        ("ema", &t.ema),
        ("best_val", &t.best_val),
        ("best_score", &t.best_score),
        ("adam_m", &t.adam_m),
        ("adam_v", &t.adam_v),
    ];
    let bytes: Vec<Vec<u8>> = named
        .iter()
        .map(|(_, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::new();
    for ((name, v), b) in named.iter().zip(&bytes) {
        let view = TensorView::new(Dtype::F32, vec![v.len()], b).map_err(|e| err(path, e))?;
        views.push((name.to_string(), view));
    }
    let data = safetensors::serialize(views, Some(md)).map_err(|e| err(path, e))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(path, e))?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, data).map_err(|e| err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, e))
}

/// The weights of a checkpoint written by [`save`] by any configuration (to fine-tune from):
/// `params` and `ema`; the optimiser moments are not read.
#[derive(Debug)]
pub struct Weights {
    pub params: Vec<f32>,
    pub ema: Vec<f32>,
}

/// A checkpoint file's bytes and its safetensors metadata.
type RawCheckpoint = (Vec<u8>, HashMap<String, String>);

/// The file's bytes and metadata if it is a file written by [`save`], `None` if it is another
/// safetensors file (or not one at all).
fn read_checkpoint(path: &Path) -> Result<Option<RawCheckpoint>, TrainError> {
    let bytes = std::fs::read(path).map_err(|e| err(path, e))?;
    let md = match SafeTensors::read_metadata(&bytes) {
        Ok((_, header)) => header.metadata().clone().unwrap_or_default(),
        Err(_) => return Ok(None),
    };
    if md.get("format").map(String::as_str) != Some(FORMAT_NAME) {
        return Ok(None);
    }
    Ok(Some((bytes, md)))
}

/// The weights of a checkpoint written by [`save`] by any configuration (shapes are the caller's
/// to check); `None` if `path` is not such a checkpoint (e.g. a model file), read once.
pub fn load_weights(path: &Path) -> Result<Option<Weights>, TrainError> {
    let Some((bytes, _)) = read_checkpoint(path)? else {
        return Ok(None);
    };
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(path, e))?;
    Ok(Some(Weights {
        params: read_f32(path, &st, "params")?,
        ema: read_f32(path, &st, "ema")?,
    }))
}

fn read_f32(path: &Path, st: &SafeTensors<'_>, name: &str) -> Result<Vec<f32>, TrainError> {
    let v = st
        .tensor(name)
        .map_err(|_| err(path, format!("lacks tensor `{name}`")))?;
    if v.dtype() != Dtype::F32 {
        return Err(err(path, format!("tensor `{name}` is not F32")));
    }
    Ok(v.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Reads a checkpoint written by [`save`] for the same configuration.
pub fn load(path: &Path, config: &TrainConfig) -> Result<(RunState, Tensors), TrainError> {
    let (bytes, md) =
        read_checkpoint(path)?.ok_or_else(|| err(path, format!("not a {FORMAT_NAME} file")))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(path, e))?;
    let want = config_key(config).map_err(|e| err(path, e))?;
    if md.get("config") != Some(&want) {
        return Err(err(
            path,
            "it was written by a run with a different training configuration (compare its `config` metadata); delete it or pass the same settings",
        ));
    }
    let state: RunState = serde_json::from_str(md.get("state").map(String::as_str).unwrap_or(""))
        .map_err(|e| err(path, format!("metadata `state`: {e}")))?;
    let read = |name: &str| read_f32(path, &st, name);
    let t = Tensors {
        params: read("params")?,
        ema: read("ema")?,
        best_val: read("best_val")?,
        best_score: read("best_score")?,
        adam_m: read("adam_m")?,
        adam_v: read("adam_v")?,
    };
    Ok((state, t))
}
