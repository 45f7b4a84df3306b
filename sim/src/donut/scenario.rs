//! The Donut scenario files (TOML): one per task, each with the planner's data distribution and the
//! inference-time constraint. The shipped defaults are the released tasks
//! (`sim/scenarios/donut/constrained.toml`, `joint.toml`); the project's earlier ring-mixture
//! variants are `ring_constrained.toml` and `ring_joint.toml`.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::data::DonutData;
use super::geometry::FeasibleSet;
use super::joint::JointPotential;

/// The shipped constrained scenario and where it lives in the repository.
pub const CONSTRAINED_PATH: &str = "sim/scenarios/donut/constrained.toml";
pub const CONSTRAINED_SCENARIO: &str = include_str!("../../scenarios/donut/constrained.toml");
/// The shipped joint scenario and where it lives in the repository.
pub const JOINT_PATH: &str = "sim/scenarios/donut/joint.toml";
pub const JOINT_SCENARIO: &str = include_str!("../../scenarios/donut/joint.toml");

/// Constrained generation (Fig. 9): the data and the feasible set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstrainedScenario {
    pub data: DonutData,
    pub feasible: FeasibleSet,
}

/// Joint sampling (Fig. 2/3): the data of each of the two points and the model-based module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointScenario {
    pub data: DonutData,
    pub joint: JointPotential,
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

/// A scenario file's semantic checks beyond its schema.
pub trait Checked {
    /// The first bad field and why, if any.
    fn problem(&self) -> Option<(&'static str, String)>;
}

impl Checked for ConstrainedScenario {
    fn problem(&self) -> Option<(&'static str, String)> {
        self.data.check().or_else(|| self.feasible.check())
    }
}

impl Checked for JointScenario {
    fn problem(&self) -> Option<(&'static str, String)> {
        if let Some(p) = self.data.check() {
            return Some(p);
        }
        let j = &self.joint;
        if !(j.lambda.is_finite() && j.lambda > 0.0) {
            return Some((
                "joint.lambda",
                format!("must be a positive number, got {}", j.lambda),
            ));
        }
        if let super::joint::KMap::Polar { radius } = j.k_map
            && !(radius.is_finite() && radius > 0.0)
        {
            return Some((
                "joint.k_map.radius",
                format!("must be positive, got {radius}"),
            ));
        }
        j.obstacles
            .iter()
            .find(|o| {
                !(o.radius.is_finite() && o.radius > 0.0 && o.center.iter().all(|c| c.is_finite()))
            })
            .map(|o| {
                (
                    "joint.obstacles",
                    format!("needs finite centres and positive radii, got {o:?}"),
                )
            })
    }
}

/// Parses and validates a scenario; `path` only names it in errors.
pub fn parse<T: DeserializeOwned + Checked>(text: &str, path: &str) -> Result<T, ScenarioError> {
    let s: T = toml::from_str(text).map_err(|source| ScenarioError::Parse {
        path: path.into(),
        source,
    })?;
    match s.problem() {
        Some((field, reason)) => Err(ScenarioError::Invalid {
            path: path.into(),
            field,
            reason,
        }),
        None => Ok(s),
    }
}

/// Reads, parses and validates a scenario file.
pub fn load<T: DeserializeOwned + Checked>(path: &std::path::Path) -> Result<T, ScenarioError> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
        path: name.clone(),
        source,
    })?;
    parse(&text, &name)
}

impl ConstrainedScenario {
    /// The shipped default (the released task).
    pub fn default_scenario() -> Self {
        parse(CONSTRAINED_SCENARIO, CONSTRAINED_PATH)
            .unwrap_or_else(|e| unreachable!("the shipped scenario is valid: {e}"))
    }
}

impl JointScenario {
    /// The shipped default (the released task).
    pub fn default_scenario() -> Self {
        parse(JOINT_SCENARIO, JOINT_PATH)
            .unwrap_or_else(|e| unreachable!("the shipped scenario is valid: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RING_CONSTRAINED: &str = include_str!("../../scenarios/donut/ring_constrained.toml");
    const RING_JOINT: &str = include_str!("../../scenarios/donut/ring_joint.toml");

    #[test]
    fn shipped_scenarios_parse() {
        let j = JointScenario::default_scenario();
        assert_eq!(j.joint.obstacles.len(), 4);
        assert_eq!(j.joint.lambda, 0.1);
        let c = ConstrainedScenario::default_scenario();
        assert!(!c.feasible.contains([0.0, 0.7]) && c.feasible.contains([0.9, 0.1]));
        let rc: ConstrainedScenario = parse(RING_CONSTRAINED, "ring_constrained.toml").expect("ok");
        assert!(matches!(rc.feasible, FeasibleSet::Boxes(ref boxes) if boxes.len() == 2));
        let rj: JointScenario = parse(RING_JOINT, "ring_joint.toml").expect("ok");
        assert_eq!(rj.joint.lambda, 1.0);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_rejected_by_name() {
        let bad = JOINT_SCENARIO.replace("lambda = 0.1", "lambda = 0.1\ntemperature = 2");
        let e = parse::<JointScenario>(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("temperature"), "{e}");
        let bad = JOINT_SCENARIO.replace("lambda = 0.1", "lambda = -1.0");
        let e = parse::<JointScenario>(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("joint.lambda"), "{e}");
        let bad = CONSTRAINED_SCENARIO.replace("r_max = 1.0", "r_max = 0.5");
        let e = parse::<ConstrainedScenario>(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("data.r_min"), "{e}");
        let bad = CONSTRAINED_SCENARIO.replace("exponent = 4.0", "exponent = 0.5");
        let e = parse::<ConstrainedScenario>(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("feasible.outside_superellipse"), "{e}");
    }
}
