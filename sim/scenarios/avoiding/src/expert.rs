//! The scripted expert that generates Avoiding demonstrations in all 24 modes.
//!
//! For a mode (g1, g2, g3) it picks a pass-through x in each level's gap (from [`PassDensity::pass_x`]) and
//! follows the path x(y): x is held constant in a band of ±`BAND` around each obstacle level (so
//! the lagging current position passes the obstacles straight), and moves between bands along a
//! smoothstep (zero slope at both ends, so the actions change smoothly). The desired position
//! advances in y by the demo's speed v, less when the path is steep: Δy is the largest value
//! ≤ v with |x(y + Δy) − x(y)| ≤ `LATERAL` < 0.012, so every action is within the bounds by
//! construction (and checked).

use rand::Rng;

use crate::env::{self, Action, Episode, OutOfBounds, State, Termination};
use crate::modes::{LEVEL_Y, Mode};
use crate::scenario::Scenario;

/// Range of the pass-through x of each gap at each level (m). The ranges keep at least 0.01 m of
/// clearance between the rod and the obstacles; they are wide so that the data covers the gaps
/// (as D3IL's human demonstrations do) rather than one line per gap.
pub const GAP_X: [&[(f64, f64)]; 3] = [
    &[(0.38, 0.45), (0.55, 0.62)],
    &[(0.33, 0.375), (0.475, 0.525), (0.625, 0.67)],
    &[(0.26, 0.30), (0.405, 0.445), (0.555, 0.595), (0.70, 0.74)],
];
/// The centre line of the arena (m): the start's x is near it, so a gap's side nearer to it is
/// the shorter way round.
pub const CENTRE_X: f64 = 0.5;

/// How the pass-through x of a gap is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PassDensity {
    /// The whole gap is covered, but the density falls linearly from the side nearer the
    /// centre line to zero at the far side (triangular), as a human demonstrator takes the
    /// shorter way round an obstacle more often than the long one; a gap containing the centre
    /// line is drawn uniformly. The shipped planner's data.
    #[default]
    NearCentre,
    /// Uniform over the gap (the planners before the release-settings retraining).
    Uniform,
    /// `NearCentre` at the later levels; at the first level the mirrored triangle, densest on
    /// the far side: a demonstrator giving the first obstacle a wide berth. Why: the first
    /// obstacle is beyond the plans' horizon at the start, so what the data makes common there is
    /// what a constrained sampler gets (see sim/scenarios/avoiding/README.md).
    WideFirst,
    /// `NearCentre` at the later levels, uniform over the first level's gaps: wide first passes
    /// as common as narrow ones, without `WideFirst`'s shift away from the narrow side (which
    /// Cluttered's first-level band needs). For data with delayed first turns, where a sampler
    /// picks the first pass once the constraint is in view.
    UniformFirst,
}

impl PassDensity {
    /// A pass-through x in the gap `(lo, hi)` from the uniform draw `u` ∈ [0, 1].
    pub fn pass_x(self, (lo, hi): (f64, f64), u: f64) -> f64 {
        match self {
            // Inverse CDF of the density 2(1 − d/L)/L at distance d from the near side.
            Self::NearCentre if hi <= CENTRE_X => hi - (hi - lo) * (1.0 - (1.0 - u).sqrt()),
            Self::NearCentre if lo >= CENTRE_X => lo + (hi - lo) * (1.0 - (1.0 - u).sqrt()),
            Self::NearCentre | Self::Uniform => lo + (hi - lo) * u,
            Self::WideFirst | Self::UniformFirst => Self::NearCentre.pass_x((lo, hi), u),
        }
    }

