//! Vehicle dynamics: a kinematic bicycle whose tyres have a friction ellipse. The simulator moves every
//! car with it, and the offline pure-pursuit reference run drives it, so both obey the same limits.
//!
//! The actuators ask for a longitudinal acceleration (throttle, brake, drag) and a path curvature (the
//! front-wheel angle, which moves at the steering rate). The tyres deliver at most `grip_lat` sideways and
//! what the ellipse leaves lengthways: a car asked for more slides wide of its line (understeer) and cannot
//! brake or accelerate as hard as it wanted. There are no perfect rails.

use crate::vehicle::{VehicleParams, commanded_accel};
use lap_proto::ControlCommand;

/// The physical state of one car.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CarState {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Speed along the heading, m/s (never negative: no reversing).
    pub speed: f64,
    /// Front-wheel angle, rad.
    pub wheel_angle: f64,
    /// Longitudinal acceleration in the last step, m/s^2.
    pub accel: f64,
    /// Yaw rate in the last step, rad/s.
    pub yaw_rate: f64,
}

/// Advances `state` by `dt` under `cmd`; `grip_scale` scales the tyres' grip (1 on track, less off it).
/// Returns whether the tyres were saturated (the car slid off its intended curvature).
pub fn step(state: &mut CarState, car: &VehicleParams, cmd: &ControlCommand, grip_scale: f64, dt: f64) -> bool {
    let target_wheel = cmd.steer.clamp(-1.0, 1.0) * car.max_steer;
    let max_turn = car.max_steer_rate * dt;
    state.wheel_angle += (target_wheel - state.wheel_angle).clamp(-max_turn, max_turn);

    let v = state.speed;
    let drag = car.drag_decel_at(v);
    let wanted_curvature = state.wheel_angle.tan() / car.wheelbase;
    // What the tyres are asked for: lengthways everything but drag, sideways v^2 * curvature. Beyond the
    // ellipse, both shrink by the same factor onto it.
    let (grip_long, grip_lat) = (car.grip_long * grip_scale, car.grip_lat * grip_scale);
    let wanted_tyre = commanded_accel(car, v, cmd.throttle, cmd.brake) + drag;
    let wanted_lat = v * v * wanted_curvature;
    let e = car.grip_exponent;
    let usage = ((wanted_tyre / grip_long).abs().powf(e) + (wanted_lat / grip_lat).abs().powf(e)).powf(1.0 / e);
    let sliding = usage > 1.0;
    let scale = if sliding { 1.0 / usage } else { 1.0 };
    let curvature = wanted_curvature * scale;
    let accel = wanted_tyre * scale - drag;

    let new_speed = (v + accel * dt).clamp(0.0, car.top_speed);
    let mean_speed = 0.5 * (v + new_speed);
    let yaw_rate = mean_speed * curvature;
    let mid_yaw = state.yaw + 0.5 * yaw_rate * dt;
    state.x += mean_speed * mid_yaw.cos() * dt;
    state.y += mean_speed * mid_yaw.sin() * dt;
    state.yaw = crate::math::wrap_angle(state.yaw + yaw_rate * dt);
    state.accel = (new_speed - v) / dt;
    state.yaw_rate = yaw_rate;
    state.speed = new_speed;
    sliding
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(throttle: f64, steer: f64, brake: f64) -> ControlCommand {
        ControlCommand { stamp_ns: 0, throttle, steer, brake }
    }

    #[test]
    fn full_throttle_accelerates_at_the_drive_limit_and_tops_out() {
        let car = VehicleParams::metagrandprix();
        let mut s = CarState::default();
        step(&mut s, &car, &cmd(1.0, 0.0, 0.0), 1.0, 0.01);
        assert!((s.accel - car.drive_accel_at(0.0)).abs() < 1e-9);
        for _ in 0..20_000 {
            step(&mut s, &car, &cmd(1.0, 0.0, 0.0), 1.0, 0.01);
        }
        assert!(s.speed <= car.top_speed && s.speed > 0.9 * car.top_speed, "{}", s.speed);
        assert!(s.y.abs() < 1e-9 && s.yaw == 0.0);
    }

    #[test]
    fn braking_is_grip_limited_and_stops_at_zero() {
        let car = VehicleParams::metagrandprix();
        let mut s = CarState { speed: 30.0, ..Default::default() };
        step(&mut s, &car, &cmd(0.0, 0.0, 1.0), 1.0, 0.01);
        // The tyres brake at their grip limit and drag adds to it.
        assert!((s.accel + car.grip_long + car.drag_decel_at(30.0)).abs() < 0.05, "{}", s.accel);
        for _ in 0..1000 {
            step(&mut s, &car, &cmd(0.0, 0.0, 1.0), 1.0, 0.01);
        }
        assert_eq!(s.speed, 0.0);
    }

    #[test]
    fn too_fast_for_the_corner_slides_wide() {
        let car = VehicleParams::metagrandprix();
        let radius_of = |speed: f64| {
            let mut s = CarState { speed, wheel_angle: (car.wheelbase / 20.0).atan(), ..Default::default() };
            let steer = s.wheel_angle / car.max_steer;
            let sliding = step(&mut s, &car, &cmd(0.0, steer, 0.0), 1.0, 0.01);
            (s.speed / s.yaw_rate, sliding)
        };
        let (slow, slid_slow) = radius_of(10.0);
        assert!(!slid_slow && (slow - 20.0).abs() < 0.5, "{slow}");
        let (fast, slid_fast) = radius_of(30.0);
        assert!(slid_fast && fast > 60.0, "{fast}");
    }

    #[test]
    fn steering_moves_at_its_rate() {
        let car = VehicleParams::metagrandprix();
        let mut s = CarState { speed: 10.0, ..Default::default() };
        step(&mut s, &car, &cmd(0.0, 1.0, 0.0), 1.0, 0.01);
        assert!((s.wheel_angle - car.max_steer_rate * 0.01).abs() < 1e-12);
    }
}
