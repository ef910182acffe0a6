//! What both modes plan against in one step: where the ego is on the track, the cars in range placed on
//! the track and predicted over the horizon, the exact clearance every plan must keep (the safety check,
//! [`crate::safety`]), and the speed and line the planners aim for.
//!
//! The planner updates one forecast per step and hands it to FD, then to SA: both modes judge their plans
//! against the same predicted cars and the same check, and neither imports the other.
//!
//! Architecture invariant: `update` allocates nothing; every buffer is sized in `new`.

use std::sync::Arc;

use lap_proto::{EgoState, Obstacle};

use crate::math::wrap_angle;
use crate::reference::{SpeedEnvelope, speed_envelope_scaled};
use crate::safety::{BoxShape, box_distance};
use crate::track::{Frenet, Track};
use crate::vehicle::{State, VehicleParams};

/// Largest number of obstacles a step considers (the nearest ones); the rest are beyond its range anyway.
pub const MAX_OBSTACLES: usize = 32;
/// Closer to a car than `min_distance` already, a plan may still come this much closer, m: one driving
/// on alongside keeps the distance only to rounding.
pub const ESCAPE_SLACK: f64 = 0.01;
/// A car's sideways motion is predicted to fade with this time constant, s: a lane change or a drift to
/// the inside of a corner goes on for a second or two, then the car holds its new line.
pub const LATERAL_FADE_S: f64 = 1.0;
/// Share of the braking grip a pass that must stay abortable counts on.
pub(crate) const BRAKING_SHARE: f64 = 0.7;

/// The settings of the forecast and those both modes share (FD's, see [`crate::fd::FdConfig::forecast`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForecastSettings {
    /// Planning steps, and their length, s.
    pub horizon: usize,
    pub dt: f64,
    /// Cars farther than this from the ego, m, are not considered.
    pub range: f64,
    /// A car whose centre is less than this behind the ego's is beside it, still ahead to avoid, m.
    pub beside: f64,
    /// The exact clearance every plan must keep, m.
    pub min_distance: f64,
    /// Share of the car's grip the speed aimed for may ask for in a corner (see [`target_speed`]).
    pub acc_grip_share: f64,
    /// Share of the braking grip a reference's speeds count on (see [`brake_in_time`]).
    pub brake_share: f64,
    /// Passes must stay abortable: the distance kept ahead grows by the braking distance of the closing
    /// speed.
    pub abortable_passes: bool,
}

/// One obstacle, placed on the track for prediction: it keeps its share of v*, so it brakes for the
/// corners ahead as the reference does (on a straight that is constant speed), and goes on moving
/// sideways as it does now, the motion fading over [`LATERAL_FADE_S`] and never off the road.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tracked {
    s: f64,
    d: f64,
    share: f64,
    /// Its speed across the track now, m/s (left positive).
    lateral_speed: f64,
    /// Its heading relative to the track's, kept over the horizon.
    rel_yaw: f64,
    shape: BoxShape,
    /// Not behind us: FD's search avoids it. Cars behind yield to the car ahead, but the safety check
    /// still sees them.
    ahead: bool,
}

/// One tracked obstacle at one horizon step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Predicted {
    s: f64,
    d: f64,
    v: f64,
    pose: (f64, f64, f64),
}

/// The step's view of the world shared by both modes; see the module doc.
#[derive(Debug)]
pub struct Forecast {
    track: Arc<Track>,
    speed: Arc<SpeedEnvelope>,
    /// The car's friction-limited envelope at `acc_grip_share`: the ceiling of v* + gamma.
    limit: SpeedEnvelope,
    settings: ForecastSettings,
    hint: Option<usize>,
    ego: Frenet,
    tracked: Vec<Tracked>,
    /// Each tracked obstacle at each step, step-major: `[h * tracked.len() + i]`.
    predicted: Vec<Predicted>,
    ego_shape: BoxShape,
    /// The exact clearance this step's plans must keep, m (see [`Forecast::required_clearance`]).
    required: f64,
    /// The caller's bound on every target speed, m/s (see [`Forecast::set_speed_ceiling`]).
    ceiling: f64,
    /// The line to keep to, m off the track's (see [`Forecast::set_line_offset`]).
    line: f64,
}

impl Forecast {
    /// A forecast for `car` on `track` tracking `speed`.
    pub fn new(track: Arc<Track>, speed: Arc<SpeedEnvelope>, car: &VehicleParams, settings: ForecastSettings) -> Self {
        Self {
            limit: speed_envelope_scaled(&track, car, settings.acc_grip_share),
            tracked: Vec::with_capacity(MAX_OBSTACLES),
            predicted: vec![Predicted::default(); MAX_OBSTACLES * (settings.horizon + 1)],
            ego_shape: BoxShape { half_length: 0.5 * car.length, half_width: 0.5 * car.width },
            required: settings.min_distance,
            ego: Frenet { s: 0.0, d: 0.0, index: 0 },
            hint: None,
            ceiling: f64::INFINITY,
            line: 0.0,
            track,
            speed,
            settings,
        }
    }

