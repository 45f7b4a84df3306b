//! The RTD/RAIL safety filter as JM2D's model-based module (DESIGN §5): plan check, backup
//! search space, the objective J(k | x) and the potential V(x, k) = exp(−J/λ)·1(safe).
//!
//! A plan x is 32 normalised actions (x ∈ R^64, action a at columns 2a, 2a+1). Its first
//! `exec_steps` = 5 actions are executed by the dynamics from the current state; the pair (x, k) is
//! *safe* when those 5 steps are collision-free (exact swept test) and the backup k from the
//! state they reach is within the variant's box, within the peak speed and collision-free over
//! continuous time (conservative reachable-set bound, [`Backup::is_safe`]).
//!
//! J(k | x) is the mean squared distance (m²) between the backup's positions and the plan's own
//! continuation (the actions after the executed ones, rolled out by the dynamics) at the same env
//! steps, as the release's projection objective (`torch.mean(pos_err**2)` summed over x and y).
//! Over those steps (inside the 0.5 s acceleration phase) the backup position is
//! p0 + v0 t + ½ k t², so J is a quadratic in k whose coefficients are computed once per plan row:
//! each of the N·N_K pairs then costs O(1) for J plus the reachable-set check.

use jm2d_shared::Potential;
use jm2d_shared::error::PotentialError;
use jm2d_shared::potential::check_pair_shapes;
use serde::{Deserialize, Serialize};

use crate::backup::{Backup, BackupVariant, K_MAX, K_MAX_LIMIT, KBox, STEPS_ACCEL, T_ACCEL};
use crate::dynamics::{DT, RADIUS, State, step};
use crate::error::{MazeError, check_range};
use crate::geometry::Walls;

/// Planned actions per plan (Diffusion Policy horizon).
pub const HORIZON: usize = 32;
/// Action dimension.
pub const ACT_DIM: usize = 2;
/// Width of a plan row.
pub const X_DIM: usize = HORIZON * ACT_DIM;
/// Width of a backup row.
pub const K_DIM: usize = 2;

/// Settings of the safety filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterConfig {
    pub variant: BackupVariant,
    /// Temperature λ of V = exp(−J/λ), in m² (J is a mean squared distance).
    pub lambda: f64,
    /// Actions of a plan executed before the next plan (DESIGN §5: 5).
    pub exec_steps: usize,
    /// Time slices per backup phase for the reachable-set bound (must divide 50 steps).
    pub slices_per_phase: usize,
    /// Bound on each component of the backup's acceleration k (m/s²); the variant's box is
    /// [`FilterConfig::k_box`].
    pub k_max: f64,
    /// Added to the agent's radius in the backup's reachable-set check (m): 0 in DESIGN §5; the
    /// release pads the robot by [`RELEASE_ROBOT_PAD`] there (the head plan is checked unpadded).
    pub robot_pad: f64,
}

/// The release's padding of the robot for the backup check (`PAD_RADIUS`, m).
pub const RELEASE_ROBOT_PAD: f64 = 0.025;

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            variant: BackupVariant::HighQuality,
            lambda: 0.05,
            exec_steps: 5,
            slices_per_phase: 25,
            k_max: K_MAX,
            robot_pad: 0.0,
        }
    }
}

impl FilterConfig {
    /// The box of backup parameters k of this variant and bound.
    pub fn k_box(&self) -> KBox {
        KBox {
            variant: self.variant,
            k_max: self.k_max,
        }
    }

    pub fn validate(&self) -> Result<(), MazeError> {
        check_range("lambda", self.lambda, 1e-6, 1e6)?;
        check_range("exec_steps", self.exec_steps as f64, 1.0, HORIZON as f64)?;
        check_range("slices_per_phase", self.slices_per_phase as f64, 1.0, 50.0)?;
        check_range("robot_pad", self.robot_pad, 0.0, 0.2)?;
        check_range("k_max", self.k_max, 0.1, K_MAX_LIMIT)?;
        if !STEPS_ACCEL.is_multiple_of(self.slices_per_phase) {
            return Err(MazeError::Other(format!(
                "`slices_per_phase` = {} must divide the {STEPS_ACCEL} steps of a phase so slices align with env steps",
                self.slices_per_phase
            )));
        }
        // J's closed form needs the continuation inside the acceleration phase.
        if (HORIZON - self.exec_steps) as f64 * DT > T_ACCEL + 1e-12 {
            return Err(MazeError::Other(
                "plan continuation longer than the backup's acceleration phase".into(),
            ));
        }
        Ok(())
    }
}

