//! The demonstration dataset file: safetensors with `cond` (n × 10, f32: obs_{t−1}, obs_t, goal)
//! and `x` (n × 64, f32: the next 32 actions, a_t interleaved as (ux, uy)), raw units. The
//! `__metadata__` holds `maze`, `config` (the [`DemoConfig`] as JSON) and `stats`.
//!
//! Or one long D4RL-style run ([`save_run`], [`load_run`]; the training windows are cut from it
//! by [`crate::run::windows`]).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::demos::{COND_DIM, DemoConfig, DemoData};
use crate::error::MazeError;
use crate::filter::X_DIM;
use crate::run::{Run, RunConfig, RunStats};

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

/// Value of the metadata key `format` of a run file ([`save_run`]).
pub const RUN_FORMAT: &str = "jm2d-maze-run";

/// What a data set file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// Windows already cut (`cond` n×10, `x` n×64; [`save`]).
    Windows,
    /// One long D4RL-style run ([`save_run`]).
    Run,
}

/// Which kind of data set `path` is (from its metadata key `format`).
pub fn file_kind(path: &Path) -> Result<FileKind, MazeError> {
    let buf =
        std::fs::read(path).map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))?;
    let (_, meta) = SafeTensors::read_metadata(&buf)
        .map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))?;
    let info = meta.metadata().clone().unwrap_or_default();
    Ok(match info.get("format").map(String::as_str) {
        Some(RUN_FORMAT) => FileKind::Run,
        _ => FileKind::Windows,
    })
}

/// Writes a D4RL-style run: tensors `qpos`, `qvel`, `actions`, `goals` (n × 2, f32, m, m/s,
/// [−1, 1], m) and `terminals` (n, u8); metadata `format` = [`RUN_FORMAT`], `maze`, `config`
/// (the [`RunConfig`] as JSON: seed and size), `stats` (the [`RunStats`]).
pub fn save_run(path: &Path, maze: &str, config: &RunConfig, run: &Run) -> Result<(), MazeError> {
    run.validate()?;
    let n = run.len();
    let err = |e: safetensors::SafeTensorError| MazeError::Other(format!("safetensors: {e}"));
    let bufs = [
        ("qpos", bytes(&run.qpos)),
        ("qvel", bytes(&run.qvel)),
        ("actions", bytes(&run.actions)),
        ("goals", bytes(&run.goals)),
    ];
    let mut tensors = Vec::new();
    for (name, b) in &bufs {
        tensors.push((
            *name,
            TensorView::new(Dtype::F32, vec![n, 2], b).map_err(err)?,
        ));
    }
    tensors.push((
        "terminals",
        TensorView::new(Dtype::U8, vec![n], &run.terminals).map_err(err)?,
    ));
    let json = |v: serde_json::Result<String>| v.map_err(|e| MazeError::Other(e.to_string()));
    let meta = HashMap::from([
        ("format".to_string(), RUN_FORMAT.to_string()),
        ("maze".to_string(), maze.to_string()),
        ("config".to_string(), json(serde_json::to_string(config))?),
        (
            "stats".to_string(),
            json(serde_json::to_string(&run.stats))?,
        ),
    ]);
    let buf = safetensors::serialize(tensors, Some(meta)).map_err(err)?;
    std::fs::write(path, buf).map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))
}

/// Reads a run file: (maze name, generator settings, run).
pub fn load_run(path: &Path) -> Result<(String, RunConfig, Run), MazeError> {
    let buf =
        std::fs::read(path).map_err(|e| MazeError::Other(format!("{}: {e}", path.display())))?;
    let err =
        |e: safetensors::SafeTensorError| MazeError::Other(format!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&buf).map_err(err)?;
    let (_, meta) = SafeTensors::read_metadata(&buf).map_err(err)?;
    let info = meta.metadata().clone().unwrap_or_default();
    let get = |key: &str| {
        info.get(key).ok_or_else(|| {
            MazeError::Other(format!("{}: metadata key `{key}` missing", path.display()))
        })
    };
    if get("format")? != RUN_FORMAT {
        return Err(MazeError::Other(format!(
            "{}: metadata `format` is not {RUN_FORMAT:?}",
            path.display()
        )));
    }
    let bad = |key: &str, e: serde_json::Error| {
        MazeError::Other(format!("{}: metadata `{key}`: {e}", path.display()))
    };
    let config: RunConfig = serde_json::from_str(get("config")?).map_err(|e| bad("config", e))?;
    let stats: RunStats = serde_json::from_str(get("stats")?).map_err(|e| bad("stats", e))?;
    let n = st
        .tensor("terminals")
        .map_err(err)?
        .shape()
        .first()
        .copied()
        .unwrap_or(0);
    let read = |name: &str| -> Result<Vec<f32>, MazeError> {
        let t = st.tensor(name).map_err(err)?;
        if t.dtype() != Dtype::F32 || t.shape() != [n, 2] {
            return Err(MazeError::Other(format!(
                "{}: tensor `{name}` must be f32 [{n}, 2], got {:?} {:?}",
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
    let term = st.tensor("terminals").map_err(err)?;
    if term.dtype() != Dtype::U8 || term.shape().len() != 1 {
        return Err(MazeError::Other(format!(
            "{}: tensor `terminals` must be u8 [n]",
            path.display()
        )));
    }
    let run = Run {
        qpos: read("qpos")?,
        qvel: read("qvel")?,
        actions: read("actions")?,
        goals: read("goals")?,
        terminals: term.data().to_vec(),
        stats,
    };
    run.validate()?;
    Ok((get("maze")?.clone(), config, run))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::Maze;
    use crate::run::generate_run;

    #[test]
    fn a_run_file_round_trips_with_its_seed_and_size() {
        let m = match Maze::builtin("large") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        let cfg = RunConfig {
            steps: 2_000,
            seed: 7,
            ..RunConfig::default()
        };
        let run = generate_run(&m, &cfg).expect("run");
        let dir = std::env::temp_dir().join(format!("jm2d-maze-run-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("run.safetensors");
        save_run(&path, &m.name, &cfg, &run).expect("save");
        assert_eq!(file_kind(&path), Ok(FileKind::Run));
        let (maze, cfg2, run2) = load_run(&path).expect("load");
        assert_eq!((maze.as_str(), &cfg2, &run2), ("large", &cfg, &run));
        assert_eq!((cfg2.seed, cfg2.steps, run2.stats.steps), (7, 2_000, 2_000));
        // The windows format is not a run.
        assert!(load(&path).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