    /// The pass-through x at obstacle `level` (0 = first) from the uniform draw `u` ∈ [0, 1]: as
    /// [`Self::pass_x`] except for `WideFirst` and `UniformFirst` at the first level (one draw
    /// either way, so the other levels of a seed's data are unchanged).
    pub fn pass_x_at(self, level: usize, (lo, hi): (f64, f64), u: f64) -> f64 {
        match self {
            // Distance d from the near side with density 2d/L² (inverse CDF: d = L √u).
            Self::WideFirst if level == 0 && hi <= CENTRE_X => hi - (hi - lo) * u.sqrt(),
            Self::WideFirst if level == 0 && lo >= CENTRE_X => lo + (hi - lo) * u.sqrt(),
            Self::UniformFirst if level == 0 => Self::Uniform.pass_x((lo, hi), u),
            _ => self.pass_x((lo, hi), u),
        }
    }
}

/// How the demonstrator approaches the obstacle levels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertStyle {
    /// How each gap's pass-through x is drawn.
    pub passes: PassDensity,
    /// Share of level approaches (0..=1, drawn per level) decided late: the path heads for a
    /// provisional pass-through x (drawn like the final one; in the same gap at the first level,
    /// in any gap at later ones) and on the way turns towards the final one, as a human
    /// demonstrator corrects course (see `late_knot`). Why: with only direct approaches the state the robot is in fixes its pass-through
    /// x, so a planner offers no other continuation from there; late decisions make the data
    /// show several continuations from one state. 0: every approach is direct (the shipped data).
    pub late_share: f64,
    /// How many obstacle levels, from the first, may be approached late (1..=3; 1: the first
    /// level only).
    pub late_levels: usize,
    /// The first level (1..=`late_levels`) that may be approached late: levels `late_from` ..=
    /// `late_levels` are. Why: to make one level's decisions ambiguous and keep the earlier ones
    /// direct (measured in sim/scenarios/avoiding/README.md: late decisions at every level
    /// concentrate the planner on some gaps).
    #[serde(default = "first_level")]
    pub late_from: usize,
    /// Share of demonstrations (0..=1) whose first lateral move starts late: the path goes
    /// straight up from the start to a height drawn from [`DELAY_Y`] and only then turns to its
    /// first pass-through x (steeper, so slower forward). Why: with the turn starting at the
    /// start, the state a few steps in already fixes the first pass-through x; with some turns
    /// starting late, a state still on the start's line has continuations to every pass-through x
    /// of both gaps, and a constrained sampler that sees the first obstacle only a few steps
    /// ahead can still choose a wide one. 0: every turn starts at the start (the shipped data).
    #[serde(default)]
    pub delay_share: f64,
    /// Which gaps a late decision's provisional pass-through x may lie in at the later levels
    /// (the first level's is always in the final gap).
    #[serde(default)]
    pub late_gaps: LateGaps,
}

/// Where a late decision at the second or third level may provisionally head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LateGaps {
    /// Any gap of the level (the late-decision planner's data).
    #[default]
    Any,
    /// The final gap or one next to it. Why: with any gap, a path can turn from one side of the
    /// arena to the other between two rows, and the planner's closed loop learns such crossings
    /// (measured: sim/scenarios/avoiding/README.md); a neighbouring gap still gives a state
    /// heading for an outer gap a continuation into the inner one beside it.
    Adjacent,
}

impl Default for ExpertStyle {
    fn default() -> Self {
        Self {
            passes: PassDensity::NearCentre,
            late_share: 0.0,
            late_levels: 1,
            late_from: 1,
            delay_share: 0.0,
            late_gaps: LateGaps::Any,
        }
    }
}

fn first_level() -> usize {
    1
}

/// A field of [`ExpertStyle`] outside its range. `Display` names the fields as in the struct and
/// in TOML; a command line renders them as its flags with [`StyleError::describe`] (one message
/// text for both).
#[derive(Debug, Clone, PartialEq)]
pub enum StyleError {
    /// `late_share` or `delay_share` outside [0, 1].
    Share { field: &'static str, got: f64 },
    /// `late_levels` outside 1..=3.
    LateLevels { got: usize },
    /// `late_from` outside 1..=`late_levels`.
    LateFrom { late_levels: usize, got: usize },
}

impl StyleError {
    /// The message with each field named by `name` (e.g. a field's command-line flag).
    pub fn describe(&self, name: impl Fn(&str) -> String) -> String {
        match self {
            Self::Share { field, got } => format!("`{}` must be in [0, 1], got {got}", name(field)),
            Self::LateLevels { got } => {
                format!("`{}` must be in 1..=3, got {got}", name("late_levels"))
            }
            Self::LateFrom { late_levels, got } => format!(
                "`{}` must be in 1..=`{}` ({late_levels}), got {got}",
                name("late_from"),
                name("late_levels")
            ),
        }
    }
}

impl std::fmt::Display for StyleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe(str::to_string))
    }
}