    pub fn settings(&self) -> &ForecastSettings {
        &self.settings
    }

    /// This step's forecast for `ego` among `obstacles`: the ego placed on the track, the cars in range
    /// tracked and predicted, and the clearance plans must keep from them.
    pub fn update(&mut self, ego: &EgoState, obstacles: &[Obstacle]) {
        self.ego = self.track.project(ego.pose.x, ego.pose.y, self.hint);
        self.hint = Some(self.ego.index);
        self.track_obstacles(ego, obstacles);
        self.predict();
        self.required = self.required_now(&State::new(ego.pose.x, ego.pose.y, ego.pose.yaw));
    }

    /// Where the ego is on the track this step.
    pub(crate) fn ego(&self) -> &Frenet {
        &self.ego
    }

    /// The obstacles within range, placed on the track (the nearest ones if there are more than
    /// [`MAX_OBSTACLES`]).
    fn track_obstacles(&mut self, ego: &EgoState, obstacles: &[Obstacle]) {
        self.tracked.clear();
        let at = self.ego;
        let ego_s = at.s;
        let pose = (ego.pose.x, ego.pose.y, ego.pose.yaw);
        for o in obstacles {
            let dist = (o.pose.x - ego.pose.x).hypot(o.pose.y - ego.pose.y);
            if dist.is_nan() || dist > self.settings.range {
                continue;
            }
            let (f, speed) = self.track.place(&at, pose, (o.pose.x, o.pose.y), (o.velocity.x, o.velocity.y));
            if !f.d.is_finite() {
                continue;
            }
            let gap = self.track.signed_gap(ego_s, f.s);
            let ahead = gap >= -self.settings.beside;
            let share = speed.max(0.0) / self.speed.speed_at(f.s).max(1.0);
            let heading = self.track.sample(f.s).heading;
            let rel_yaw = wrap_angle(o.pose.yaw - heading);
            let lateral_speed = o.velocity.y * heading.cos() - o.velocity.x * heading.sin();
            let lateral_speed = if lateral_speed.is_finite() { lateral_speed } else { 0.0 };
            let shape = BoxShape::of(&o.footprint);
            let entry = Tracked { s: ego_s + gap, d: f.d, share, lateral_speed, rel_yaw, shape, ahead };
            if self.tracked.len() < MAX_OBSTACLES {
                self.tracked.push(entry);
            } else if let Some(far) = self
                .tracked
                .iter_mut()
                .max_by(|a, b| (a.s - ego_s).abs().total_cmp(&(b.s - ego_s).abs()))
                .filter(|far| (far.s - ego_s).abs() > (entry.s - ego_s).abs())
            {
                *far = entry;
            }
        }
    }

    /// Each tracked obstacle over the horizon: at its share of v* along the track, and across it moving
    /// sideways as now, fading (see [`Tracked`]), its body kept on the road.
    fn predict(&mut self) {
        let n = self.tracked.len();
        let dt = self.settings.dt;
        for (i, o) in self.tracked.iter().enumerate() {
            let mut s = o.s;
            for h in 0..=self.settings.horizon {
                let t = h as f64 * dt;
                let fade = (-t / LATERAL_FADE_S).exp();
                let p = self.track.sample(s);
                let drift = o.d + o.lateral_speed * LATERAL_FADE_S * (1.0 - fade);
                let (lo, hi) = (o.shape.half_width - p.width_right, p.width_left - o.shape.half_width);
                // Where it is already beyond that, it stays where it is.
                let d = if lo <= hi { drift.clamp(lo.min(o.d), hi.max(o.d)) } else { o.d };
                let v = o.share * self.speed.speed_at(s);
                let (x, y, heading) = self.track.to_world(s, d);
                self.predicted[h * n + i] = Predicted { s, d, v, pose: (x, y, heading + o.rel_yaw) };
                s += v * dt;
            }
        }
    }

    /// The exact clearance a plan from `start` must keep: `min_distance`, or, when another car is already
    /// closer than that (it cut in), the clearance now less [`ESCAPE_SLACK`]. A plan may then never
    /// bring the footprints closer than they are, and one that draws away is published instead of
    /// braking beside the car, which may be waiting for us to go.
    fn required_now(&self, start: &State) -> f64 {
        let now = self.clearance_at(0, start);
        let min_distance = self.settings.min_distance;
        if now > 0.0 && now < min_distance { now - ESCAPE_SLACK } else { min_distance }
    }

