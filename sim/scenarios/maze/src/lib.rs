//! # jm2d-maze: PointMaze (D4RL maze2d) for JM2D
//!
//! - [`layout`]: mazes from scenario files (TOML layout strings), with positioned errors;
//! - [`dynamics`]: the D4RL point mass; [`geometry`]: padded walls and swept collision tests;
//! - [`backup`]: the RTD/RAIL backup maneuver and its conservative reachable-set check;
//! - [`filter`]: the safety filter as JM2D's model-based module ([`jm2d_shared::Potential`]).

pub mod backup;
pub mod dynamics;
pub mod error;
pub mod filter;
pub mod geometry;
pub mod layout;

pub use backup::{Backup, BackupTracker, BackupVariant};
pub use dynamics::State;
pub use error::{LayoutError, MazeError};
pub use filter::{ActionScale, FilterConfig, MazePotential, SafetyFilter};
pub use geometry::Walls;
pub use layout::Maze;