impl std::error::Error for StyleError {}

impl ExpertStyle {
    /// Checks every field's range (the shares are probabilities; levels count obstacle rows).
    pub fn validate(&self) -> Result<(), StyleError> {
        for (field, got) in [
            ("late_share", self.late_share),
            ("delay_share", self.delay_share),
        ] {
            if !(0.0..=1.0).contains(&got) {
                return Err(StyleError::Share { field, got });
            }
        }
        if !(1..=3).contains(&self.late_levels) {
            return Err(StyleError::LateLevels {
                got: self.late_levels,
            });
        }
        if !(1..=self.late_levels).contains(&self.late_from) {
            return Err(StyleError::LateFrom {
                late_levels: self.late_levels,
                got: self.late_from,
            });
        }
        Ok(())
    }
}

/// Range of the height (m) up to which a delayed first turn goes straight up from the start
/// (`ExpertStyle::delay_share`; the start is at y = −0.28, the first band begins at −0.15).
pub const DELAY_Y: (f64, f64) = (-0.26, -0.21);

/// Range of the height (m) at which a late first-level approach turns towards its final
/// pass-through x (the start is at y = −0.28, the first band begins at −0.15).
pub const LATE_SWITCH_Y: (f64, f64) = (-0.25, -0.20);

/// The knot (y, x) where a late-deciding path turns: on the way from `prev` (the last knot: the
/// start, or the previous level's band end) towards a provisional pass-through x of `level`, at a
/// height drawn from [`LATE_SWITCH_Y`] (first level, leaving from the start) or from the first
/// half of the way up to the level's band (later levels, and the first after a delayed turn).
/// The provisional x lies in the same gap at the first level (the obstacle straight ahead leaves
/// no room to change sides late) and, at later levels, in a gap drawn uniformly from those
/// `late_gaps` allows.
fn late_knot(
    level: usize,
    gap: usize,
    density: PassDensity,
    late_gaps: LateGaps,
    prev: (f64, f64),
    rng: &mut impl Rng,
) -> (f64, f64) {
    let gaps = GAP_X[level];
    let provisional_gap = match late_gaps {
        _ if level == 0 => gap,
        LateGaps::Any => rng.random_range(0..gaps.len()),
        LateGaps::Adjacent => {
            rng.random_range(gap.saturating_sub(1)..=(gap + 1).min(gaps.len() - 1))
        }
    };
    let provisional = density.pass_x_at(level, gaps[provisional_gap], rng.random_range(0.0..=1.0));
    let (y0, x0) = prev;
    let band = LEVEL_Y[level] - BAND;
    // The first level's fixed switch range is below the band only when the path leaves from the
    // start; after a delayed turn (`ExpertStyle::delay_share`, a knot up to `DELAY_Y.1`) it could
    // lie below the last knot, so then the switch is drawn on the way up as at later levels.
    let y_switch = if level == 0 && y0 < LATE_SWITCH_Y.0 {
        rng.random_range(LATE_SWITCH_Y.0..=LATE_SWITCH_Y.1)
    } else {
        y0 + (band - y0) * rng.random_range(0.2..=0.5)
    };
    let t = (y_switch - y0) / (band - y0);
    (y_switch, x0 + (provisional - x0) * smoothstep(t))
}

