//! The paper's offline reference run (sec. III-A): the car alone drives the track with pure pursuit, and
//! its recorded speed becomes v*. The friction-limited envelope (`reference`) is the stronger reference;
//! this one exists to measure the difference.

use crate::control::{PurePursuit, speed_accel};
use crate::dynamics::{self, CarState};
use crate::reference::SpeedEnvelope;
use crate::track::Track;
use crate::vehicle::{VehicleParams, actuate};

/// Share of the lateral grip the driver plans corners with.
const LAT_MARGIN: f64 = 0.9;
/// Share of the braking grip the driver plans braking with.
const BRAKE_MARGIN: f64 = 0.85;
/// How far ahead the driver takes its target speed, s: it makes up for the lag of speed tracking.
const SPEED_PREVIEW: f64 = 0.3;

/// The offline pure-pursuit run's v*.
///
/// The driver tracks the line with [`PurePursuit`] and looks ahead for corners: its target speed is the
/// lowest of `sqrt(v_c(s')^2 + 2 b (s' - s))` over its braking distance, with v_c the cornering speed at
/// 90 % of the lateral grip and b 85 % of the braking grip. It drives the grip-limited [`dynamics`]
/// model at 100 Hz; the second of two laps is recorded, so the start is flying. It brakes early and
/// exits late, so it is slower than [`crate::reference::speed_envelope`].
pub fn offline_pp_envelope(track: &Track, car: &VehicleParams) -> SpeedEnvelope {
    const DT: f64 = 0.01;
    let pursuit = PurePursuit::default();
    let n = track.points().len();
    let ds = track.ds();
    let corner: Vec<f64> = track
        .points()
        .iter()
        .map(|p| (LAT_MARGIN * car.grip_lat / p.curvature.abs().max(1e-9)).sqrt().min(car.top_speed))
        .collect();
    let brake = BRAKE_MARGIN * car.grip_long;
    let target_at = |index: usize, v: f64| {
        let reach = ((v * v / (2.0 * brake) + 10.0) / ds).ceil() as usize;
        (0..=reach.min(n))
            .map(|k| {
                let vc = corner[(index + k) % n];
                (vc * vc + 2.0 * brake * k as f64 * ds).sqrt()
            })
            .fold(car.top_speed, f64::min)
    };

    let start = track.points()[0];
    let mut state = CarState { x: start.x, y: start.y, yaw: start.heading, ..Default::default() };
    state.speed = target_at(0, corner[0]);
    let mut at = track.project(state.x, state.y, None);
    let mut progress = 0.0;
    let mut speeds = vec![f64::NAN; n];
    // A run not done after two laps at an average of 2 m/s has failed; stop it.
    let max_steps = (track.length() / DT) as u64;
    let mut steps = 0;
    while progress < 2.0 * track.length() && steps < max_steps {
        steps += 1;
        let preview = (state.speed * SPEED_PREVIEW / ds) as usize;
        let target = target_at((at.index + preview) % n, state.speed);
        let wheel = pursuit.steer_on_track(track, &at, (state.x, state.y, state.yaw), state.speed, 0.0, car.wheelbase);
        let cmd = actuate(car, 0, state.speed, speed_accel(state.speed, target, 0.3), wheel);
        dynamics::step(&mut state, car, &cmd, 1.0, DT);
        let next = track.project(state.x, state.y, Some(at.index));
        progress += track.signed_gap(at.s, next.s);
        if progress >= track.length() {
            // Second lap: every point passed since the last step gets the current speed.
            let mut i = at.index;
            while i != next.index {
                i = (i + 1) % n;
                speeds[i] = state.speed;
            }
        }
        at = next;
    }
    // Points the run never recorded (it did not finish) fall back to the cornering bound.
    let speeds = speeds.iter().zip(&corner).map(|(&v, &c)| if v.is_finite() { v } else { c }).collect();
    SpeedEnvelope::from_speeds(speeds, ds).unwrap_or_else(|| crate::reference::speed_envelope(track, car))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::speed_envelope;

    #[test]
    fn the_pure_pursuit_run_is_slower_than_the_envelope_but_close() {
        let track = Track::builtin();
        let car = VehicleParams::metagrandprix();
        let envelope = speed_envelope(&track, &car);
        let pp = offline_pp_envelope(&track, &car);
        assert!(pp.lap_time() > envelope.lap_time(), "{} vs {}", pp.lap_time(), envelope.lap_time());
        assert!(pp.lap_time() < 1.25 * envelope.lap_time(), "{} vs {}", pp.lap_time(), envelope.lap_time());
        // Nowhere faster than the tyres allow on the line, give or take the smoothing of the recording.
        let over = envelope.speeds().iter().zip(pp.speeds()).map(|(e, p)| p - e).fold(f64::MIN, f64::max);
        assert!(over < 2.0, "{over}");
    }
}
