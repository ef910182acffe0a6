//! When the planner asks the switcher, and what it tells it: the paper's triggers (sec. III-C: the
//! switcher runs at 1 Hz and on obstacle detection) and the scene snapshot it is sent. planner-svc and
//! the simulator's LAP planner both ask through this, so they ask alike.

use lap_proto::{EgoState, MAX_OBSTACLES, Obstacle, SceneSnapshot, Trigger};

use crate::plan::Decision;
use crate::reference::SpeedEnvelope;
use crate::track::Track;

/// Decides, tick by tick, whether a scene goes to the switcher now and why.
#[derive(Debug, Clone)]
pub struct SceneTriggers {
    period_ns: u64,
    detection_range_m: f64,
    last_ns: Option<u64>,
    /// Ids of the obstacles within the detection range at the last tick.
    seen: Vec<u64>,
}

impl SceneTriggers {
    /// A scene every `period_s`, and at once for a car newly within `detection_range_m` (centre
    /// distance) or a plan that is not feasible.
    pub fn new(period_s: f64, detection_range_m: f64) -> Self {
        Self {
            period_ns: (period_s * 1e9) as u64,
            detection_range_m,
            last_ns: None,
            seen: Vec::with_capacity(MAX_OBSTACLES),
        }
    }

    /// The trigger of the tick at `now_ns` whose plan for `ego` among `obstacles` was `feasible`, if a
    /// scene is due. Allocates nothing.
    pub fn check(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], feasible: bool) -> Option<Trigger> {
        let range = self.detection_range_m;
        let near = |o: &&Obstacle| (o.pose.x - ego.pose.x).hypot(o.pose.y - ego.pose.y) <= range;
        let new_near = obstacles.iter().filter(near).any(|o| !self.seen.contains(&o.id));
        self.seen.clear();
        self.seen.extend(obstacles.iter().filter(near).map(|o| o.id).take(MAX_OBSTACLES));
        let trigger = if !feasible {
            Some(Trigger::FdInfeasible)
        } else if new_near {
            Some(Trigger::NewObstacle)
        } else if self.last_ns.is_none_or(|last| now_ns.saturating_sub(last) >= self.period_ns) {
            Some(Trigger::Periodic)
        } else {
            None
        };
        if trigger.is_some() {
            self.last_ns = Some(now_ns);
        }
        trigger
    }
}

/// The scene the switcher is sent: `ego` among `obstacles` on `track` at `now_ns`, under `decision`,
/// with the reference speed of `speed` where the ego is.
#[allow(clippy::too_many_arguments)]
pub fn snapshot(
    seq: u64,
    now_ns: u64,
    vehicle: &str,
    trigger: Trigger,
    ego: &EgoState,
    obstacles: &[Obstacle],
    track: &Track,
    speed: &SpeedEnvelope,
    decision: Decision,
) -> SceneSnapshot {
    let context = track.context(ego.pose.x, ego.pose.y);
    SceneSnapshot {
        seq,
        stamp_ns: now_ns,
        vehicle: vehicle.to_string(),
        trigger,
        ego: *ego,
        obstacles: obstacles.to_vec(),
        reference_speed: speed.speed_at(context.s),
        track: context,
        current_mode: decision.mode,
        current_speed: decision.speed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{car_at, ego_at};

    #[test]
    fn scenes_come_at_the_period_for_new_cars_in_range_and_for_infeasible_plans() {
        let track = Track::builtin();
        let mut triggers = SceneTriggers::new(1.0, 60.0);
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        // Car 7 within the range, car 8 beyond it.
        let cars = [car_at(&track, 7, 140.0, 0.0, 20.0), car_at(&track, 8, 300.0, 0.0, 20.0)];
        let (near, far, none) = (&cars[..1], &cars[1..], &[][..]);
        let ms = 1_000_000;
        assert_eq!(triggers.check(0, &ego, far, true), Some(Trigger::Periodic), "the first tick");
        assert_eq!(triggers.check(10 * ms, &ego, far, true), None, "nothing new, before the period");
        assert_eq!(triggers.check(20 * ms, &ego, &cars, true), Some(Trigger::NewObstacle));
        assert_eq!(triggers.check(30 * ms, &ego, near, true), None, "the same car again");
        assert_eq!(triggers.check(40 * ms, &ego, near, false), Some(Trigger::FdInfeasible));
        assert_eq!(triggers.check(1039 * ms, &ego, near, true), None, "a period after the last scene: not yet");
        assert_eq!(triggers.check(1040 * ms, &ego, near, true), Some(Trigger::Periodic));
        // A car that left the range and came back is new again.
        assert_eq!(triggers.check(1050 * ms, &ego, none, true), None);
        assert_eq!(triggers.check(1060 * ms, &ego, near, true), Some(Trigger::NewObstacle));
    }

    #[test]
    fn the_snapshot_carries_the_reference_speed_where_the_ego_is_and_the_decision_in_force() {
        let track = Track::builtin();
        let speed = crate::reference::speed_envelope(&track, &crate::vehicle::VehicleParams::metagrandprix());
        let ego = ego_at(&track, 250.0, 1.0, 30.0);
        let decision = Decision { mode: lap_proto::Mode::Sa, speed: lap_proto::SpeedCommand::Dec };
        let obstacles = [car_at(&track, 3, 280.0, 0.0, 20.0)];
        let scene = snapshot(4, 5, "car-1", Trigger::NewObstacle, &ego, &obstacles, &track, &speed, decision);
        assert_eq!((scene.seq, scene.stamp_ns, scene.vehicle.as_str()), (4, 5, "car-1"));
        assert_eq!((scene.current_mode, scene.current_speed), (decision.mode, decision.speed));
        assert!((scene.track.s - 250.0).abs() < 0.5, "{:?}", scene.track);
        assert_eq!(scene.reference_speed, speed.speed_at(scene.track.s));
        assert_eq!(scene.obstacles, obstacles);
    }
}