    /// The exact clearance this step's plans must keep, m: the safety check of both modes.
    pub fn required_clearance(&self) -> f64 {
        self.required
    }

    /// The smallest exact distance between the ego's footprint along `states` and every tracked
    /// obstacle's at the same step, m (see [`crate::safety`]), from the first planned step on: where the
    /// car is now no plan can change.
    pub(crate) fn clearance_of(&self, states: &[State]) -> f64 {
        let steps = states.iter().enumerate().take(self.settings.horizon + 1).skip(1);
        steps.map(|(h, s)| self.clearance_at(h, s)).fold(f64::INFINITY, f64::min)
    }

    /// The smallest exact distance between the ego's footprint at `s` and every tracked obstacle's at
    /// step h, m.
    fn clearance_at(&self, h: usize, s: &State) -> f64 {
        let n = self.tracked.len();
        (self.tracked.iter().zip(&self.predicted[h * n..(h + 1) * n]))
            .map(|(o, p)| box_distance(&self.ego_shape, (s[0], s[1], s[2]), &o.shape, p.pose))
            .fold(f64::INFINITY, f64::min)
    }

    /// The obstacles this step tracked (in range, nearest first is not guaranteed).
    pub fn obstacle_count(&self) -> usize {
        self.tracked.len()
    }

    /// Tracked obstacle i is not behind the ego (beside it counts as ahead).
    pub(crate) fn ahead(&self, i: usize) -> bool {
        self.tracked[i].ahead
    }

    /// Tracked obstacle i's box and its predicted pose at step h.
    pub(crate) fn obstacle_at(&self, i: usize, h: usize) -> (BoxShape, (f64, f64, f64)) {
        (self.tracked[i].shape, self.predicted[h * self.tracked.len() + i].pose)
    }

    /// Tracked obstacle i as predicted at step h in track coordinates: arc length (unwrapped from the
    /// ego's), offset and speed.
    pub fn obstacle_on_track(&self, i: usize, h: usize) -> (f64, f64, f64) {
        let p = self.predicted[h * self.tracked.len() + i];
        (p.s, p.d, p.v)
    }

    /// The speed the planners aim for at `s` on a line `d` m off the track's under the shift `gamma` (see
    /// [`target_speed`]), within the caller's ceiling.
    pub(crate) fn target_speed(&self, s: f64, d: f64, gamma: f64) -> f64 {
        target_speed(&self.track, &self.speed, &self.limit, s, d, gamma).min(self.ceiling)
    }

    /// Bounds every speed the planners aim for by `ceiling` m/s from the next step on (infinity: none).
    /// The reference speed is the track's; a caller with a schedule of its own (a goal to reach in a time
    /// window, a speed limit it learns on the way) lowers it here.
    pub fn set_speed_ceiling(&mut self, ceiling: f64) {
        self.ceiling = if ceiling.is_nan() { f64::INFINITY } else { ceiling.max(0.0) };
    }

    /// Keeps both modes to the line `offset` m off the track's (left positive) instead of the track's own,
    /// from the next step on: FD measures the cost of leaving a line from it and runs one candidate on it,
    /// SA's contouring follows it. A caller that wants a lane other than the track's (a goal in the next
    /// lane) sets it here.
    pub fn set_line_offset(&mut self, offset: f64) {
        self.line = if offset.is_finite() { offset } else { 0.0 };
    }

    /// The line kept to, m off the track's.
    pub(crate) fn line_offset(&self) -> f64 {
        self.line
    }
}

/// The speed to aim for at `s` on a line `d` m off the track's under the shift `gamma`: v* + gamma, no
/// faster than the car's friction `limit` there, or v* where that is lower (`acc` in a corner taken at
/// v* must not ask for more than the tyres give, see [`ForecastSettings::acc_grip_share`]); on the inside
/// of a corner, where the line's radius is the track's times (1 - kappa d), as much slower as the same
/// lateral grip asks.
fn target_speed(track: &Track, speed: &SpeedEnvelope, limit: &SpeedEnvelope, s: f64, d: f64, gamma: f64) -> f64 {
    let v = speed.speed_at(s);
    let inside = (1.0 - track.sample(s).curvature * d).clamp(0.25, 1.0);
    (v + gamma).clamp(0.0, limit.speed_at(s).max(v)) * inside.sqrt()
}

