//! The D4RL maze2d point mass (MuJoCo `point.xml` as used by maze2d, DESIGN §5).
//!
//! One env step (frame_skip 1, MuJoCo timestep 0.01 s, Euler integrator with implicit damping):
//! 1. the velocity is clipped to [−5, 5] per component (D4RL `MazeEnv.clip_velocity`, done *before*
//!    the simulation step);
//! 2. u is clipped to [−1, 1] and the actuator force is F = 100·u (gear 100);
//! 3. v' = v + h (F − b v)/(m + h b)  (joint damping b = 1 treated implicitly, as MuJoCo does);
//! 4. q' = q + h v'  (semi-implicit Euler).
//!
//! Between step ends the agent moves on the straight segment q → q' (what "continuous motion"
//! means for a discrete-time plant); collisions are checked on that segment.

/// Step length h in seconds.
pub const DT: f64 = 0.01;
/// Mass of the D4RL point: a sphere of radius 0.1 m and density 1000 kg/m³ (≈ 4.19 kg).
pub const MASS: f64 = 4.0 / 3.0 * std::f64::consts::PI * 0.001 * 1000.0;
/// Actuator gear: F = 100·u.
pub const GEAR: f64 = 100.0;
/// Joint damping b.
pub const DAMPING: f64 = 1.0;
/// Velocity clip per component (m/s).
pub const V_MAX: f64 = 5.0;
/// Agent radius (m).
pub const RADIUS: f64 = 0.1;
/// Success: centre within this distance of the goal (m).
pub const SUCCESS_RADIUS: f64 = 0.5;

/// Observation of the point: position (x, y) in metres, velocity (vx, vy) in m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub pos: [f64; 2],
    pub vel: [f64; 2],
}

impl State {
    pub fn at_rest(pos: [f64; 2]) -> Self {
        Self { pos, vel: [0.0; 2] }
    }

    /// The observation vector (x, y, vx, vy).
    pub fn obs(&self) -> [f64; 4] {
        [self.pos[0], self.pos[1], self.vel[0], self.vel[1]]
    }

    /// The velocity the next step starts from (after D4RL's clip).
    pub fn clipped_vel(&self) -> [f64; 2] {
        [
            self.vel[0].clamp(-V_MAX, V_MAX),
            self.vel[1].clamp(-V_MAX, V_MAX),
        ]
    }
}

/// One env step with action `u` (clipped to [−1, 1] as the env does).
pub fn step(s: &State, u: [f64; 2]) -> State {
    let v = s.clipped_vel();
    let mut out = *s;
    for i in 0..2 {
        let f = GEAR * u[i].clamp(-1.0, 1.0);
        let vn = v[i] + DT * (f - DAMPING * v[i]) / (MASS + DT * DAMPING);
        out.vel[i] = vn;
        out.pos[i] = s.pos[i] + DT * vn;
    }
    out
}

/// The (unclipped) action that makes the next step end at position `target`: the inverse of
/// [`step`] for v' = (target − q)/h. Used to track a backup maneuver exactly.
pub fn action_to_reach(s: &State, target: [f64; 2]) -> [f64; 2] {
    let v = s.clipped_vel();
    let mut u = [0.0; 2];
    for i in 0..2 {
        let v_next = (target[i] - s.pos[i]) / DT;
        let f = (MASS + DT * DAMPING) * (v_next - v[i]) / DT + DAMPING * v[i];
        u[i] = f / GEAR;
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mass_matches_d4rl_point() {
        assert!((MASS - 4.18879).abs() < 1e-4);
    }

    #[test]
    fn terminal_velocity_is_clipped_and_free_fall_matches_closed_form() {
        // Full throttle: without the clip the terminal speed would be F/b = 100 m/s.
        let mut s = State::at_rest([0.0, 0.0]);
        for _ in 0..1000 {
            s = step(&s, [1.0, -3.0]);
        }
        assert!(s.clipped_vel()[0] == V_MAX && s.clipped_vel()[1] == -V_MAX);
        // One step from rest: v' = h F/(m + h b).
        let s1 = step(&State::at_rest([1.0, 2.0]), [0.5, 0.0]);
        let v = DT * 50.0 / (MASS + DT);
        assert!((s1.vel[0] - v).abs() < 1e-12 && (s1.pos[0] - (1.0 + DT * v)).abs() < 1e-12);
    }

    #[test]
    fn action_to_reach_inverts_step() {
        let s = State {
            pos: [1.0, 1.0],
            vel: [2.0, -1.0],
        };
        let target = [1.021, 0.991];
        let u = action_to_reach(&s, target);
        assert!(u.iter().all(|v| v.abs() <= 1.0));
        let s1 = step(&s, u);
        assert!((s1.pos[0] - target[0]).abs() < 1e-12 && (s1.pos[1] - target[1]).abs() < 1e-12);
    }
}
