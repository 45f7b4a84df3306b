//! The demonstration dataset file: safetensors with `cond` (n × 10, f32: obs_{t−1}, obs_t, goal)
//! and `x` (n × 64, f32: the next 32 actions, a_t interleaved as (ux, uy)), raw units. The
//! `__metadata__` holds `maze`, `config` (the [`DemoConfig`] as JSON) and `stats`.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::demos::{COND_DIM, DemoConfig, DemoData};
use crate::error::MazeError;
use crate::filter::X_DIM;

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|f| f.to_le_bytes()).collect()
}

/// Writes `data` to `path`.
pub fn save(
    path: &Path,
    maze: &str,
    config: &DemoConfig,
    data: &DemoData,
) -> Result<(), MazeError> {
    let n = data.len();
    let (cb, xb) = (bytes(&data.cond), bytes(&data.x));
    let err = |e: safetensors::SafeTensorError| MazeError::Other(format!("safetensors: {e}"));
    let tensors = vec![
        (
            "cond",
            TensorView::new(Dtype::F32, vec![n, COND_DIM], &cb).map_err(err)?,
        ),
        (
            "x",
            TensorView::new(Dtype::F32, vec![n, X_DIM], &xb).map_err(err)?,
        ),
    ];
    let json = |v: serde_json::Result<String>| v.map_err(|e| MazeError::Other(e.to_string()));
    let meta = HashMap::from([
        ("maze".to_string(), maze.to_string()),
        ("config".to_string(), json(serde_json::to_string(config))?),
        (
            "stats".to_string(),
            json(serde_json::to_string(&data.stats))?,
        ),
    ]);
    let buf = safetensors::serialize(tensors, Some(meta)).map_err(err)?;
    std::fs::write(path, buf).map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))
}

/// Reads a dataset file: (maze name, rows).
pub fn load(path: &Path) -> Result<(String, DemoData), MazeError> {
    let buf =
        std::fs::read(path).map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))?;
    let err =
        |e: safetensors::SafeTensorError| MazeError::Other(format!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&buf).map_err(err)?;
    let read = |name: &str, width: usize| -> Result<Vec<f32>, MazeError> {
        let t = st.tensor(name).map_err(err)?;
        if t.dtype() != Dtype::F32 || t.shape().len() != 2 || t.shape()[1] != width {
            return Err(MazeError::Other(format!(
                "{}: tensor `{name}` must be f32 [n, {width}], got {:?} {:?}",
                path.display(),
                t.dtype(),
                t.shape()
            )));
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    };
    let cond = read("cond", COND_DIM)?;
    let x = read("x", X_DIM)?;
    if cond.len() / COND_DIM != x.len() / X_DIM {
        return Err(MazeError::Other(format!(
            "{}: `cond` and `x` have different row counts",
            path.display()
        )));
    }
    let (_, meta) = SafeTensors::read_metadata(&buf).map_err(err)?;
    let info = meta.metadata().clone().unwrap_or_default();
    let maze = info.get("maze").cloned().unwrap_or_default();
    let stats = info
        .get("stats")
        .and_then(|s| serde_json::from_str(s).ok())
        .unwrap_or_default();
    Ok((maze, DemoData { cond, x, stats }))
}