/// Half-height of the constant-x band around each level (m).
pub const BAND: f64 = 0.05;
/// Largest lateral step the expert takes (m), under MAX_DX = 0.012.
pub const LATERAL: f64 = 0.0115;
/// Range of the forward speed v (m per step).
pub const SPEED: (f64, f64) = (0.007, 0.0115);
/// Largest change of either action component between steps (m).
pub const MAX_ACTION_CHANGE: f64 = 0.003;
/// Steps the expert keeps going after success, so the last H-windows of a demo are complete.
pub const TAIL_STEPS: usize = 8;

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The expert's reference path x(y) for one demonstration.
#[derive(Debug, Clone)]
pub struct ExpertPath {
    /// Knots (y, x), y increasing: x is constant across each level's band (two knots with the
    /// same x) and smoothstep-interpolated between consecutive knots otherwise (a late decision
    /// adds one knot before the first band).
    knots: Vec<(f64, f64)>,
    pub speed: f64,
    pub mode: Mode,
}

impl ExpertPath {
    /// A path for `mode` with jitter and speed drawn from `rng` (near-centre passes).
    pub fn sample(mode: Mode, rng: &mut impl Rng) -> Self {
        Self::sample_with(mode, PassDensity::NearCentre, rng)
    }

    /// A path for `mode` with its pass-through x drawn with `density`.
    pub fn sample_with(mode: Mode, density: PassDensity, rng: &mut impl Rng) -> Self {
        Self::sample_styled(
            mode,
            &ExpertStyle {
                passes: density,
                ..ExpertStyle::default()
            },
            rng,
        )
    }

    /// A path for `mode` in `style`. With `style.late_share` = 0 the draws (and so the
    /// demonstrations of a seed) are those of [`Self::sample_with`].
    pub fn sample_styled(mode: Mode, style: &ExpertStyle, rng: &mut impl Rng) -> Self {
        let density = style.passes;
        let mut knots = vec![(env::START[1], env::START[0])];
        for (level, &g) in mode.0.iter().enumerate() {
            let x = density.pass_x_at(level, GAP_X[level][g], rng.random_range(0.0..=1.0));
            // No draw at all unless the style asks for delays: a seed's default data is unchanged.
            if level == 0 && style.delay_share > 0.0 && rng.random_bool(style.delay_share) {
                knots.push((rng.random_range(DELAY_Y.0..=DELAY_Y.1), env::START[0]));
            }
            if level < style.late_levels
                && level + 1 >= style.late_from
                && style.late_share > 0.0
                && rng.random_bool(style.late_share)
            {
                let prev = knots[knots.len() - 1];
                knots.push(late_knot(level, g, density, style.late_gaps, prev, rng));
            }
            knots.push((LEVEL_Y[level] - BAND, x));
            knots.push((LEVEL_Y[level] + BAND, x));
        }
        Self {
            knots,
            speed: rng.random_range(SPEED.0..=SPEED.1),
            mode,
        }
    }

    /// x of the reference path at height y.
    pub fn x_at(&self, y: f64) -> f64 {
        let k = &self.knots;
        if y <= k[0].0 {
            return k[0].1;
        }
        for w in k.windows(2) {
            let ((y0, x0), (y1, x1)) = (w[0], w[1]);
            if y <= y1 {
                return x0 + (x1 - x0) * smoothstep((y - y0) / (y1 - y0));
            }
        }
        k[k.len() - 1].1
    }

    /// The next action after `prev`: towards [`Self::path_action`], by at most MAX_ACTION_CHANGE
    /// per component.
    pub fn action(&self, s: &State, prev: &Action) -> Action {
        let target = self.path_action(s);
        let step = |t: f64, p: f64| p + (t - p).clamp(-MAX_ACTION_CHANGE, MAX_ACTION_CHANGE);
        [
            step(target[0], prev[0]).clamp(-LATERAL, LATERAL),
            step(target[1], prev[1]).clamp(0.0, env::MAX_DY),
        ]
    }

