//! Typed errors of the PointMaze scenario. Each names the field (or file position) and the limit.

use thiserror::Error;

/// A scenario file (or layout) that cannot be used. Positions are 1-based.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LayoutError {
    /// The TOML itself does not parse, or has unknown / missing keys.
    #[error("scenario file is not valid TOML for a maze ({line_col}): {message}")]
    Toml { line_col: String, message: String },
    #[error("the layout has no rows")]
    Empty,
    /// A character other than `#`, `O` or `G`.
    #[error(
        "line {line}, column {column} (layout row {row}, column {col}): unexpected character {ch:?}; allowed are '#' (wall), 'O' (free), 'G' (goal)"
    )]
    BadChar {
        line: usize,
        column: usize,
        row: usize,
        col: usize,
        ch: char,
    },
    /// Rows of different widths.
    #[error(
        "line {line}, column {column} (layout row {row}): row has {got} cells, expected {expected} like row 1"
    )]
    RaggedRow {
        line: usize,
        column: usize,
        row: usize,
        expected: usize,
        got: usize,
    },
    /// The border must be walls so the agent stays enclosed.
    #[error(
        "line {line}, column {column} (layout row {row}, column {col}): border cell must be a wall '#'"
    )]
    OpenBorder {
        line: usize,
        column: usize,
        row: usize,
        col: usize,
    },
    /// More than one goal cell.
    #[error(
        "line {line}, column {column} (layout row {row}, column {col}): second goal 'G' (at most one allowed)"
    )]
    SecondGoal {
        line: usize,
        column: usize,
        row: usize,
        col: usize,
    },
    #[error("the layout has no goal cell 'G'")]
    NoGoal,
    /// A free cell that cannot be reached from the goal.
    #[error(
        "line {line}, column {column} (layout row {row}, column {col}): free cell is not connected to the goal"
    )]
    Disconnected {
        line: usize,
        column: usize,
        row: usize,
        col: usize,
    },
    #[error("`{field}` = {value} is outside [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("could not read scenario file {path}: {message}")]
    Io { path: String, message: String },
}

/// Misuse of the simulator, the safety filter or the controller (bad arguments, not infeasibility).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MazeError {
    #[error("`{field}` = {value} is outside [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("`{field}` has length {got}, expected {expected}")]
    Length {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("`{field}` holds a non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    /// A planner trained on another maze layout than the one requested.
    #[error(
        "the planner was trained on the `{trained}` maze layout, but this run uses `{requested}`; make a planner for it with `jm2d-sim maze demos --maze {requested}` then `jm2d-sim train maze --maze {requested}` and pass it with --model"
    )]
    PlannerMaze { trained: String, requested: String },
    #[error("{0}")]
    Other(String),
}

/// Checks `value` ∈ [min, max] and finite.
pub fn check_range(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), MazeError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(MazeError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    }
}
