//! Cumulative noise schedules ᾱ and the I-step subsequences the sampler walks.
//!
//! Convention (the sampler's module docs): `alpha` always means the *cumulative* product ᾱ, so that
//! p(x_i | x_0) = N(√ᾱ_i x_0, (1 − ᾱ_i) I), and ᾱ_0 = 1 (clean data).

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, check_nonzero, check_range};

/// How a training schedule's β are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ScheduleKind {
    /// `squaredcos_cap_v2` (Nichol & Dhariwal; the diffusers / Diffusion Policy default):
    /// ᾱ(t) = cos²((t/T + s)/(1 + s)·π/2) with s = 0.008, β capped at 0.999.
    Cosine,
    /// β linearly spaced from `beta_start` to `beta_end` (DDPM; MBD's model-based schedule).
    LinearBeta { beta_start: f64, beta_end: f64 },
}

/// A T-step training schedule: `alpha_bar[t]` = Π_{s ≤ t} (1 − β_s) for t = 0..T−1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoiseSchedule {
    kind: ScheduleKind,
    alpha_bar: Vec<f64>,
}

impl NoiseSchedule {
    /// Builds a `train_steps`-step schedule of the given kind.
    pub fn new(kind: ScheduleKind, train_steps: usize) -> Result<Self, ConfigError> {
        check_nonzero("train_steps", train_steps)?;
        let betas: Vec<f64> = match kind {
            ScheduleKind::Cosine => {
                let f = |t: f64| {
                    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                let n = train_steps as f64;
                (0..train_steps)
                    .map(|i| (1.0 - f((i + 1) as f64 / n) / f(i as f64 / n)).min(0.999))
                    .collect()
            }
            ScheduleKind::LinearBeta {
                beta_start,
                beta_end,
            } => {
                check_range("beta_start", beta_start, 0.0, 0.999)?;
                check_range("beta_end", beta_end, 0.0, 0.999)?;
                if train_steps == 1 {
                    vec![beta_start]
                } else {
                    let step = (beta_end - beta_start) / (train_steps - 1) as f64;
                    (0..train_steps)
                        .map(|i| beta_start + step * i as f64)
                        .collect()
                }
            }
        };
        let mut acc = 1.0;
        let alpha_bar = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Ok(Self { kind, alpha_bar })
    }

    /// The cosine (`squaredcos_cap_v2`) schedule with `train_steps` steps.
    pub fn cosine(train_steps: usize) -> Result<Self, ConfigError> {
        Self::new(ScheduleKind::Cosine, train_steps)
    }

    /// The linear-β schedule with `train_steps` steps.
    pub fn linear_beta(
        train_steps: usize,
        beta_start: f64,
        beta_end: f64,
    ) -> Result<Self, ConfigError> {
        Self::new(
            ScheduleKind::LinearBeta {
                beta_start,
                beta_end,
            },
            train_steps,
        )
    }

    pub fn kind(&self) -> ScheduleKind {
        self.kind
    }

    /// Number of training steps T.
    pub fn train_steps(&self) -> usize {
        self.alpha_bar.len()
    }

    /// ᾱ at training timestep `t` (0-based, t < T).
    pub fn alpha_bar(&self, t: usize) -> f64 {
        self.alpha_bar[t]
    }

    /// The I-step subsequence with "trailing" spacing, t_i = round(i·T/I) − 1 for i = 1..I, so that
    /// step I sits at the noisiest training level and every sampling level is one the model saw.
    pub fn strided(&self, steps: usize) -> Result<SamplingSchedule, ConfigError> {
        check_nonzero("steps", steps)?;
        let t_max = self.train_steps();
        if steps > t_max {
            return Err(ConfigError::OutOfRange {
                field: "steps",
                value: steps as f64,
                min: 1.0,
                max: t_max as f64,
            });
        }
        let mut timesteps = vec![0usize; steps + 1];
        let mut alphas = vec![1.0; steps + 1];
        for i in 1..=steps {
            let t = ((i * t_max) as f64 / steps as f64).round() as usize - 1;
            timesteps[i] = t;
            alphas[i] = self.alpha_bar[t];
        }
        Ok(SamplingSchedule { timesteps, alphas })
    }
}

/// The levels the sampler walks: level i = 1..I has training timestep `timesteps[i]` and
/// cumulative ᾱ `alphas[i]`; level 0 is clean data (ᾱ_0 = 1, its timestep is unused).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplingSchedule {
    timesteps: Vec<usize>,
    alphas: Vec<f64>,
}

impl SamplingSchedule {
    /// A schedule given directly by its levels (index 0 must be ᾱ = 1).
    pub fn from_levels(timesteps: Vec<usize>, alphas: Vec<f64>) -> Result<Self, ConfigError> {
        if timesteps.len() != alphas.len() {
            return Err(ConfigError::DimensionMismatch {
                field: "alphas",
                expected: timesteps.len(),
                got: alphas.len(),
            });
        }
        if alphas.len() < 2 {
            return Err(ConfigError::Zero { field: "steps" });
        }
        check_range("alphas[0]", alphas[0], 1.0, 1.0)?;
        for (i, a) in alphas.iter().enumerate().skip(1) {
            if !(a.is_finite() && *a > 0.0 && *a <= alphas[i - 1]) {
                return Err(ConfigError::OutOfRange {
                    field: "alphas",
                    value: *a,
                    min: f64::MIN_POSITIVE,
                    max: alphas[i - 1],
                });
            }
        }
        Ok(Self { timesteps, alphas })
    }

