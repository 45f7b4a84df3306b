//! Demonstration sets: how many demonstrations per mode, from which expert seed, in which
//! [`ExpertStyle`] — a TOML file (`sim/scenarios/avoiding/demos/*.toml`), so that one training
//! run can mix the data of several styles (e.g. the shipped direct demonstrations plus a share of
//! late-decision ones) and the mix is recorded by name.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use thiserror::Error;

use crate::env::EnvError;
use crate::expert::{Demo, ExpertStyle, StyleError, demonstrations_styled};

/// One set of demonstrations: `per_mode` of each of the 24 modes, drawn by the expert in `style`
/// from the ChaCha8 stream of `seed` (the same seed and style give the same demonstrations as
/// `avoiding demos --seed` with the style's flags).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSet {
    /// Demonstrations per mode (≥ 1).
    pub per_mode: usize,
    /// Seed of the expert's random choices.
    pub seed: u64,
    /// How the expert draws its paths.
    pub style: ExpertStyle,
}

/// Why a demonstration set could not be loaded or drawn. Each message names the file and states
/// its cause in full (the cause is a field, not an error `source`, so a report does not repeat it).
#[derive(Debug, Error)]
pub enum DemoSetError {
    #[error("reading the demonstration set {}: {cause}", path.display())]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("parsing the demonstration set {}: {cause}", path.display())]
    Parse {
        path: PathBuf,
        cause: Box<toml::de::Error>,
    },
    #[error("demonstration set {}: `per_mode` must be at least 1, got 0", path.display())]
    NoDemos { path: PathBuf },
    #[error("demonstration set {}: style.{cause}", path.display())]
    Style { path: PathBuf, cause: StyleError },
    #[error("drawing the demonstration set {}: {cause}", path.display())]
    Expert { path: PathBuf, cause: EnvError },
}

impl DemoSet {
    /// Reads and checks a set from a TOML file (unknown keys are refused).
    pub fn load(path: &Path) -> Result<Self, DemoSetError> {
        let text = std::fs::read_to_string(path).map_err(|cause| DemoSetError::Read {
            path: path.to_path_buf(),
            cause,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks a set's TOML text; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, DemoSetError> {
        let set: Self = toml::from_str(text).map_err(|e| DemoSetError::Parse {
            path: path.to_path_buf(),
            cause: Box::new(e),
        })?;
        if set.per_mode == 0 {
            return Err(DemoSetError::NoDemos {
                path: path.to_path_buf(),
            });
        }
        set.style.validate().map_err(|cause| DemoSetError::Style {
            path: path.to_path_buf(),
            cause,
        })?;
        Ok(set)
    }

    /// The set's 24 × `per_mode` demonstrations; `path` only names it in errors.
    pub fn demonstrations(&self, path: &Path) -> Result<Vec<Demo>, DemoSetError> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed);
        demonstrations_styled(self.per_mode, &self.style, &mut rng).map_err(|cause| {
            DemoSetError::Expert {
                path: path.to_path_buf(),
                cause,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::PassDensity;

    fn shipped(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("demos")
            .join(name)
    }

    /// The shipped late-decision set is the data of `models/avoiding-late-decisions.safetensors`
    /// (its training log: 44 945 windows), so a mix with it adds exactly that planner's data.
    #[test]
    fn the_shipped_late_decision_set_is_that_planners_data() {
        let path = shipped("late-decisions.toml");
        let set = DemoSet::load(&path).expect("the shipped file loads");
        assert_eq!(set.per_mode, 20);
        assert_eq!(set.seed, 0);
        assert_eq!(set.style.passes, PassDensity::UniformFirst);
        assert_eq!(set.style.late_levels, 3);
        let demos = set.demonstrations(&path).expect("in bounds");
        assert_eq!(demos.len(), 480);
        let windows = crate::kde::demo_windows(&demos, 1).len() / crate::plan::X_DIM;
        assert_eq!(windows, 44_945);
    }

    #[test]
    fn unknown_keys_and_out_of_range_fields_are_refused_by_name() {
        let p = Path::new("mix.toml");
        let ok = "per_mode = 2\nseed = 1\n[style]\npasses = \"near_centre\"\nlate_share = 0.5\nlate_levels = 3\n";
        let set = DemoSet::parse(ok, p).expect("valid");
        assert_eq!(
            set.style.late_from, 1,
            "late_from defaults to the first level"
        );
        assert_eq!(set.style.delay_share, 0.0);

        let typo = ok.replace("late_share", "late_shares");
        let e = DemoSet::parse(&typo, p).expect_err("unknown key");
        assert!(e.to_string().contains("late_shares"), "{e}");

        let share = ok.replace("late_share = 0.5", "late_share = 1.5");
        let e = DemoSet::parse(&share, p).expect_err("share above 1");
        assert_eq!(
            e.to_string(),
            "demonstration set mix.toml: style.`late_share` must be in [0, 1], got 1.5"
        );

        let from = format!("{ok}late_from = 4\n");
        let e = DemoSet::parse(&from, p).expect_err("late_from above late_levels");
        assert!(
            e.to_string()
                .contains("`late_from` must be in 1..=`late_levels` (3), got 4"),
            "{e}"
        );

        let none = ok.replace("per_mode = 2", "per_mode = 0");
        let e = DemoSet::parse(&none, p).expect_err("no demonstrations");
        assert!(
            e.to_string().contains("`per_mode` must be at least 1"),
            "{e}"
        );
    }

    #[test]
    fn the_same_set_draws_the_same_demonstrations() {
        let p = Path::new("a.toml");
        let text = "per_mode = 1\nseed = 7\n[style]\npasses = \"uniform\"\nlate_share = 0.5\nlate_levels = 2\ndelay_share = 0.5\n";
        let set = DemoSet::parse(text, p).expect("valid");
        let a = set.demonstrations(p).expect("in bounds");
        let b = set.demonstrations(p).expect("in bounds");
        assert_eq!(a.len(), 24);
        assert!(a.iter().zip(&b).all(|(x, y)| x.actions == y.actions));
    }
}