    /// The path-following action from desired position (x, y): the largest Δy ≤ v keeping
    /// |Δx| ≤ LATERAL.
    pub fn path_action(&self, s: &State) -> Action {
        let (x, y) = (s[0], s[1]);
        let dx = |dy: f64| self.x_at(y + dy) - x;
        if dx(self.speed).abs() <= LATERAL {
            return [dx(self.speed), self.speed];
        }
        // Bisection on Δy ∈ [0, v]: |dx| grows with Δy once the desired point is on the path.
        let (mut lo, mut hi) = (0.0, self.speed);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if dx(mid).abs() <= LATERAL {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let d = dx(lo);
        [d.clamp(-LATERAL, LATERAL), lo]
    }
}

/// One demonstration: states s_0..s_T and actions a_0..a_{T−1} (T = states.len() − 1 steps).
#[derive(Debug, Clone)]
pub struct Demo {
    pub mode: Mode,
    pub states: Vec<State>,
    pub actions: Vec<Action>,
    pub path: Vec<[f64; 2]>,
    pub termination: Termination,
}

/// Rolls out the expert for `path` in the simulator (no test-time constraints), with
/// [`TAIL_STEPS`] extra steps after success. Out-of-bounds actions are errors.
pub fn rollout(path: &ExpertPath) -> Result<Demo, env::EnvError> {
    let sc = Scenario::unconstrained();
    let mut ep = Episode::new(&sc, OutOfBounds::Reject);
    let mut states = vec![ep.state];
    let mut actions = Vec::new();
    // The robot starts at rest.
    let mut prev = [0.0, 0.0];
    while !ep.done() {
        let a = path.action(&ep.state, &prev);
        prev = a;
        ep.step(a)?;
        actions.push(a);
        states.push(ep.state);
    }
    let termination = ep.termination;
    let mut path_pts = ep.path.clone();
    if termination == Termination::Success {
        let mut s = ep.state;
        for _ in 0..TAIL_STEPS {
            let a = path.action(&s, &prev);
            prev = a;
            s = env::dynamics(&s, &a);
            actions.push(a);
            states.push(s);
            path_pts.push([s[2], s[3]]);
        }
    }
    Ok(Demo {
        mode: path.mode,
        states,
        actions,
        path: path_pts,
        termination,
    })
}

/// `per_mode` demonstrations of each of the 24 modes (near-centre passes).
pub fn demonstrations(per_mode: usize, rng: &mut impl Rng) -> Result<Vec<Demo>, env::EnvError> {
    demonstrations_with(per_mode, PassDensity::NearCentre, rng)
}

/// `per_mode` demonstrations of each of the 24 modes, passes drawn with `density`.
pub fn demonstrations_with(
    per_mode: usize,
    density: PassDensity,
    rng: &mut impl Rng,
) -> Result<Vec<Demo>, env::EnvError> {
    let style = ExpertStyle {
        passes: density,
        ..ExpertStyle::default()
    };
    demonstrations_styled(per_mode, &style, rng)
}

/// `per_mode` demonstrations of each of the 24 modes in `style`.
pub fn demonstrations_styled(
    per_mode: usize,
    style: &ExpertStyle,
    rng: &mut impl Rng,
) -> Result<Vec<Demo>, env::EnvError> {
    let mut demos = Vec::with_capacity(per_mode * 24);
    for mode in Mode::all() {
        for _ in 0..per_mode {
            demos.push(rollout(&ExpertPath::sample_styled(mode, style, rng))?);
        }
    }
    Ok(demos)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::modes::{mode_entropy, mode_of};
    use rand::SeedableRng;

    #[test]
    fn expert_covers_all_24_modes_within_bounds_without_collision() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let demos = demonstrations(4, &mut rng).expect("in bounds: Reject would have failed");
        assert_each_demo_succeeds_in_its_mode(&demos);
        let labels: Vec<Mode> = demos.iter().map(|d| d.mode).collect();
        assert!((mode_entropy(&labels) - 1.0).abs() < 1e-12);
    }

    /// Every demonstration reaches the goal within the action bounds without touching an
    /// obstacle, and D3IL's label of its rollout is the mode it was drawn for.
    fn assert_each_demo_succeeds_in_its_mode(demos: &[Demo]) {
        for d in demos {
            assert_eq!(d.termination, Termination::Success, "mode {:?}", d.mode);
            assert!(d.actions.iter().all(env::action_in_bounds));
            assert!(d.path.iter().all(|p| !env::collides(*p)));
            assert_eq!(
                mode_of(&d.path),
                Some(d.mode),
                "the rollout's D3IL label is the intended mode"
            );
        }
    }

