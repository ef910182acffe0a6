//! The workspace's one integration-test binary: end-to-end runs through the real components.

mod alloc;
mod commonroad;
mod debian;
mod deploy;
mod embed;
mod fd;
mod lap;
mod layout;
mod observe;
mod pilot;
mod python;
#[cfg(feature = "qdrant-edge")]
mod qdrant;
mod race;
mod reliability;
mod ros;
mod sa;
mod switcher;
mod timing;
mod traffic;

/// A file of the shared data set, which lives beside the repository and is read by path.
pub fn shared(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared").join(path)
}

/// The ego on the builtin circuit's centre line at arc length `s`, heading along it at `speed`.
pub fn ego_on_builtin(stamp_ns: u64, s: f64, speed: f64) -> lap_proto::EgoState {
    let (x, y, yaw) = lap_planner::track::Track::builtin().to_world(s, 0.0);
    let pose = lap_proto::Pose2 { x, y, yaw };
    lap_proto::EgoState { stamp_ns, pose, speed, yaw_rate: 0.0, accel: 0.0, steer_angle: 0.0 }
}
