//! The pilot: one vehicle's LAP tick, the switcher's answers through the arbiter, the plan under the
//! decision in force, and a scene for the switcher when a trigger fires.
//!
//! planner-svc's control loop and the simulator's `lap` planner both drive this one type, so what the
//! evaluation measures is what the service runs; each adds only its own I/O (the service its inputs,
//! outbox and status, the simulator its switcher on the simulated clock).

use std::sync::Arc;

use lap_proto::{EgoState, Mode, ModeDecision, Obstacle, SceneSnapshot};

use crate::arbiter::{Applied, Arbiter, ArbiterConfig, Dropped};
use crate::plan::{ConfigError, Plan};
use crate::planner::Planner;
use crate::reference::SpeedEnvelope;
use crate::scene::{SceneTriggers, snapshot};
use crate::track::Track;

/// When scenes go to the switcher, and how its decisions are applied.
#[derive(Debug, Clone)]
pub struct PilotConfig {
    /// A scene at least this often, s (the paper's 1 Hz).
    pub scene_period_s: f64,
    /// A car first seen within this distance of the ego triggers a scene, m.
    pub detection_range_m: f64,
    pub arbiter: ArbiterConfig,
}

impl Default for PilotConfig {
    fn default() -> Self {
        Self { scene_period_s: 1.0, detection_range_m: 80.0, arbiter: ArbiterConfig::default() }
    }
}

/// What one tick did besides planning: the decision it planned under and why, and the scene for the
/// switcher if a trigger fired.
#[derive(Debug)]
pub struct Tick {
    pub applied: Applied,
    pub scene: Option<SceneSnapshot>,
}

/// One vehicle's planner, arbiter and scene triggers.
#[derive(Debug)]
pub struct Pilot {
    planner: Planner,
    arbiter: Arbiter,
    triggers: SceneTriggers,
    track: Arc<Track>,
    /// The planner's v*, which scenes report.
    speed: Arc<SpeedEnvelope>,
    /// The vehicle its scenes name.
    vehicle: String,
    scene_seq: u64,
}

impl Pilot {
    /// The pilot of `vehicle` around `planner`, which plans on `track` tracking `speed`.
    pub fn new(
        planner: Planner,
        track: Arc<Track>,
        speed: Arc<SpeedEnvelope>,
        vehicle: &str,
        config: &PilotConfig,
    ) -> Result<Self, ConfigError> {
        Ok(Self {
            planner,
            arbiter: Arbiter::new(config.arbiter.clone())?,
            triggers: SceneTriggers::new(config.scene_period_s, config.detection_range_m),
            track,
            speed,
            vehicle: vehicle.to_string(),
            scene_seq: 0,
        })
    }

    /// Hands a switcher decision to the arbiter at `now_ns` (the planner's clock): accepted, or why not.
    pub fn offer(&mut self, now_ns: u64, decision: &ModeDecision) -> Result<(), Dropped> {
        self.arbiter.offer(now_ns, decision)
    }

    /// One tick at `now_ns` for a fresh `ego` state among `obstacles`: the arbiter's decision, the plan
    /// under it (stamped with the state's stamp), and a scene when a trigger fires. `before_sa` runs once
    /// SA's solve is certain and before it starts (under an SA decision, before FD's step too), so that a
    /// service can answer from its last plan while the solve takes its milliseconds.
    pub fn tick(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], before_sa: impl FnOnce()) -> Tick {
        let applied = self.arbiter.decide(now_ns, ego, obstacles, &self.track);
        let mut before_sa = Some(before_sa);
        let mut before = || before_sa.take().map_or((), |f| f());
        if applied.decision.mode == Mode::Sa {
            before();
        }
        let feasible = self.planner.step_with(ego.stamp_ns, ego, obstacles, applied.decision, before).stats.feasible;
        let scene = self.triggers.check(now_ns, ego, obstacles, feasible).map(|trigger| {
            self.scene_seq += 1;
            let (track, speed) = (&self.track, &self.speed);
            snapshot(self.scene_seq, now_ns, &self.vehicle, trigger, ego, obstacles, track, speed, applied.decision)
        });
        Tick { applied, scene }
    }

    /// The minimal-risk plan for a fresh `ego` state when the obstacle list is stale: braking to a stop in
    /// the lane the car is in, around the last obstacles known.
    pub fn stop_in_lane(&mut self, ego: &EgoState, obstacles: &[Obstacle]) -> &Plan {
        self.planner.stop_in_lane(ego.stamp_ns, ego, obstacles)
    }

    /// The plan of the last tick.
    pub fn plan(&self) -> &Plan {
        self.planner.plan()
    }

    /// The planner, e.g. to record SA's subproblems.
    pub fn planner_mut(&mut self) -> &mut Planner {
        &mut self.planner
    }

    /// The arbiter, for its counters.
    pub fn arbiter(&self) -> &Arbiter {
        &self.arbiter
    }
}