    #[test]
    fn late_decisions_keep_modes_and_bounds_and_spread_the_continuations() {
        let style = ExpertStyle {
            late_share: 1.0,
            late_levels: 3,
            ..ExpertStyle::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let demos = demonstrations_styled(4, &style, &mut rng).expect("in bounds");
        assert_each_demo_succeeds_in_its_mode(&demos);
        // A late decision is not a function of where the path is at the switch height: the
        // first-level pass-through x of late demos varies more, given x at y = −0.22, than that
        // of direct ones (the least-squares residual of pass-x on x(−0.22) within a gap).
        let residual = |late_share: f64| {
            let style = ExpertStyle {
                late_share,
                ..ExpertStyle::default()
            };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
            let pts: Vec<(f64, f64)> = (0..200)
                .map(|_| {
                    let p = ExpertPath::sample_styled(Mode([0, 0, 0]), &style, &mut rng);
                    (p.x_at(-0.22), p.x_at(LEVEL_Y[0]))
                })
                .collect();
            let n = pts.len() as f64;
            let (mx, my) = pts
                .iter()
                .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
            let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
            let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
            let b = sxy / sxx;
            pts.iter()
                .map(|p| (p.1 - my - b * (p.0 - mx)).powi(2))
                .sum::<f64>()
                / n
        };
        let (direct, late) = (residual(0.0), residual(1.0));
        assert!(
            direct < 1e-8,
            "direct approaches: x(−0.22) fixes the pass ({direct})"
        );
        assert!(late > 1e-5, "late decisions: {late}");
    }

    #[test]
    fn delayed_first_turns_keep_modes_and_bounds_and_leave_the_pass_open() {
        let style = ExpertStyle {
            delay_share: 1.0,
            ..ExpertStyle::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let demos = demonstrations_styled(4, &style, &mut rng).expect("in bounds");
        assert_each_demo_succeeds_in_its_mode(&demos);
        // Below the delay range every delayed path is still on the start's line, whatever its
        // first pass-through x (in both gaps); a direct path has already turned.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut passes = Vec::new();
        for _ in 0..100 {
            let mode = Mode([rng.random_range(0..2), 0, 0]);
            let p = ExpertPath::sample_styled(mode, &style, &mut rng);
            assert_eq!(p.x_at(DELAY_Y.0), env::START[0]);
            passes.push(p.x_at(LEVEL_Y[0]));
        }
        assert!(passes.iter().any(|x| *x < 0.42) && passes.iter().any(|x| *x > 0.58));
        let direct = ExpertPath::sample(Mode([0, 0, 0]), &mut rng);
        assert!(direct.x_at(DELAY_Y.0) < env::START[0] - 1e-3);
    }

    #[test]
    fn delayed_and_late_decisions_together_keep_the_path_a_function_of_y() {
        // Every first turn delayed and every level decided late: the late first-level knot lies
        // above the delay knot (else x(y) would jump there), and the rollouts stay in bounds and
        // in their modes.
        let style = ExpertStyle {
            passes: PassDensity::UniformFirst,
            late_share: 1.0,
            late_levels: 3,
            late_from: 1,
            delay_share: 1.0,
            late_gaps: LateGaps::Any,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for _ in 0..200 {
            let mode = Mode([
                rng.random_range(0..2),
                rng.random_range(0..3),
                rng.random_range(0..4),
            ]);
            let p = ExpertPath::sample_styled(mode, &style, &mut rng);
            assert!(
                p.knots.windows(2).all(|w| w[1].0 > w[0].0),
                "knots not increasing in y: {:?}",
                p.knots
            );
        }
        let demos = demonstrations_styled(2, &style, &mut rng).expect("in bounds");
        assert_each_demo_succeeds_in_its_mode(&demos);
    }

    #[test]
    fn late_from_keeps_the_earlier_levels_direct() {
        // Every approach late from the third level on: one extra knot (the third level's), where
        // late decisions at every level add three.
        let late3 = ExpertStyle {
            late_share: 1.0,
            late_levels: 3,
            late_from: 3,
            ..ExpertStyle::default()
        };
        let all = ExpertStyle {
            late_from: 1,
            ..late3
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
        for _ in 0..50 {
            let mode = Mode([rng.random_range(0..2), rng.random_range(0..3), 3]);
            let p = ExpertPath::sample_styled(mode, &late3, &mut rng);
            assert_eq!(p.knots.len(), 1 + 2 * 3 + 1, "{:?}", p.knots);
            // The late knot lies between the second band's end and the third band's start.
            let (y, _) = p.knots[5];
            assert!(y > LEVEL_Y[1] + BAND && y < LEVEL_Y[2] - BAND, "{y}");
            let q = ExpertPath::sample_styled(mode, &all, &mut rng);
            assert_eq!(q.knots.len(), 1 + 2 * 3 + 3);
        }
        let demos = demonstrations_styled(2, &late3, &mut rng).expect("in bounds");
        assert_each_demo_succeeds_in_its_mode(&demos);
    }

    #[test]
    fn adjacent_late_gaps_never_head_across_the_arena() {
        // Mode (left, left, far left): every approach late. The third level's late knot lies
        // on the way from the second band's end towards the provisional x, past a quarter of
        // it (smoothstep(0.2) > 0.1); with `Adjacent` the provisional x is at most the inner-left
        // gap's right edge, with `Any` it is sometimes in a right-hand gap.
        let adjacent = ExpertStyle {
            late_share: 1.0,
            late_levels: 3,
            late_gaps: LateGaps::Adjacent,
            ..ExpertStyle::default()
        };
        let any = ExpertStyle {
            late_gaps: LateGaps::Any,
            ..adjacent
        };
        let mode = Mode([0, 0, 0]);
        let limit = GAP_X[2][1].1;
        let heads_right = |style: &ExpertStyle, seed: u64| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            (0..200)
                .filter(|_| {
                    let p = ExpertPath::sample_styled(mode, style, &mut rng);
                    assert_eq!(p.knots.len(), 10, "{:?}", p.knots);
                    let (_, x0) = p.knots[6];
                    let (_, x) = p.knots[7];
                    x > x0.max(limit) + 1e-12
                })
                .count()
        };
        assert_eq!(heads_right(&adjacent, 12), 0);
        assert!(heads_right(&any, 12) > 20, "any gap heads right too");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let demos = demonstrations_styled(2, &adjacent, &mut rng).expect("in bounds");
        assert_each_demo_succeeds_in_its_mode(&demos);
    }

    /// The data of the late-decision planner's fine-tuning run (`--late-share 0.5`, first level,
    /// 20 per mode, seed 0) is pinned by its window count (41 461 in its training log), and the
    /// default style gives the shipped planner's data (41 598 windows).
    #[test]
    fn styles_reproduce_the_training_runs_data() {
        let windows = |style: &ExpertStyle| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let demos = demonstrations_styled(20, style, &mut rng).expect("in bounds");
            crate::kde::demo_windows(&demos, 1).len() / crate::plan::X_DIM
        };
        assert_eq!(windows(&ExpertStyle::default()), 41_598);
        let late = ExpertStyle {
            late_share: 0.5,
            ..ExpertStyle::default()
        };
        assert_eq!(windows(&late), 41_461);
    }

    #[test]
    fn expert_actions_are_smooth() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for d in demonstrations(2, &mut rng).expect("ok") {
            for w in d.actions.windows(2) {
                let jerk = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
                assert!(jerk < 0.006, "action change {jerk} in mode {:?}", d.mode);
            }
        }
    }
}

#[cfg(test)]
mod scenario_tests {
    use super::*;
    use crate::scenario::{BUILTIN, Scenario};
    use rand::SeedableRng;

