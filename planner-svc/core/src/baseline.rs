//! CF-PP, the paper's "CF-based PP" baseline (CARLA's built-in planner): pure pursuit on the reference
//! line, car following behind the leader in its lane, and the reference speed when the lane is clear.
//! It never changes lanes, so a slower car ahead caps its speed: that is the point of the baseline.

use std::sync::Arc;

use lap_proto::{ControlCommand, EgoState, Obstacle};

use crate::control::{GapKeeping, PurePursuit, speed_accel};
use crate::reference::SpeedEnvelope;
use crate::track::Track;
use crate::vehicle::{VehicleParams, actuate};

/// Settings of the CF-PP baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct CfPpConfig {
    pub pursuit: PurePursuit,
    pub gap: GapKeeping,
    /// Fraction of the reference speed v* it drives at when the lane is clear.
    pub speed_scale: f64,
    /// How far ahead it looks for v*, s (so it brakes for corners in time).
    pub speed_preview: f64,
    /// Time constant of speed tracking, s.
    pub speed_time_constant: f64,
    /// A car whose centre is within this lateral distance of ours is in our lane, m.
    pub lane_half_width: f64,
    /// Cars farther than this are ignored, m.
    pub detection_range: f64,
}

impl Default for CfPpConfig {
    fn default() -> Self {
        Self {
            pursuit: PurePursuit::default(),
            gap: GapKeeping::default(),
            speed_scale: 0.9,
            speed_preview: 0.35,
            speed_time_constant: 0.5,
            lane_half_width: 2.6,
            detection_range: 150.0,
        }
    }
}

/// The CF-PP planner of one vehicle.
#[derive(Debug, Clone)]
pub struct CfPp {
    track: Arc<Track>,
    speed: Arc<SpeedEnvelope>,
    car: VehicleParams,
    config: CfPpConfig,
    hint: Option<usize>,
}

impl CfPp {
    pub fn new(track: Arc<Track>, speed: Arc<SpeedEnvelope>, car: VehicleParams, config: CfPpConfig) -> Self {
        Self { track, speed, car, config, hint: None }
    }

    /// One control step: the command for `ego` among `obstacles`.
    pub fn step(&mut self, ego: &EgoState, obstacles: &[Obstacle]) -> ControlCommand {
        let (x, y, yaw, v) = (ego.pose.x, ego.pose.y, ego.pose.yaw, ego.speed);
        let at = self.track.project(x, y, self.hint);
        self.hint = Some(at.index);
        let c = &self.config;
        let target = c.speed_scale * self.speed.speed_at(at.s + v.max(0.0) * c.speed_preview);
        let mut accel = speed_accel(v, target, c.speed_time_constant);
        if let Some((gap, lead_speed)) = self.leader(&at, ego, obstacles) {
            accel = accel.min(c.gap.accel_limit(v, gap, lead_speed));
        }
        let steer = c.pursuit.steer_on_track(&self.track, &at, (x, y, yaw), v, 0.0, self.car.wheelbase);
        actuate(&self.car, ego.stamp_ns, v, accel, steer)
    }

    /// The nearest car ahead in our lane: (bumper-to-bumper gap m, its speed along the track m/s).
    fn leader(&self, at: &crate::track::Frenet, ego: &EgoState, obstacles: &[Obstacle]) -> Option<(f64, f64)> {
        let c = &self.config;
        obstacles
            .iter()
            .filter_map(|o| {
                let (dx, dy) = (o.pose.x - ego.pose.x, o.pose.y - ego.pose.y);
                if dx.hypot(dy) > c.detection_range {
                    return None;
                }
                let pose = (ego.pose.x, ego.pose.y, ego.pose.yaw);
                let (of, lead_speed) = self.track.place(at, pose, (o.pose.x, o.pose.y), (o.velocity.x, o.velocity.y));
                let gap = self.track.signed_gap(at.s, of.s);
                if gap <= 0.0 || (of.d - at.d).abs() > c.lane_half_width {
                    return None;
                }
                let bumpers = 0.5 * self.car.length + o.footprint.bounding_radius();
                Some((gap - bumpers, lead_speed))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }
}
