//! Scenes for the unit tests: the ego and other cars placed on a track by arc length and offset.

use lap_proto::{EgoState, Footprint, Obstacle, Pose2, Vec2};

use crate::track::Track;

/// The ego at (s, d) on `track`, heading along it at `speed`.
pub fn ego_at(track: &Track, s: f64, d: f64, speed: f64) -> EgoState {
    let (x, y, yaw) = track.to_world(s, d);
    EgoState { stamp_ns: 0, pose: Pose2 { x, y, yaw }, speed, yaw_rate: 0.0, accel: 0.0, steer_angle: 0.0 }
}

/// A MetaGrandPrix-sized car `id` at (s, d) on `track`, driving along it at `speed`.
pub fn car_at(track: &Track, id: u64, s: f64, d: f64, speed: f64) -> Obstacle {
    let (x, y, yaw) = track.to_world(s, d);
    Obstacle {
        id,
        stamp_ns: 0,
        pose: Pose2 { x, y, yaw },
        velocity: Vec2 { x: speed * yaw.cos(), y: speed * yaw.sin() },
        footprint: Footprint::Box { length: 4.69, width: 1.85 },
    }
}