    /// Every shipped scenario can be passed safely by some demonstrated behaviour (so it is
    /// solvable in-distribution) and blocks most of them (so it is a real constraint).
    #[test]
    fn each_scenario_is_passable_by_some_demos_and_blocks_most() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let demos = demonstrations(20, &mut rng).expect("ok");
        for name in BUILTIN {
            let sc = Scenario::builtin(name).expect("loads");
            let safe: Vec<&Demo> = demos
                .iter()
                .filter(|d| {
                    d.path
                        .iter()
                        .take_while(|p| p[1] <= env::GOAL_Y)
                        .all(|p| !sc.violated(*p))
                })
                .collect();
            let share = safe.len() as f64 / demos.len() as f64;
            let mut modes: Vec<usize> = safe.iter().map(|d| d.mode.id()).collect();
            modes.sort_unstable();
            modes.dedup();
            assert!(modes.len() >= 2, "{name}: safe modes {modes:?}");
            assert!(share > 0.005 && share < 0.5, "{name}: safe share {share}");
        }
    }

    #[test]
    fn wide_and_uniform_first_change_the_first_level_only() {
        let n = 10_000;
        let share_wide = |d: PassDensity| {
            (0..n)
                .map(|i| d.pass_x_at(0, GAP_X[0][0], (i as f64 + 0.5) / n as f64))
                .filter(|x| *x <= 0.41)
                .count() as f64
                / n as f64
        };
        // Closed forms for the gap (0.38, 0.45): far-side triangle 1 − (0.04/0.07)², near-centre
        // triangle (0.03/0.07)².
        assert!((share_wide(PassDensity::WideFirst) - 0.6735).abs() < 0.01);
        assert!((share_wide(PassDensity::NearCentre) - 0.1837).abs() < 0.01);
        // Uniform: 0.03 of the gap's 0.07.
        assert!((share_wide(PassDensity::UniformFirst) - 0.4286).abs() < 0.01);
        for d in [PassDensity::WideFirst, PassDensity::UniformFirst] {
            for (level, gaps) in GAP_X.iter().enumerate().skip(1) {
                for &gap in *gaps {
                    for u in [0.0, 0.3, 0.9] {
                        let (a, b) = (
                            d.pass_x_at(level, gap, u),
                            PassDensity::NearCentre.pass_x_at(level, gap, u),
                        );
                        assert_eq!(a, b, "{d:?}");
                    }
                }
            }
            // Every draw stays inside its gap.
            for &(lo, hi) in GAP_X[0] {
                for u in [0.0, 0.5, 1.0] {
                    let x = d.pass_x_at(0, (lo, hi), u);
                    assert!((lo..=hi).contains(&x), "{d:?}: {x} outside ({lo}, {hi})");
                }
            }
        }
    }