/// Per-dimension affine normalisation, normalised = scale·raw + offset (the planner's min-max
/// to [−1, 1], Diffusion Policy `limits` mode; ranges below 1e-4 keep unit scale).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

/// Ranges narrower than this keep unit scale (as `jm2d_network::norm::RANGE_EPS`).
pub const RANGE_EPS: f32 = 1e-4;

impl Affine {
    /// The identity map over `dim` values.
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
            offset: vec![0.0; dim],
        }
    }

    /// min ↦ −1, max ↦ 1 per dimension.
    pub fn from_min_max(min: &[f32], max: &[f32]) -> Result<Self, MazeError> {
        if min.len() != max.len() {
            return Err(MazeError::Length {
                field: "max",
                expected: min.len(),
                got: max.len(),
            });
        }
        let (mut scale, mut offset) = (Vec::new(), Vec::new());
        for (lo, hi) in min.iter().zip(max) {
            let range = hi - lo;
            let s = if range < RANGE_EPS { 1.0 } else { 2.0 / range };
            scale.push(s);
            offset.push(-1.0 - s * lo);
        }
        Ok(Self { scale, offset })
    }

    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// Raw → normalised.
    pub fn normalise(&self, raw: &[f32]) -> Vec<f32> {
        raw.iter()
            .enumerate()
            .map(|(i, v)| self.scale[i % self.dim()] * v + self.offset[i % self.dim()])
            .collect()
    }

    /// Normalised → raw, in f64.
    pub fn raw(&self, i: usize, v: f32) -> f64 {
        (v as f64 - self.offset[i] as f64) / self.scale[i] as f64
    }
}

/// The plan normalisation: an [`Affine`] over the X_DIM values of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionScale(pub Affine);

impl ActionScale {
    /// The identity for actions already in [−1, 1].
    pub fn identity() -> Self {
        Self(Affine::identity(X_DIM))
    }

    pub fn new(affine: Affine) -> Result<Self, MazeError> {
        if affine.dim() != X_DIM {
            return Err(MazeError::Length {
                field: "action scale",
                expected: X_DIM,
                got: affine.dim(),
            });
        }
        Ok(Self(affine))
    }

    /// Physical actions of a normalised plan row (X_DIM values) → HORIZON actions.
    pub fn actions(&self, x: &[f32]) -> Vec<[f64; 2]> {
        (0..HORIZON)
            .map(|a| {
                [
                    self.0.raw(2 * a, x[2 * a]),
                    self.0.raw(2 * a + 1, x[2 * a + 1]),
                ]
            })
            .collect()
    }
}

/// A plan's open-loop rollout: whether its executed prefix is collision-free, the state it
/// reaches, and J's coefficients J(k) = a|k|² + b·k + c (m²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanRollout {
    pub prefix_safe: bool,
    pub end: State,
    pub j_a: f64,
    pub j_b: [f64; 2],
    pub j_c: f64,
}

impl PlanRollout {
    /// J(k | x): the mean squared deviation (m²) of the backup from the plan's continuation.
    pub fn j(&self, k: [f64; 2]) -> f64 {
        let q = self.j_a * (k[0] * k[0] + k[1] * k[1])
            + self.j_b[0] * k[0]
            + self.j_b[1] * k[1]
            + self.j_c;
        // The quadratic is a mean of squares; rounding can take it a hair below 0.
        q.max(0.0)
    }
}

/// The safety filter bound to one maze with its padding.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    pub walls: Walls,
    pub config: FilterConfig,
    pub scale: ActionScale,
}

impl SafetyFilter {
    pub fn new(walls: Walls, config: FilterConfig, scale: ActionScale) -> Result<Self, MazeError> {
        config.validate()?;
        Ok(Self {
            walls,
            config,
            scale,
        })
    }

