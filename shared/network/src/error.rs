//! Typed errors of the network crate: every variant names the offending field, tensor or limit.

use std::path::PathBuf;

use thiserror::Error;

/// An architecture that cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ArchError {
    #[error("architecture `{field}` = {value} is outside the allowed range [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: usize,
        min: usize,
        max: usize,
    },
    #[error("architecture `{field}` = {value} must be even")]
    Odd { field: &'static str, value: usize },
    #[error("architecture `{field}` = {value} must be odd")]
    Even { field: &'static str, value: usize },
    #[error("architecture `{field}` = {value} must be a multiple of {of} ({why})")]
    NotMultiple {
        field: &'static str,
        value: usize,
        of: usize,
        why: &'static str,
    },
    #[error("architecture `{field}` = {value} is outside the allowed range [{min}, {max}]")]
    OutOfRangeSigned {
        field: &'static str,
        value: i64,
        min: i64,
        max: i64,
    },
    #[error("architecture `{field}` lists {value} twice")]
    Repeated { field: &'static str, value: usize },
}

/// Min-max normalisation statistics that cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum NormError {
    #[error("normalisation `{field}` has {got} entries, expected {expected}")]
    Length {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("normalisation `{field}` holds a non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    #[error("normalisation `{field}`: min {min} > max {max} at index {index}")]
    Inverted {
        field: &'static str,
        index: usize,
        min: f32,
        max: f32,
    },
    #[error("`{field}` has {got} values, not a whole number of rows of width {width}")]
    Rows {
        field: &'static str,
        width: usize,
        got: usize,
    },
}

/// Failure to read a model file.
#[derive(Debug, Error)]
pub enum LoadError {
    #[error("cannot read model file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("model file is not valid safetensors: {0}")]
    Format(String),
    #[error("model file has no `__metadata__` entry `{key}`")]
    MissingMetadata { key: &'static str },
    #[error("model metadata `{key}` is invalid: {reason}")]
    BadMetadata { key: &'static str, reason: String },
    #[error("model file lacks tensor `{name}`")]
    MissingTensor { name: String },
    #[error("model file has unexpected tensor `{name}` (not part of the declared architecture)")]
    UnexpectedTensor { name: String },
    #[error("tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("tensor `{name}` has dtype {got}, expected F32 or F64")]
    Dtype { name: String, got: String },
    #[error("tensor `{name}` holds a non-finite value at flat index {index}")]
    NonFinite { name: String, index: usize },
    #[error("model architecture invalid: {0}")]
    Arch(#[from] ArchError),
    #[error("model normalisation invalid: {0}")]
    Norm(#[from] NormError),
}

/// Failure to write a model file.
#[derive(Debug, Error)]
pub enum SaveError {
    #[error("cannot write model file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot serialise model: {0}")]
    Format(String),
}
