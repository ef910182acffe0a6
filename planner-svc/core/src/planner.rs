//! The planner's one entry point: `Planner::step(now, &ego, &obstacles, decision) -> &Plan`.
//!
//! Architecture invariant: `step` does no I/O, reads no clock but the injected compute clock, allocates
//! nothing after construction, never panics, and reports "infeasible" as a value in the plan's stats.

use std::sync::Arc;

use lap_proto::{
    AckermannCommand, ControlCommand, EgoState, Mode, Obstacle, SpeedCommand, Trajectory, TrajectoryPoint,
};

use crate::clock::MonotonicNs;
use crate::fd::{FdConfig, FdPlanner, MAX_SPEED_LEVELS};
use crate::math::wrap_angle;
use crate::reference::SpeedEnvelope;
use crate::sa::{SaConfig, SaPlanner};
use crate::track::Track;
use crate::vehicle::{Action, State, VehicleParams, actuate};

/// A planner setting that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{0} must be within 1..={2}, got {1}")]
    Count(&'static str, usize, usize),
    #[error(
        "fd.speed_levels must hold at most {MAX_SPEED_LEVELS} shares of v* within [0, 1.5], 0 (braking) among them"
    )]
    SpeedLevels,
    #[error("{0} must be a positive number, got {1}")]
    NotPositive(&'static str, f64),
    #[error("{0} must be a non-negative number, got {1}")]
    Negative(&'static str, f64),
    #[error("sa.d_safe ({d_safe} m) must exceed the safety check's fd.min_distance ({min_distance} m)")]
    SafeDistance { d_safe: f64, min_distance: f64 },
    #[error("the SA solver cannot be built: {0}")]
    Solver(String),
    #[error("{0} is not set")]
    Unset(&'static str),
    /// A setting outside the planner (the simulated world's) that cannot work.
    #[error("{0}")]
    Invalid(String),
}

/// The switcher's command vector c = {c1, c2}, as the planner applies it. Its text (and JSON) form is
/// `mode/speed`, e.g. `fd/acc`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", try_from = "String")]
pub struct Decision {
    pub mode: Mode,
    pub speed: SpeedCommand,
}

impl Default for Decision {
    fn default() -> Self {
        Self { mode: Mode::Fd, speed: SpeedCommand::Keep }
    }
}

impl std::fmt::Display for Decision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.mode, self.speed)
    }
}

impl std::str::FromStr for Decision {
    type Err = String;

    /// `fd/acc`, `sa/keep`, ...
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (mode, speed) = s.split_once('/').ok_or_else(|| format!("{s:?} is not MODE/SPEED (e.g. fd/acc)"))?;
        Ok(Self { mode: mode.parse().map_err(|e| format!("{e}"))?, speed: speed.parse().map_err(|e| format!("{e}"))? })
    }
}

impl From<Decision> for String {
    fn from(d: Decision) -> Self {
        d.to_string()
    }
}

impl TryFrom<String> for Decision {
    type Error = String;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

/// What one step reports about itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanStats {
    /// The mode that produced the plan.
    pub mode: Mode,
    /// A candidate kept the safety distance from every obstacle over the whole horizon.
    pub feasible: bool,
    /// Compute time of the step by the injected clock, ns.
    pub solve_ns: u64,
    /// Candidates rolled out.
    pub candidates: usize,
    /// Of those, the ones that kept the safety distance.
    pub feasible_candidates: usize,
    /// Obstacles the mode took into account.
    pub obstacles: usize,
    /// Smallest distance to an obstacle along the chosen plan, as the mode measures it (FD: between
    /// centre points), m; infinite with no obstacle near.
    pub min_clearance: f64,
    /// Smallest exact distance between the footprints along the published plan, m (the safety check);
    /// infinite with no obstacle near.
    pub exact_clearance: f64,
    /// The exact clearance the safety check asked of this step's plans, m: `min_distance`, or less where a
    /// car is closer already (see [`crate::fd::ESCAPE_SLACK`]). A plan below it failed the check.
    pub required_clearance: f64,
    /// The mode's choice failed the safety check and was replaced by braking.
    pub replaced: bool,
    /// The chosen candidate's target lateral offset, m, and its speed level (1 = the reference); for SA,
    /// the offset and share of v* at the horizon's end.
    pub target_offset: f64,
    pub speed_level: f64,
    /// SA's alternating-minimisation iterations, and the primal solves among them that failed (0 in FD).
    pub iterations: usize,
    pub failed_solves: usize,
}

