//! # jm2d-maze: PointMaze (D4RL maze2d) for JM2D
//!
//! - [`layout`]: mazes from scenario files (TOML layout strings), with positioned errors;
//! - [`dynamics`]: the D4RL point mass; [`geometry`]: padded walls and swept collision tests;
//! - [`backup`]: the RTD/RAIL backup maneuver and its conservative reachable-set check;
//! - [`run`]: the D4RL maze2d generator (one long waypoint-controller run) and its training windows;
//! - [`plan_layout`]: the planner's condition layouts and the maze a planner was trained on;
//! - [`restart`]: the backup stored once the previous one has run out (the release's restart);
//! - [`filter`]: the safety filter as JM2D's model-based module ([`jm2d_shared::Potential`]);
//! - [`trajopt`]: RAIL's backup as the release finds it, a local trajectory optimisation from k = 0;
//! - [`context`]: the filter as plain data for an evaluator process.

pub mod backup;
pub mod context;
pub mod controller;
pub mod dataset;
pub mod demos;
pub mod dynamics;
pub mod error;
pub mod experiment;
pub mod filter;
pub mod geometry;
pub mod layout;
pub mod methods;
pub mod plan_layout;
pub mod restart;
pub mod routes;
pub mod run;
pub mod trajopt;

pub use backup::{Backup, BackupTracker, BackupVariant, KBox};
pub use dynamics::State;
pub use error::{LayoutError, MazeError};
pub use filter::{ActionScale, Affine, FilterConfig, MazePotential, SafetyFilter};
pub use geometry::Walls;
pub use layout::Maze;
pub use plan_layout::PlanLayout;
