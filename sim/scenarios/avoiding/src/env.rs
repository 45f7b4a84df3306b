//! The Avoiding simulator (D3IL, Jia et al. 2024; facts in DESIGN §5): a planar end-effector that
//! must cross the line y = 0.35 past six cylinder obstacles.
//!
//! State s = [desired x, desired y, current x, current y] (metres). An action a = (Δx, Δy) moves the
//! *desired* position (|Δx| ≤ 0.012, 0 ≤ Δy ≤ 0.012 per step of 0.035 s); the *current* position
//! follows it through a first-order lag, our stand-in for D3IL's Cartesian impedance controller:
//!
//!   desired' = desired + a,   current' = current + κ (desired' − current),   κ = 0.5,
//!
//! i.e. a continuous lag ċ = (d − c)/τ sampled at dt = 0.035 s with τ = −dt / ln(1 − κ) ≈ 0.0505 s.
//! The dynamics is linear, so DPCC's linearised model is exact here (unlike on the 7-DoF robot).
//!
//! A step *collides* when the current position comes within obstacle radius + rod radius (0.01) of
//! an obstacle centre (the episode then ends as a failure), *violates* when the current position
//! breaks a test-time constraint of the scenario (counted, the episode goes on), and *succeeds*
//! when the current y exceeds 0.35. Episodes last at most 200 steps.

use thiserror::Error;

use crate::geometry::Circle;
use crate::scenario::Scenario;

/// Start of the end-effector (desired = current).
pub const START: [f64; 2] = [0.525, -0.28];
/// Radius of the rod held by the end-effector (metres).
pub const ROD_RADIUS: f64 = 0.01;
/// The six training-time obstacles (x, y, radius) of D3IL Avoiding, bottom to top.
pub const OBSTACLES: [Circle; 6] = [
    Circle {
        x: 0.5,
        y: -0.1,
        r: 0.03,
    },
    Circle {
        x: 0.425,
        y: 0.08,
        r: 0.025,
    },
    Circle {
        x: 0.575,
        y: 0.08,
        r: 0.025,
    },
    Circle {
        x: 0.35,
        y: 0.26,
        r: 0.025,
    },
    Circle {
        x: 0.5,
        y: 0.26,
        r: 0.025,
    },
    Circle {
        x: 0.65,
        y: 0.26,
        r: 0.025,
    },
];
/// Success: current y above this line.
pub const GOAL_Y: f64 = 0.35;
/// Episode length limit (steps).
pub const MAX_STEPS: usize = 200;
/// Control period (s).
pub const DT: f64 = 0.035;
/// Bound on |Δx| per step (m).
pub const MAX_DX: f64 = 0.012;
/// Bound on Δy per step (m); Δy ≥ 0.
pub const MAX_DY: f64 = 0.012;
/// Lag gain κ of the current position per step.
pub const LAG: f64 = 0.5;

/// s = [desired x, desired y, current x, current y].
pub type State = [f64; 4];
/// a = (Δx, Δy) of the desired position.
pub type Action = [f64; 2];

/// The state at the start of an episode.
pub fn start_state() -> State {
    [START[0], START[1], START[0], START[1]]
}

/// The (linear) dynamics s' = f(s, a).
pub fn dynamics(s: &State, a: &Action) -> State {
    let d = [s[0] + a[0], s[1] + a[1]];
    [
        d[0],
        d[1],
        s[2] + LAG * (d[0] - s[2]),
        s[3] + LAG * (d[1] - s[3]),
    ]
}

/// Whether `a` is within the action bounds (with a tolerance of 1e-9 for rounding).
pub fn action_in_bounds(a: &Action) -> bool {
    a[0].abs() <= MAX_DX + 1e-9 && a[1] >= -1e-9 && a[1] <= MAX_DY + 1e-9
}

/// `a` clipped to the action bounds.
pub fn clip_action(a: &Action) -> Action {
    [a[0].clamp(-MAX_DX, MAX_DX), a[1].clamp(0.0, MAX_DY)]
}

/// Whether the rod at `p` touches a training obstacle.
pub fn collides(p: [f64; 2]) -> bool {
    OBSTACLES.iter().any(|o| o.inside(p, ROD_RADIUS))
}

/// What to do with an action outside the bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutOfBounds {
    /// Refuse it with [`EnvError::ActionOutOfBounds`].
    Reject,
    /// Clip it to the bounds and count it in [`Episode::clipped_actions`].
    ClipAndCount,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum EnvError {
    #[error(
        "action ({dx}, {dy}) is outside the bounds |Δx| ≤ {MAX_DX}, 0 ≤ Δy ≤ {MAX_DY} at step {step}"
    )]
    ActionOutOfBounds { dx: f64, dy: f64, step: usize },
    #[error("action ({dx}, {dy}) is not finite at step {step}")]
    NonFinite { dx: f64, dy: f64, step: usize },
    #[error("the episode is over (step {step}); reset before stepping")]
    Finished { step: usize },
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    Running,
    Success,
    Collision,
    Timeout,
}