#[cfg(test)]
mod tests {
    use lap_proto::{DecisionSource, SpeedCommand, Trigger};

    use super::*;
    use crate::fd::FdConfig;
    use crate::plan::Decision;
    use crate::reference::speed_envelope;
    use crate::sa::SaConfig;
    use crate::track::SegmentKind;
    use crate::vehicle::VehicleParams;

    const S: u64 = 1_000_000_000;
    const T0: u64 = 1_000 * S;

    fn pilot() -> (Pilot, Arc<Track>) {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car.with_grip_share(0.92)));
        let clock = crate::clock::monotonic_ns;
        let planner = Planner::new(track.clone(), speed.clone(), car, FdConfig::default(), SaConfig::default(), clock)
            .expect("defaults are valid");
        (Pilot::new(planner, track.clone(), speed, "ego", &PilotConfig::default()).expect("defaults"), track)
    }

    #[test]
    fn a_tick_plans_under_the_decision_offered_and_sends_its_scenes() {
        let (mut pilot, track) = pilot();
        let straight = (track.segments().iter())
            .filter(|g| g.kind == SegmentKind::Straight)
            .max_by(|a, b| a.length().total_cmp(&b.length()))
            .expect("the builtin has straights");
        let mut ego = crate::testutil::ego_at(&track, straight.s_start + 200.0, 0.0, 40.0);
        let mut solves = 0;
        // No switcher yet: the rules, FD on a clear straight, and the first scene.
        ego.stamp_ns = T0;
        let tick = pilot.tick(T0, &ego, &[], || solves += 1);
        assert_eq!((tick.applied.decision.mode, solves, pilot.plan().stats.mode), (Mode::Fd, 0, Mode::Fd));
        let scene = tick.scene.expect("the first tick sends a scene");
        assert_eq!((scene.seq, scene.trigger, scene.vehicle.as_str()), (1, Trigger::Periodic, "ego"));
        // An SA answer to it: once the rules' FD has been held its dwell time, the tick plans in SA (and
        // says so before SA's solve), and sends the next periodic scene.
        let answer = ModeDecision {
            seq: 1,
            scene_seq: 1,
            stamp_ns: T0,
            mode: Mode::Sa,
            speed: SpeedCommand::Keep,
            source: DecisionSource::Llm,
            latency_ms: 0.0,
            reasoning: String::new(),
        };
        pilot.offer(T0, &answer).expect("a fresh answer");
        ego.stamp_ns = T0 + S / 100;
        let tick = pilot.tick(ego.stamp_ns, &ego, &[], || solves += 1);
        assert_eq!((tick.applied.decision.mode, solves), (Mode::Fd, 0), "the rules' FD within its dwell");
        assert!(tick.scene.is_none(), "no trigger within the period");
        ego.stamp_ns = T0 + S + S / 100;
        let tick = pilot.tick(ego.stamp_ns, &ego, &[], || solves += 1);
        assert_eq!(tick.applied.decision, Decision { mode: Mode::Sa, speed: SpeedCommand::Keep });
        assert_eq!((solves, pilot.plan().stats.mode, pilot.plan().trajectory.stamp_ns), (1, Mode::Sa, ego.stamp_ns));
        let scene = tick.scene.expect("the periodic scene");
        assert_eq!((scene.seq, scene.trigger, scene.current_mode), (2, Trigger::Periodic, Mode::Sa));
        // A car coming into range triggers the next scene at once.
        let car = crate::testutil::car_at(&track, 7, straight.s_start + 260.0, 0.0, 30.0);
        ego.stamp_ns += S / 100;
        let scene = pilot.tick(ego.stamp_ns, &ego, &[car], || {}).scene.expect("a scene for the new car");
        assert_eq!((scene.seq, scene.trigger), (3, Trigger::NewObstacle));
    }
}
