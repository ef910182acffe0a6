//! Path and speed tracking: pure pursuit on a lateral offset of the track line, speed tracking towards a
//! reference, and gap keeping behind a leader.
//!
//! One implementation serves the CF-PP baseline, the simulator's background traffic and the offline
//! pure-pursuit reference run, so they differ only in the targets they choose, never in how they track.

use crate::track::{Frenet, Track};

/// Pure pursuit with a speed-dependent look-ahead distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PurePursuit {
    /// Shortest look-ahead, m (tight corners at low speed).
    pub lookahead_min: f64,
    /// Look-ahead per unit speed, s.
    pub lookahead_time: f64,
    /// Longest look-ahead, m.
    pub lookahead_max: f64,
}

impl Default for PurePursuit {
    /// Tuned on the built-in circuit and the Macau path: short enough for the 5 m hairpin at walking pace,
    /// long enough to be stable at 60 m/s.
    fn default() -> Self {
        Self { lookahead_min: 4.5, lookahead_time: 0.42, lookahead_max: 40.0 }
    }
}

impl PurePursuit {
    /// Look-ahead distance at `speed`, m.
    pub fn lookahead(&self, speed: f64) -> f64 {
        (self.lookahead_min + self.lookahead_time * speed.max(0.0)).min(self.lookahead_max)
    }

    /// Front-wheel angle (rad) that puts a car at (x, y, yaw) on the circle through `target`.
    pub fn steer_to(x: f64, y: f64, yaw: f64, target: (f64, f64), wheelbase: f64) -> f64 {
        let (dx, dy) = (target.0 - x, target.1 - y);
        let (sin, cos) = yaw.sin_cos();
        let (lx, ly) = (cos * dx + sin * dy, -sin * dx + cos * dy);
        let ld2 = (lx * lx + ly * ly).max(1e-6);
        (2.0 * wheelbase * ly / ld2).atan()
    }

    /// Front-wheel angle to follow the line at lateral offset `lane_d` (m, left positive), given the
    /// car's pose and its projection `at` on the track.
    pub fn steer_on_track(
        &self,
        track: &Track,
        at: &Frenet,
        pose: (f64, f64, f64),
        speed: f64,
        lane_d: f64,
        wheelbase: f64,
    ) -> f64 {
        let (tx, ty, _) = track.to_world(at.s + self.lookahead(speed), lane_d);
        Self::steer_to(pose.0, pose.1, pose.2, (tx, ty), wheelbase)
    }
}

/// Speed tracking: the acceleration (m/s^2) that closes the gap to `target` in about `time_constant` s.
pub fn speed_accel(speed: f64, target: f64, time_constant: f64) -> f64 {
    (target - speed) / time_constant.max(1e-3)
}

/// Gap keeping after the Intelligent Driver Model's interaction term: the most acceleration allowed behind
/// a leader `gap` metres ahead (bumper to bumper) moving at `lead_speed`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GapKeeping {
    /// Standstill gap, m.
    pub min_gap: f64,
    /// Time headway, s.
    pub headway: f64,
    /// Comfortable acceleration, m/s^2.
    pub accel: f64,
    /// Comfortable deceleration, m/s^2.
    pub decel: f64,
}

impl Default for GapKeeping {
    fn default() -> Self {
        Self { min_gap: 4.0, headway: 0.8, accel: 3.0, decel: 6.0 }
    }
}

impl GapKeeping {
    /// The acceleration limit behind the leader: about `accel` when far, zero at the desired gap, and
    /// braking when nearer, the harder the faster the gap closes.
    pub fn accel_limit(&self, speed: f64, gap: f64, lead_speed: f64) -> f64 {
        let closing = speed - lead_speed;
        let desired =
            self.min_gap + (speed * self.headway + speed * closing / (2.0 * (self.accel * self.decel).sqrt())).max(0.0);
        let ratio = desired / gap.max(0.1);
        self.accel * (1.0 - ratio * ratio)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pure_pursuit_steers_towards_the_target_side() {
        let wb = 2.87;
        assert!(PurePursuit::steer_to(0.0, 0.0, 0.0, (10.0, 2.0), wb) > 0.0);
        assert!(PurePursuit::steer_to(0.0, 0.0, 0.0, (10.0, -2.0), wb) < 0.0);
        assert_eq!(PurePursuit::steer_to(0.0, 0.0, 0.0, (10.0, 0.0), wb), 0.0);
        // On a circle of radius R through the target, the wheel angle is atan(L / R).
        let r: f64 = 50.0;
        let phi: f64 = 0.3;
        let target = (r * phi.sin(), r * (1.0 - phi.cos()));
        let steer = PurePursuit::steer_to(0.0, 0.0, 0.0, target, wb);
        assert!((steer - (wb / r).atan()).abs() < 1e-12);
    }

    #[test]
    fn lookahead_grows_with_speed_within_bounds() {
        let pp = PurePursuit::default();
        assert_eq!(pp.lookahead(0.0), pp.lookahead_min);
        assert!(pp.lookahead(20.0) > pp.lookahead(10.0));
        assert_eq!(pp.lookahead(1000.0), pp.lookahead_max);
    }

    #[test]
    fn gap_keeping_brakes_when_close_and_frees_when_far() {
        let g = GapKeeping::default();
        assert!(g.accel_limit(20.0, 500.0, 20.0) > 0.9 * g.accel);
        assert!(g.accel_limit(20.0, 5.0, 20.0) < -g.decel);
        assert!(g.accel_limit(30.0, 40.0, 10.0) < g.accel_limit(30.0, 40.0, 30.0));
    }
}
