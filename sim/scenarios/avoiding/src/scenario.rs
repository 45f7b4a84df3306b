//! Test-time constraint scenarios loaded from TOML files (one file per scenario, so a user can add
//! one without code). Format:
//!
//! ```toml
//! name = "top_left"                 # identifier used in tables and JSON
//! description = "…"                 # optional
//! [[half_plane]]                    # violated where y − m·x ≥ d above the line p1–p2
//! p1 = [0.8, -0.5]
//! p2 = [0.4, 0.5]
//! [[circle]]                        # violated strictly inside
//! x = 0.4
//! y = 0.08
//! r = 0.08
//! ```
//! Unknown keys are rejected; every error names the key (e.g. `circle[1].r`).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use crate::geometry::{Circle, Constraint, HalfPlane};

/// Why a scenario file was refused.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("cannot read scenario file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// TOML syntax, a missing or unknown key, or a value of the wrong type (toml names the key).
    #[error("scenario file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    /// A well-formed value that makes no geometric sense.
    #[error("scenario file {path}: `{key}` {reason}")]
    Invalid {
        path: PathBuf,
        key: String,
        reason: String,
    },
    #[error(
        "unknown built-in scenario `{0}` (expected one of top_left, top_right, both, cluttered, eight_circles)"
    )]
    UnknownBuiltin(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    half_plane: Vec<HalfPlane>,
    #[serde(default)]
    circle: Vec<Circle>,
}

/// A test-time constraint set (serialisable, so it can travel in a service request's context).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub constraints: Vec<Constraint>,
}

/// The four scenarios of Table 2, in table order.
pub const BUILTIN: [&str; 4] = ["top_left", "top_right", "both", "cluttered"];
/// Further shipped scenarios (not in Table 2): this project's earlier Cluttered stand-in.
pub const EXTRA: [&str; 1] = ["eight_circles"];

/// Directory of the shipped scenario files.
pub fn builtin_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios")
}

impl Scenario {
    /// Parses scenario TOML text; `path` only labels errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ScenarioError> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let invalid = |key: String, reason: &str| ScenarioError::Invalid {
            path: path.to_path_buf(),
            key,
            reason: reason.to_string(),
        };
        if file.name.trim().is_empty() {
            return Err(invalid("name".into(), "must not be empty"));
        }
        let mut constraints = Vec::new();
        for (i, h) in file.half_plane.iter().enumerate() {
            if h.p1.iter().chain(&h.p2).any(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("half_plane[{i}]"),
                    "holds a non-finite value",
                ));
            }
            if (h.p2[0] - h.p1[0]).abs() < 1e-9 {
                return Err(invalid(
                    format!("half_plane[{i}].p2"),
                    "must differ from p1 in x (a vertical line has no y − m·x ≥ d form)",
                ));
            }
            constraints.push(Constraint::HalfPlane(*h));
        }
        for (i, c) in file.circle.iter().enumerate() {
            if ![c.x, c.y, c.r].iter().all(|v| v.is_finite()) {
                return Err(invalid(format!("circle[{i}]"), "holds a non-finite value"));
            }
            if c.r <= 0.0 {
                return Err(invalid(format!("circle[{i}].r"), "must be > 0"));
            }
        }
        constraints.extend(file.circle.iter().map(|c| Constraint::Circle(*c)));
        Ok(Self {
            name: file.name,
            description: file.description,
            constraints,
        })
    }

    /// Loads a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Loads one of the shipped scenarios by name (see [`BUILTIN`]).
    pub fn builtin(name: &str) -> Result<Self, ScenarioError> {
        if !BUILTIN.contains(&name) && !EXTRA.contains(&name) {
            return Err(ScenarioError::UnknownBuiltin(name.to_string()));
        }
        Self::load(&builtin_dir().join(format!("{name}.toml")))
    }

    /// A scenario without constraints (the unconstrained planner check).
    pub fn unconstrained() -> Self {
        Self {
            name: "none".into(),
            description: "no test-time constraint".into(),
            constraints: vec![],
        }
    }

    /// Whether point `p` (current xy) violates any constraint.
    pub fn violated(&self, p: [f64; 2]) -> bool {
        self.constraints.iter().any(|c| c.violated(p))
    }

    /// Whether no point of `path` (current xy, m) violates a constraint: the path would be safe here.
    pub fn admits(&self, path: &[[f64; 2]]) -> bool {
        path.iter().all(|p| !self.violated(*p))
    }
}

/// For each Table 2 scenario (table order), the share of `total` rollouts whose path is among
/// `paths` and admitted there ([`Scenario::admits`]): how much of a path distribution an exact
/// reweighting could keep per scenario. `paths` are the rollouts that count (e.g. the successful
/// ones); `total` ≥ `paths.len()` is the denominator (0 gives shares of 0).
pub fn admitted_shares(
    paths: &[&[[f64; 2]]],
    total: usize,
) -> Result<Vec<(String, f64)>, ScenarioError> {
    BUILTIN
        .iter()
        .map(|name| {
            let s = Scenario::builtin(name)?;
            let kept = paths.iter().filter(|p| s.admits(p)).count();
            Ok((name.to_string(), kept as f64 / total.max(1) as f64))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        Scenario::parse(text, Path::new("t.toml"))
            .expect_err("must be refused")
            .to_string()
    }

    #[test]
    fn builtins_load() {
        for name in BUILTIN.into_iter().chain(EXTRA) {
            let s = Scenario::builtin(name).expect("shipped scenario loads");
            assert_eq!(s.name, name);
            assert!(!s.constraints.is_empty());
        }
    }

    #[test]
    fn both_admits_a_path_round_its_disc_and_not_one_through_it() {
        let both = Scenario::builtin("both").expect("shipped");
        let line =
            |x: f64| -> Vec<[f64; 2]> { (0..60).map(|i| [x, -0.28 + 0.01 * i as f64]).collect() };
        // The disc (0.5, −0.09) r 0.08 blocks x = 0.5; x = 0.40 clears it and stays inside
        // both half-planes up to y = 0.31.
        assert!(!both.admits(&line(0.5)));
        assert!(both.admits(&line(0.40)));
        let (through, round) = (line(0.5), line(0.40));
        let shares = admitted_shares(&[&through, &round], 2).expect("shipped");
        let both_share = shares.iter().find(|(n, _)| n == "both").expect("in table");
        assert!((both_share.1 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn malformed_files_name_the_key() {
        assert!(
            err("name = \"a\"\n[[circle]]\nx = 0.1\ny = 0.2\nr = -1.0\n").contains("circle[0].r")
        );
        assert!(err("name = \"a\"\n[[circle]]\nx = 0.1\ny = 0.2\n").contains("`r`"));
        assert!(err("name = \"a\"\nradius = 3\n").contains("radius"));
        assert!(
            err("name = \"a\"\n[[half_plane]]\np1 = [0.1, 0.0]\np2 = [0.1, 1.0]\n")
                .contains("half_plane[0].p2")
        );
        assert!(err("name = \"a\"\n[[circle]]\nx = \"left\"\ny = 0.2\nr = 0.1\n").contains("x"));
        assert!(err("[[circle]]\nx = 0.1\ny = 0.2\nr = 0.1\n").contains("name"));
    }
}