    #[test]
    fn pass_through_x_covers_each_gap_and_favours_the_side_nearer_the_centre() {
        let n = 10_000;
        let draws = |gap| -> Vec<f64> {
            (0..n)
                .map(|i| PassDensity::NearCentre.pass_x(gap, (i as f64 + 0.5) / n as f64))
                .collect()
        };
        for (gap, near_is_hi) in [((0.38, 0.45), true), ((0.55, 0.62), false)] {
            let xs = draws(gap);
            assert!(xs.iter().all(|x| (gap.0..=gap.1).contains(x)));
            let mid = 0.5 * (gap.0 + gap.1);
            let near = xs.iter().filter(|x| (**x > mid) == near_is_hi).count();
            // Triangular density: 3/4 of the mass in the near half.
            assert!((near as f64 / n as f64 - 0.75).abs() < 0.01, "{near}");
        }
        // Uniform passes: half the mass in each half.
        let n_low = (0..n)
            .filter(|i| {
                PassDensity::Uniform.pass_x((0.38, 0.45), (*i as f64 + 0.5) / n as f64) < 0.415
            })
            .count();
        assert!((n_low as f64 / n as f64 - 0.5).abs() < 0.01, "{n_low}");
        // A gap across the centre line stays uniform.
        let xs = draws((0.475, 0.525));
        let low = xs.iter().filter(|x| **x < 0.5).count();
        assert!((low as f64 / n as f64 - 0.5).abs() < 0.01, "{low}");
    }
}
