//! The Donut scenario file (TOML): the inference-time constraints of both experiments.

use serde::{Deserialize, Serialize};

use super::geometry::BoxUnion;
use super::joint::PathPotential;

/// The shipped default scenario, `sim/scenarios/donut.toml`.
pub const DEFAULT_SCENARIO: &str = include_str!("../../scenarios/donut.toml");

/// Constrained-generation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstrainedScenario {
    /// The feasible set, a union of boxes (unseen by the planner).
    pub feasible: BoxUnion,
}

/// Both Donut experiments' constraints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DonutScenario {
    pub constrained: ConstrainedScenario,
    pub joint: PathPotential,
}

/// Errors of reading a scenario file.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read scenario file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid scenario {path}: {source}")]
    Parse {
        path: String,
        source: toml::de::Error,
    },
    #[error("invalid scenario {path}: `{field}` {reason}")]
    Invalid {
        path: String,
        field: &'static str,
        reason: String,
    },
}

impl DonutScenario {
    /// Parses and validates a scenario; `path` only names it in errors.
    pub fn parse(text: &str, path: &str) -> Result<Self, ScenarioError> {
        let s: DonutScenario = toml::from_str(text).map_err(|source| ScenarioError::Parse {
            path: path.into(),
            source,
        })?;
        let invalid = |field, reason: String| {
            Err(ScenarioError::Invalid {
                path: path.into(),
                field,
                reason,
            })
        };
        if s.constrained.feasible.0.is_empty() {
            return invalid("constrained.feasible", "needs at least one box".into());
        }
        for f in &s.constrained.feasible.0 {
            if !(0..2).all(|d| f.lo[d].is_finite() && f.hi[d].is_finite() && f.lo[d] < f.hi[d]) {
                return invalid(
                    "constrained.feasible",
                    format!("needs finite lo < hi, got lo {:?} hi {:?}", f.lo, f.hi),
                );
            }
        }
        if !(s.joint.lambda.is_finite() && s.joint.lambda > 0.0) {
            return invalid(
                "joint.lambda",
                format!("must be a positive number, got {}", s.joint.lambda),
            );
        }
        for o in &s.joint.obstacles {
            if !(o.radius.is_finite() && o.radius > 0.0 && o.center.iter().all(|c| c.is_finite())) {
                return invalid(
                    "joint.obstacles",
                    format!("needs finite centres and positive radii, got {o:?}"),
                );
            }
        }
        Ok(s)
    }

    pub fn load(path: &std::path::Path) -> Result<Self, ScenarioError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: name.clone(),
            source,
        })?;
        Self::parse(&text, &name)
    }

    pub fn default_scenario() -> Self {
        Self::parse(DEFAULT_SCENARIO, "sim/scenarios/donut.toml")
            .unwrap_or_else(|e| unreachable!("the shipped scenario is valid: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_scenario_parses() {
        let s = DonutScenario::default_scenario();
        assert_eq!(s.joint.obstacles.len(), 4);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_rejected_by_name() {
        let bad = DEFAULT_SCENARIO.replace("lambda = 1.0", "lambda = 1.0\ntemperature = 2");
        let e = DonutScenario::parse(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("temperature"), "{e}");
        let bad = DEFAULT_SCENARIO.replace("lambda = 1.0", "lambda = -1.0");
        let e = DonutScenario::parse(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("joint.lambda"), "{e}");
    }
}
