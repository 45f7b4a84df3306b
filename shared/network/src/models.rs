//! Where the shipped default models live, so binaries find them without flags.

use std::path::{Path, PathBuf};

/// Environment variable naming a directory that overrides the shipped `models/` directory.
pub const MODELS_DIR_ENV: &str = "JM2D_MODELS";

/// Candidate locations of the shipped model `name` (e.g. `"donut"` → `donut.safetensors`), in
/// lookup order: `$JM2D_MODELS/`, `./models/`, and the workspace's `models/` directory as of
/// the build (so `cargo run` from anywhere in the checkout finds it).
pub fn candidates(name: &str) -> Vec<PathBuf> {
    let file = format!("{name}.safetensors");
    let mut out = Vec::new();
    if let Some(dir) = std::env::var_os(MODELS_DIR_ENV) {
        out.push(Path::new(&dir).join(&file));
    }
    out.push(Path::new("models").join(&file));
    out.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(&file),
    );
    out
}

/// The first existing candidate of [`candidates`], or `None` (the caller reports the list).
pub fn default_path(name: &str) -> Option<PathBuf> {
    candidates(name).into_iter().find(|p| p.is_file())
}