impl PlanStats {
    /// The plan passed the safety check: it keeps the exact clearance the check asked of it.
    pub fn passed_check(&self) -> bool {
        self.exact_clearance >= self.required_clearance
    }
}

/// A plan: the command to apply now, the trajectory it expects to drive, and its stats.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub control: ControlCommand,
    pub trajectory: Trajectory,
    pub stats: PlanStats,
    /// The motion's first action and its step, s (for `ackermann_at`).
    first: Action,
    dt: f64,
}

impl Plan {
    /// An empty plan with room for `points` trajectory points, so steps only overwrite it.
    pub fn with_capacity(points: usize) -> Self {
        Self {
            control: ControlCommand::coast(0),
            trajectory: Trajectory { stamp_ns: 0, mode: Mode::Fd, points: Vec::with_capacity(points) },
            stats: PlanStats {
                mode: Mode::Fd,
                feasible: false,
                solve_ns: 0,
                candidates: 0,
                feasible_candidates: 0,
                obstacles: 0,
                min_clearance: f64::INFINITY,
                exact_clearance: f64::INFINITY,
                required_clearance: 0.0,
                replaced: false,
                target_offset: 0.0,
                speed_level: 1.0,
                iterations: 0,
                failed_solves: 0,
            },
            first: Action::zeros(),
            dt: 0.0,
        }
    }

    /// The Ackermann command of this plan's first action for `ego` (speed and wheel angle as planned, the
    /// acceleration that reaches the speed in one step).
    pub fn ackermann_at(&self, ego: &EgoState) -> AckermannCommand {
        AckermannCommand {
            stamp_ns: ego.stamp_ns,
            steering_angle: self.first[1],
            steering_angle_velocity: 0.0,
            speed: self.first[0],
            acceleration: if self.dt > 0.0 { ((self.first[0] - ego.speed.max(0.0)) / self.dt).abs() } else { 0.0 },
            jerk: 0.0,
        }
    }

    /// The command of this plan's first action for `ego` (the acceleration that reaches its speed in one
    /// step, its wheel angle), stamped with the state's stamp: what the plan asks of the car now, for a
    /// state newer than the one it was planned from.
    pub fn control_at(&self, car: &VehicleParams, ego: &EgoState) -> ControlCommand {
        let accel = if self.dt > 0.0 { (self.first[0] - ego.speed.max(0.0)) / self.dt } else { 0.0 };
        actuate(car, ego.stamp_ns, ego.speed, accel, self.first[1])
    }

    /// Writes a planned motion: the command from its first action, the trajectory of its states, each
    /// point with the speed of the action that leaves it. `states` has one more entry than `actions`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn write(
        &mut self,
        mode: Mode,
        now_ns: u64,
        car: &VehicleParams,
        ego: &EgoState,
        dt: f64,
        states: &[State],
        actions: &[Action],
    ) {
        self.trajectory.stamp_ns = now_ns;
        self.trajectory.mode = mode;
        self.trajectory.points.clear();
        self.stats.mode = mode;
        (self.first, self.dt) = (actions.first().copied().unwrap_or_else(|| Action::new(0.0, ego.steer_angle)), dt);
        self.control = ControlCommand { stamp_ns: now_ns, ..self.control_at(car, ego) };
        for (h, s) in states.iter().enumerate() {
            let v = actions.get(h).or(actions.last()).map_or(0.0, |a| a[0]);
            if self.trajectory.points.len() < self.trajectory.points.capacity() {
                self.trajectory.points.push(TrajectoryPoint {
                    t: h as f64 * dt,
                    x: s[0],
                    y: s[1],
                    yaw: wrap_angle(s[2]),
                    v,
                });
            }
        }
    }
}