    /// The model-based (MBD-style) schedule over I levels: β linearly spaced over exactly the
    /// I steps, ᾱ = cumprod(1 − β). There is no training model behind it; timesteps are i − 1.
    pub fn mbd(steps: usize, beta_start: f64, beta_end: f64) -> Result<Self, ConfigError> {
        let train = NoiseSchedule::linear_beta(steps, beta_start, beta_end)?;
        train.strided(steps)
    }

    /// A schedule on the levels of `x` (I levels walked over a planner trained with `x_train_steps`
    /// steps) read off the fixed training schedule `table` (L levels) by noise level: level i ≥ 1,
    /// at planner timestep t_i, gets table level ⌊t_i·L/T⌋ (the released code's
    /// `data_timestep // (T / L)` for T a multiple of L); level 0 stays clean (ᾱ = 1). The same
    /// noise level of x therefore always meets the same ᾱ, whatever I is.
    pub fn by_noise_level(
        table: &NoiseSchedule,
        x: &SamplingSchedule,
        x_train_steps: usize,
    ) -> Result<Self, ConfigError> {
        check_nonzero("train_steps", x_train_steps)?;
        let l = table.train_steps();
        let mut timesteps = vec![0usize; x.steps() + 1];
        let mut alphas = vec![1.0; x.steps() + 1];
        for i in 1..=x.steps() {
            let t = x.timestep(i);
            if t >= x_train_steps {
                return Err(ConfigError::OutOfRange {
                    field: "timestep",
                    value: t as f64,
                    min: 0.0,
                    max: (x_train_steps - 1) as f64,
                });
            }
            let tk = t * l / x_train_steps;
            timesteps[i] = tk;
            alphas[i] = table.alpha_bar(tk);
        }
        Self::from_levels(timesteps, alphas)
    }

    /// Number of noisy levels I.
    pub fn steps(&self) -> usize {
        self.alphas.len() - 1
    }

    /// Cumulative ᾱ of level `i` (0 ≤ i ≤ I).
    pub fn alpha(&self, i: usize) -> f64 {
        self.alphas[i]
    }

    /// Training timestep of level `i` (1 ≤ i ≤ I).
    pub fn timestep(&self, i: usize) -> usize {
        self.timesteps[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_matches_diffusers_endpoints() {
        let s = NoiseSchedule::cosine(100).expect("valid");
        // squaredcos_cap_v2 at T = 100: 1 − β_0 = f(1/T)/f(0) = 0.9993687 (computed independently
        // in Python from the formula); ᾱ_99 < 1e-4 (the last β is capped at 0.999).
        assert!(
            (s.alpha_bar(0) - 0.999_368_7).abs() < 1e-6,
            "{}",
            s.alpha_bar(0)
        );
        assert!(s.alpha_bar(99) < 1e-4);
        assert!(s.alpha_bar.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn strided_trailing_reaches_noisiest_level() {
        let s = NoiseSchedule::cosine(100)
            .expect("valid")
            .strided(25)
            .expect("valid");
        assert_eq!(s.steps(), 25);
        assert_eq!(s.timestep(25), 99);
        assert_eq!(s.timestep(1), 3);
        assert_eq!(s.alpha(0), 1.0);
    }

    #[test]
    fn too_many_steps_is_an_error_naming_the_limit() {
        let err = NoiseSchedule::cosine(10)
            .expect("valid")
            .strided(11)
            .unwrap_err();
        assert_eq!(
            err,
            ConfigError::OutOfRange {
                field: "steps",
                value: 11.0,
                min: 1.0,
                max: 10.0
            }
        );
    }

    #[test]
    fn noise_level_indexing_does_not_depend_on_the_number_of_levels() {
        // A 100-step planner walked with I = 25, 50 and 100 levels: wherever two of them sit on the
        // same planner timestep they must read the same ᾱk (the k schedule follows the noise
        // level, not the level index). Closed form at t = 99: ᾱk = Π_{s ≤ 99} (1 − β_s).
        let planner = NoiseSchedule::cosine(100).expect("valid");
        let table = NoiseSchedule::linear_beta(100, 1e-4, 0.02).expect("valid");
        let mut expected = 1.0;
        for s in 0..100 {
            expected *= 1.0 - (1e-4 + (0.02 - 1e-4) * s as f64 / 99.0);
        }
        let mut at_t: std::collections::BTreeMap<usize, f64> = Default::default();
        for steps in [25, 50, 100] {
            let x = planner.strided(steps).expect("valid");
            let k = SamplingSchedule::by_noise_level(&table, &x, 100).expect("valid");
            assert_eq!(k.alpha(0), 1.0);
            assert!(
                (k.alpha(steps) - expected).abs() < 1e-12,
                "{}",
                k.alpha(steps)
            );
            for i in 1..=steps {
                let a = *at_t.entry(x.timestep(i)).or_insert(k.alpha(i));
                assert_eq!(a, k.alpha(i), "t = {}", x.timestep(i));
            }
        }
        // A coarser table: planner timestep t meets table level ⌊t·L/T⌋.
        let coarse = NoiseSchedule::linear_beta(10, 1e-3, 0.1).expect("valid");
        let x = planner.strided(4).expect("valid");
        let k = SamplingSchedule::by_noise_level(&coarse, &x, 100).expect("valid");
        assert_eq!(x.timestep(1), 24);
        assert_eq!(k.timestep(1), 2);
        assert_eq!(k.alpha(1), coarse.alpha_bar(2));
    }

    #[test]
    fn linear_beta_cumprod() {
        let s = NoiseSchedule::linear_beta(3, 0.1, 0.3).expect("valid");
        assert!((s.alpha_bar(2) - 0.9 * 0.8 * 0.7).abs() < 1e-12);
    }
}