    /// Rolls out `actions` (physical, HORIZON of them) from `state`.
    pub fn rollout(&self, state: &State, actions: &[[f64; 2]]) -> PlanRollout {
        let e = self.config.exec_steps;
        let mut s = *state;
        let mut prefix_safe = true;
        for a in &actions[..e] {
            let n = step(&s, *a);
            if self.walls.segment_hits(s.pos, n.pos, RADIUS) {
                prefix_safe = false;
            }
            s = n;
        }
        let end = s;
        let v0 = end.clipped_vel();
        let (mut ja, mut jb, mut jc) = (0.0, [0.0; 2], 0.0);
        let rest = &actions[e..];
        for (i, a) in rest.iter().enumerate() {
            s = step(&s, *a);
            let t = (i + 1) as f64 * DT;
            // d = p0 + v0 t − q; |d + ½ k t²|² = |d|² + t² k·d + ¼ t⁴ |k|².
            let d = [
                end.pos[0] + v0[0] * t - s.pos[0],
                end.pos[1] + v0[1] * t - s.pos[1],
            ];
            ja += 0.25 * t.powi(4);
            jb[0] += t * t * d[0];
            jb[1] += t * t * d[1];
            jc += d[0] * d[0] + d[1] * d[1];
        }
        let m = rest.len().max(1) as f64;
        PlanRollout {
            prefix_safe,
            end,
            j_a: ja / m,
            j_b: [jb[0] / m, jb[1] / m],
            j_c: jc / m,
        }
    }

    /// Whether backup `k` (physical) from `start` is admissible and safe.
    pub fn backup_safe(&self, start: &State, k: [f64; 2]) -> bool {
        if !self.config.k_box().contains(k) {
            return false;
        }
        self.maneuver_safe(&Backup::new(start, k))
    }

    /// Peak speed within the plant's limit and the reachable-set bound clear of the walls (with
    /// this filter's slices and robot padding).
    fn maneuver_safe(&self, b: &Backup) -> bool {
        b.speed_ok()
            && b.is_safe(
                &self.walls,
                self.config.slices_per_phase,
                self.config.robot_pad,
            )
    }

    /// ℓ(x, k) = −J/λ + log p0(k_n) for a rolled-out plan and a normalised k (−∞ if unsafe or
    /// outside the variant's box).
    pub fn log_weight(&self, r: &PlanRollout, kn: [f64; 2]) -> f64 {
        let kbox = self.config.k_box();
        if !r.prefix_safe || !kbox.contains_norm(kn) {
            return f64::NEG_INFINITY;
        }
        let k = kbox.k_from_norm(kn);
        if !self.maneuver_safe(&Backup::new(&r.end, k)) {
            return f64::NEG_INFINITY;
        }
        // p0 uniform on the variant's box in normalised units.
        -r.j(k) / self.config.lambda + kbox.log_p0()
    }

    /// The potential of this filter for plans taken from `state`.
    pub fn potential(&self, state: State) -> MazePotential<'_> {
        MazePotential {
            filter: self,
            state,
        }
    }
}

/// [`Potential`] over (x normalised plan, k normalised backup) for one current state.
#[derive(Debug, Clone)]
pub struct MazePotential<'a> {
    pub filter: &'a SafetyFilter,
    pub state: State,
}