/// The hybrid planner of one vehicle: FD and SA, and the fallback between them.
///
/// Every step runs FD (its candidates are also SA's seeds). Under a decision for SA, SA plans next and
/// its plan goes out if it passes the safety check; else FD's does (flagged `replaced`). Under a decision
/// for FD, FD's plan goes out unless it fails the check, in which case SA tries, and its plan goes out
/// if it passes. FD's own fallback is its safest braking candidate. A planner made [`Planner::alone`]
/// drives each mode by itself, as the paper compares them: FD never asks SA, and an SA plan that fails
/// the check is replaced by FD's braking to a stop in the lane, not by FD's plan.
#[derive(Debug)]
pub struct Planner {
    fd: FdPlanner,
    sa: SaPlanner,
    use_sa: bool,
    alone: bool,
}

impl Planner {
    /// A planner for `car` on `track` tracking `speed`; fails on settings that cannot work.
    pub fn new(
        track: Arc<Track>,
        speed: Arc<SpeedEnvelope>,
        car: VehicleParams,
        fd: FdConfig,
        sa: SaConfig,
        clock: MonotonicNs,
    ) -> Result<Self, ConfigError> {
        let (horizon, dt, min_distance) = (fd.horizon, fd.dt, fd.min_distance);
        let fd = FdPlanner::new(track.clone(), speed.clone(), car.clone(), fd, clock)?;
        let sa = SaPlanner::new(track, car, sa, horizon, dt, min_distance, clock)?;
        Ok(Self { fd, sa, use_sa: false, alone: false })
    }

    /// This planner with each mode by itself (no fallback to the other one).
    pub fn alone(self) -> Self {
        Self { alone: true, ..self }
    }