/// Lowers `speeds` (one per planning step of `dt` s, on `car`, on a line of `curvature` 1/m at each step)
/// where a later one could not be reached braking at `brake_share` of the grip the cornering leaves,
/// with the drag: a reference must leave the tracking its margin.
pub(crate) fn brake_in_time(speeds: &mut [f64], curvature: &[f64], car: &VehicleParams, brake_share: f64, dt: f64) {
    let share = brake_share.clamp(0.01, 1.0);
    for h in (0..speeds.len().saturating_sub(1)).rev() {
        let next = speeds[h + 1];
        // The grip left to a car of `share` of this one's grip.
        let lateral = next * next * curvature.get(h + 1).copied().unwrap_or(0.0);
        let grip = share * car.long_grip_left(lateral / share);
        speeds[h] = speeds[h].min(next + (grip + car.drag_decel_at(next)) * dt);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::speed_envelope;
    use crate::testutil::{car_at, ego_at};
    use lap_proto::Vec2;

    fn forecast() -> (Forecast, Arc<Track>) {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        let settings = ForecastSettings {
            horizon: 20,
            dt: 0.1,
            range: 150.0,
            beside: 3.0,
            min_distance: 0.3,
            acc_grip_share: 0.96,
            brake_share: 0.92,
            abortable_passes: true,
        };
        (Forecast::new(track.clone(), speed, &car, settings), track)
    }

    #[test]
    fn a_car_moving_sideways_is_predicted_to_go_on_then_hold_its_line_on_the_road() {
        let (mut forecast, track) = forecast();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        let h = forecast.settings().horizon;
        let t = h as f64 * forecast.settings().dt;
        // A car 20 m ahead in the left lane, moving across the track at `lateral` m/s (left positive).
        let mut predicted_end = |lateral: f64| {
            let mut car = car_at(&track, 1, 120.0, 3.0, 25.0);
            let (sin, cos) = car.pose.yaw.sin_cos();
            car.velocity = Vec2 { x: 25.0 * cos - lateral * sin, y: 25.0 * sin + lateral * cos };
            forecast.update(&ego, &[car]);
            forecast.obstacle_on_track(0, h).1
        };
        assert!((predicted_end(0.0) - 3.0).abs() < 1e-9);
        let drifting = 3.0 - 1.0 * LATERAL_FADE_S * (1.0 - (-t / LATERAL_FADE_S).exp());
        assert!((predicted_end(-1.0) - drifting).abs() < 0.02, "{} vs {drifting}", predicted_end(-1.0));
        // Never beyond the road: its body stays inside the left edge.
        let edge = track.sample(120.0).width_left - 0.5 * 1.85;
        assert!((predicted_end(10.0) - edge).abs() < 0.1, "{} vs {edge}", predicted_end(10.0));
    }

    #[test]
    fn reference_speeds_come_down_in_time_for_a_slower_target_ahead() {
        let car = VehicleParams::metagrandprix();
        let dt = 0.1;
        let shed = |speeds: &[f64], curvature: &[f64]| {
            let mut speeds = speeds.to_vec();
            brake_in_time(&mut speeds, curvature, &car, 0.92, dt);
            speeds
        };
        let mut flat = vec![40.0; 10];
        flat[9] = 20.0;
        let straight = shed(&flat, &[0.0; 10]);
        for h in 0..9 {
            let most = (0.92 * car.grip_long + car.drag_decel_at(straight[h + 1])) * dt;
            assert!((straight[h] - (straight[h + 1] + most).min(40.0)).abs() < 1e-9, "{straight:?}");
        }
        assert!(straight[0] < 40.0 && straight[9] == 20.0);
        // Cornering leaves less grip to brake with: the speeds come down sooner.
        let cornering = shed(&flat, &[0.01; 10]);
        assert!(cornering.iter().zip(&straight).take(9).all(|(c, s)| c < s), "{cornering:?} vs {straight:?}");
        // Speeds that any braking reaches are left alone.
        let reachable: Vec<f64> = (0..10).map(|h| 40.0 - 0.5 * h as f64).collect();
        assert_eq!(shed(&reachable, &[0.0; 10]), reachable);
    }

    #[test]
    fn on_the_inside_of_a_corner_the_target_is_as_much_slower_as_the_tighter_radius_asks() {
        let track = Track::builtin();
        let car = VehicleParams::metagrandprix();
        let speed = speed_envelope(&track, &car);
        let tightest = track.points().iter().max_by(|a, b| a.curvature.total_cmp(&b.curvature)).expect("points");
        let (s, kappa) = (tightest.s, tightest.curvature);
        assert!(kappa > 0.05, "a left-hand hairpin: {kappa}");
        let centre = target_speed(&track, &speed, &speed, s, 0.0, 0.0);
        let inside = 0.1 / kappa;
        let target = target_speed(&track, &speed, &speed, s, inside, 0.0);
        assert!((target - centre * 0.9f64.sqrt()).abs() < 1e-9, "{target} vs {centre}");
        // The outside of it is no faster than v*.
        assert_eq!(target_speed(&track, &speed, &speed, s, -inside, 0.0), centre);
    }
}