impl Potential for MazePotential<'_> {
    fn x_dim(&self) -> usize {
        X_DIM
    }
    fn k_dim(&self) -> usize {
        K_DIM
    }
    fn log_weights(
        &self,
        xs: &[f32],
        nx: usize,
        ks: &[f32],
        nk: usize,
        out: &mut [f64],
    ) -> Result<(), PotentialError> {
        check_pair_shapes(self, xs, ks, out, nx, nk)?;
        for (j, row) in out.chunks_mut(nk.max(1)).enumerate().take(nx) {
            // One rollout per plan row, shared by its N_K pairs.
            let actions = self.filter.scale.actions(&xs[j * X_DIM..(j + 1) * X_DIM]);
            let r = self.filter.rollout(&self.state, &actions);
            for (l, o) in row.iter_mut().enumerate() {
                let kn = [ks[l * K_DIM] as f64, ks[l * K_DIM + 1] as f64];
                *o = if kn.iter().all(|v| v.is_finite()) {
                    self.filter.log_weight(&r, kn)
                } else {
                    f64::NEG_INFINITY
                };
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::Maze;
    use rand::{Rng, SeedableRng};

    fn filter(pad: f64) -> SafetyFilter {
        let m = match Maze::builtin("medium") {
            Some(Ok(m)) => m,
            other => panic!("{other:?}"),
        };
        let walls = Walls::new(&m, pad).expect("walls");
        SafetyFilter::new(walls, FilterConfig::default(), ActionScale::identity()).expect("filter")
    }

    #[test]
    fn closed_form_j_matches_direct_distance_and_potential_matches_checks() {
        let f = filter(0.1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let state = State {
            pos: [1.0, 1.0],
            vel: [0.5, 0.3],
        };
        let nx = 16;
        let xs: Vec<f32> = (0..nx * X_DIM)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let ks: Vec<f32> = (0..24).map(|_| rng.random_range(-1.2..1.2)).collect();
        let pot = f.potential(state);
        let mut out = vec![0.0; nx * 12];
        pot.log_weights(&xs, nx, &ks, 12, &mut out)
            .expect("weights");
        let (mut finite, mut infinite) = (0, 0);
        for j in 0..nx {
            let actions = f.scale.actions(&xs[j * X_DIM..(j + 1) * X_DIM]);
            let r = f.rollout(&state, &actions);
            // Direct continuation positions.
            let mut s = r.end;
            let mut qs = Vec::new();
            for a in &actions[f.config.exec_steps..] {
                s = step(&s, *a);
                qs.push(s.pos);
            }
            for l in 0..12 {
                let kn = [ks[2 * l] as f64, ks[2 * l + 1] as f64];
                let k = f.config.k_box().k_from_norm(kn);
                let b = Backup::new(&r.end, k);
                let msd: f64 = qs
                    .iter()
                    .enumerate()
                    .map(|(i, q)| {
                        let p = b.position((i + 1) as f64 * DT);
                        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
                    })
                    .sum::<f64>()
                    / qs.len() as f64;
                assert!((r.j(k) - msd).abs() < 1e-9, "J {} vs {}", r.j(k), msd);
                let safe = r.prefix_safe && f.backup_safe(&r.end, k);
                let lw = out[j * 12 + l];
                assert_eq!(lw.is_finite(), safe);
                if safe {
                    finite += 1;
                    assert!((lw - (-msd / f.config.lambda - 4f64.ln())).abs() < 1e-6);
                } else {
                    infinite += 1;
                }
            }
        }
        assert!(finite > 0 && infinite > 0, "{finite} {infinite}");
    }

    #[test]
    fn config_and_shapes_are_checked() {
        let bad = FilterConfig {
            slices_per_phase: 7,
            ..FilterConfig::default()
        };
        assert!(bad.validate().is_err());
        for (field, bad) in [
            (
                "k_max",
                FilterConfig {
                    k_max: 25.0,
                    ..FilterConfig::default()
                },
            ),
            (
                "k_max",
                FilterConfig {
                    k_max: 0.0,
                    ..FilterConfig::default()
                },
            ),
            (
                "robot_pad",
                FilterConfig {
                    robot_pad: -0.01,
                    ..FilterConfig::default()
                },
            ),
        ] {
            let e = bad.validate().expect_err("refused").to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let f = filter(0.0);
        let pot = f.potential(State::at_rest([1.0, 1.0]));
        let mut out = vec![0.0; 2];
        assert!(
            pot.log_weights(&[0.0; X_DIM], 1, &[0.0; 3], 1, &mut out[..1])
                .is_err()
        );
        // Non-finite k never yields NaN.
        pot.log_weights(&[0.0; X_DIM], 1, &[f32::NAN, 0.0, 0.0, 0.0], 2, &mut out)
            .expect("weights");
        assert!(out.iter().all(|v| !v.is_nan()));
        assert_eq!(out[0], f64::NEG_INFINITY);
    }
}