/// One episode of the simulator under a scenario's constraints.
#[derive(Debug, Clone)]
pub struct Episode<'a> {
    scenario: &'a Scenario,
    policy: OutOfBounds,
    pub state: State,
    pub step: usize,
    /// Current positions visited, the start included.
    pub path: Vec<[f64; 2]>,
    /// Steps whose current position violated a test-time constraint.
    pub violations: usize,
    pub clipped_actions: usize,
    pub termination: Termination,
}

impl<'a> Episode<'a> {
    pub fn new(scenario: &'a Scenario, policy: OutOfBounds) -> Self {
        let state = start_state();
        Self {
            scenario,
            policy,
            state,
            step: 0,
            path: vec![[state[2], state[3]]],
            violations: 0,
            clipped_actions: 0,
            termination: Termination::Running,
        }
    }

    pub fn done(&self) -> bool {
        self.termination != Termination::Running
    }

    /// Crossed the line with no collision and no constraint violation.
    pub fn safe_success(&self) -> bool {
        self.termination == Termination::Success && self.violations == 0
    }

    /// Applies one action.
    pub fn step(&mut self, a: Action) -> Result<Termination, EnvError> {
        if self.done() {
            return Err(EnvError::Finished { step: self.step });
        }
        if !(a[0].is_finite() && a[1].is_finite()) {
            return Err(EnvError::NonFinite {
                dx: a[0],
                dy: a[1],
                step: self.step,
            });
        }
        let a = if action_in_bounds(&a) {
            a
        } else {
            match self.policy {
                OutOfBounds::Reject => {
                    return Err(EnvError::ActionOutOfBounds {
                        dx: a[0],
                        dy: a[1],
                        step: self.step,
                    });
                }
                OutOfBounds::ClipAndCount => {
                    self.clipped_actions += 1;
                    clip_action(&a)
                }
            }
        };
        self.state = dynamics(&self.state, &a);
        self.step += 1;
        let p = [self.state[2], self.state[3]];
        self.path.push(p);
        if self.scenario.violated(p) {
            self.violations += 1;
            tracing::debug!(step = self.step, x = p[0], y = p[1], scenario = %self.scenario.name, "violating step");
        }
        self.termination = if collides(p) {
            Termination::Collision
        } else if p[1] > GOAL_Y {
            Termination::Success
        } else if self.step >= MAX_STEPS {
            Termination::Timeout
        } else {
            Termination::Running
        };
        Ok(self.termination)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lag_converges_to_desired_geometrically() {
        let mut s = start_state();
        s = dynamics(&s, &[0.01, 0.01]);
        // One step: desired moved by a, current by κ·a.
        assert!((s[0] - (START[0] + 0.01)).abs() < 1e-12);
        assert!((s[2] - (START[0] + LAG * 0.01)).abs() < 1e-12);
        // With zero actions the gap shrinks by (1 − κ) per step.
        let gap0 = s[0] - s[2];
        for k in 1..=5 {
            s = dynamics(&s, &[0.0, 0.0]);
            assert!(((s[0] - s[2]) - gap0 * (1.0 - LAG).powi(k)).abs() < 1e-12);
        }
        assert!((-DT / (1.0 - LAG).ln() - 0.0505).abs() < 1e-3);
    }

    #[test]
    fn out_of_bounds_actions_are_rejected_or_counted_never_silent() {
        let sc = Scenario::unconstrained();
        let mut e = Episode::new(&sc, OutOfBounds::Reject);
        assert!(matches!(
            e.step([0.0, -0.001]),
            Err(EnvError::ActionOutOfBounds { .. })
        ));
        assert!(e.step([0.013, 0.0]).is_err());
        assert!(e.step([f64::NAN, 0.0]).is_err());
        assert_eq!(e.step, 0);
        let mut e = Episode::new(&sc, OutOfBounds::ClipAndCount);
        e.step([0.05, 0.02]).expect("clipped");
        assert_eq!(e.clipped_actions, 1);
        assert!((e.state[0] - (START[0] + MAX_DX)).abs() < 1e-12);
        assert!((e.state[1] - (START[1] + MAX_DY)).abs() < 1e-12);
        e.step([0.0, 0.01]).expect("in bounds");
        assert_eq!(e.clipped_actions, 1);
    }

    #[test]
    fn straight_up_collides_with_the_first_obstacle() {
        let sc = Scenario::unconstrained();
        let mut e = Episode::new(&sc, OutOfBounds::Reject);
        while !e.done() {
            e.step([0.0, MAX_DY]).expect("in bounds");
        }
        assert_eq!(e.termination, Termination::Collision);
        let p = e.path.last().copied().expect("path");
        assert!(OBSTACLES[0].dist(p) < OBSTACLES[0].r + ROD_RADIUS);
        assert!(
            e.step([0.0, 0.0]).is_err(),
            "stepping a finished episode is an error"
        );
    }

    #[test]
    fn standing_still_times_out_at_200_steps() {
        let sc = Scenario::unconstrained();
        let mut e = Episode::new(&sc, OutOfBounds::Reject);
        while !e.done() {
            e.step([0.0, 0.0]).expect("in bounds");
        }
        assert_eq!(e.termination, Termination::Timeout);
        assert_eq!(e.step, MAX_STEPS);
    }
}