    /// One planning step at vehicle time `now_ns` for `ego` among `obstacles`, under `decision`.
    pub fn step(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], decision: Decision) -> &Plan {
        self.step_with(now_ns, ego, obstacles, decision, || {})
    }

    /// As `step`, calling `before_sa` once SA's solve is certain and before it starts (under an SA
    /// decision, or when FD's plan fails the safety check): a service that cannot wait milliseconds for
    /// the solve answers from its last plan there.
    pub fn step_with(
        &mut self,
        now_ns: u64,
        ego: &EgoState,
        obstacles: &[Obstacle],
        decision: Decision,
        before_sa: impl FnOnce(),
    ) -> &Plan {
        let fd_safe = self.fd.step(now_ns, ego, obstacles, decision.speed).stats.passed_check();
        self.use_sa = false;
        if decision.mode == Mode::Sa || (!fd_safe && !self.alone) {
            before_sa();
            let gamma = self.fd.speed_shift(decision.speed);
            let sa_safe = self.sa.step(now_ns, ego, &self.fd, gamma).stats.passed_check();
            self.use_sa = sa_safe;
            if sa_safe {
                self.fd.forget_line();
            } else if decision.mode == Mode::Sa {
                if self.alone {
                    self.fd.stop_in_lane(now_ns, ego, obstacles);
                }
                self.fd.mark_replacing();
            }
        }
        self.plan()
    }

    /// The minimal-risk step, for when the obstacles known are stale: FD's braking to a stop in the lane
    /// the car is in, within the grip, kept clear of `obstacles` (the last ones known) where it can be.
    pub fn stop_in_lane(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle]) -> &Plan {
        self.use_sa = false;
        self.fd.stop_in_lane(now_ns, ego, obstacles)
    }

    /// The plan of the last step.
    pub fn plan(&self) -> &Plan {
        if self.use_sa { self.sa.plan() } else { self.fd.plan() }
    }

    /// Bounds every speed either mode aims for (see [`FdPlanner::set_speed_ceiling`]).
    pub fn set_speed_ceiling(&mut self, ceiling: f64) {
        self.fd.set_speed_ceiling(ceiling);
    }

    /// Keeps both modes to a line off the track's (see [`FdPlanner::set_line_offset`]).
    pub fn set_line_offset(&mut self, offset: f64) {
        self.fd.set_line_offset(offset);
    }

    /// The FD settings in use.
    pub fn fd_config(&self) -> &FdConfig {
        self.fd.config()
    }

    /// The SA planner (its settings, and recording of its subproblems).
    pub fn sa(&mut self) -> &mut SaPlanner {
        &mut self.sa
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::frozen_ns;
    use crate::reference::speed_envelope;
    use crate::testutil::{car_at, ego_at};

    #[test]
    fn a_decision_reads_and_writes_as_mode_slash_speed() {
        let d: Decision = "sa/acc".parse().expect("a command");
        assert_eq!(d, Decision { mode: Mode::Sa, speed: SpeedCommand::Acc });
        assert_eq!(d.to_string(), "sa/acc");
        assert_eq!(serde_json::to_string(&d).expect("json"), "\"sa/acc\"");
        assert_eq!(serde_json::from_str::<Decision>("\"fd/dec\"").expect("json").speed, SpeedCommand::Dec);
        for bad in ["sa", "sa/fast", "xx/acc", ""] {
            assert!(bad.parse::<Decision>().is_err(), "{bad:?} read as a command");
        }
    }

    #[test]
    fn the_ackermann_command_is_the_first_planned_action() {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        let mut planner =
            Planner::new(track.clone(), speed, car.clone(), FdConfig::default(), SaConfig::default(), frozen_ns)
                .expect("valid settings");
        let ego = EgoState { stamp_ns: 1_000_000_000, ..ego_at(&track, 100.0, 0.0, 30.0) };
        let plan = planner.step(ego.stamp_ns, &ego, &[], Decision { mode: Mode::Fd, speed: SpeedCommand::Keep });
        let drive = plan.ackermann_at(&ego);
        assert_eq!(drive.stamp_ns, ego.stamp_ns);
        assert!((drive.steering_angle - plan.control.steer * car.max_steer).abs() < 1e-9, "{drive:?}");
        // Accelerating on a free straight: a faster speed than now, reached at the acceleration given.
        let dt = FdConfig::default().dt;
        assert!(drive.speed > ego.speed && plan.control.throttle > 0.0, "{drive:?}");
        assert!((drive.acceleration - (drive.speed - ego.speed) / dt).abs() < 1e-9, "{drive:?}");
        // The same action for a later state: the plan's own command for its state; brakes for a state a
        // tick later already faster than the planned speed.
        assert_eq!(plan.control_at(&car, &ego), plan.control);
        let later = EgoState { stamp_ns: ego.stamp_ns + 10_000_000, speed: drive.speed + 2.0, ..ego };
        let command = plan.control_at(&car, &later);
        assert_eq!((command.stamp_ns, command.steer), (later.stamp_ns, plan.control.steer));
        assert!(command.brake > 0.0 && command.throttle == 0.0, "{command:?}");
    }

    #[test]
    fn a_planner_alone_never_falls_back_to_the_other_mode() {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        let make = || {
            Planner::new(track.clone(), speed.clone(), car.clone(), FdConfig::default(), SaConfig::default(), frozen_ns)
                .expect("valid settings")
        };
        // 40 m/s with a stopped car 6 m ahead in the lane: no plan can pass the check.
        let ego = EgoState { stamp_ns: 1_000_000_000, ..ego_at(&track, 100.0, 0.0, 40.0) };
        let blocked = [Obstacle { stamp_ns: ego.stamp_ns, ..car_at(&track, 1, 110.0, 0.0, 0.0) }];
        let fd = Decision { mode: Mode::Fd, speed: SpeedCommand::Keep };
        let sa_asked = |planner: &mut Planner, decision| {
            let mut asked = false;
            let plan = planner.step_with(ego.stamp_ns, &ego, &blocked, decision, || asked = true);
            (asked, plan.stats.mode, plan.stats.passed_check(), plan.stats.replaced, plan.control)
        };
        let (asked, mode, passed, ..) = sa_asked(&mut make(), fd);
        assert!(asked && !passed, "FD fails the check and asks SA: {mode:?}");
        let (asked, mode, ..) = sa_asked(&mut make().alone(), fd);
        assert!(!asked && mode == Mode::Fd, "FD alone never asks SA");
        // SA alone, failing too: FD's braking to a stop in the lane goes out, flagged as a replacement.
        let sa = Decision { mode: Mode::Sa, speed: SpeedCommand::Keep };
        let (asked, mode, passed, replaced, control) = sa_asked(&mut make().alone(), sa);
        assert!(asked && !passed && mode == Mode::Fd && replaced, "{mode:?} {passed} {replaced}");
        assert!(control.brake > 0.0 && control.throttle == 0.0, "{control:?}");
    }
}
