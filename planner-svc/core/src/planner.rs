//! The planner's one entry point: `Planner::step(now, &ego, &obstacles, decision) -> &Plan`.
//!
//! Architecture invariant: `step` does no I/O, reads no clock but the injected compute clock, allocates
//! nothing after construction, never panics, and reports "infeasible" as a value in the plan's stats.

use std::sync::Arc;

use lap_proto::{EgoState, Mode, Obstacle};

use crate::clock::MonotonicNs;
use crate::fd::{FdConfig, FdPlanner};
use crate::forecast::Forecast;
use crate::plan::{ConfigError, Decision, Plan};
use crate::reference::SpeedEnvelope;
use crate::sa::{SaConfig, SaPlanner};
use crate::track::Track;
use crate::vehicle::VehicleParams;

/// The hybrid planner of one vehicle: FD and SA, and the fallback between them.
///
/// Every step updates the forecast both modes plan against ([`Forecast`]) and runs FD (its candidates are
/// also SA's seeds). Under a decision for SA, SA plans next and its plan goes out if it passes the safety
/// check; else FD's does (flagged `replaced`). Under a decision for FD, FD's plan goes out unless it fails
/// the check, in which case SA tries, and its plan goes out if it passes. FD's own fallback is its safest braking candidate. A planner made [`Planner::alone`]
/// drives each mode by itself, as the paper compares them: FD never asks SA, and an SA plan that fails
/// the check is replaced by FD's braking to a stop in the lane, not by FD's plan.
#[derive(Debug)]
pub struct Planner {
    forecast: Forecast,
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
        let settings = fd.forecast();
        let candidates = fd.candidates();
        let fd = FdPlanner::new(track.clone(), car.clone(), fd, clock)?;
        let sa = SaPlanner::new(track.clone(), car.clone(), sa, &settings, candidates, clock)?;
        let forecast = Forecast::new(track, speed, &car, settings);
        Ok(Self { forecast, fd, sa, use_sa: false, alone: false })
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
        self.forecast.update(ego, obstacles);
        let fd_safe = self.fd.step(now_ns, ego, &self.forecast, decision.speed).stats.passed_check();
        self.use_sa = false;
        if decision.mode == Mode::Sa || (!fd_safe && !self.alone) {
            before_sa();
            let gamma = self.fd.speed_shift(decision.speed);
            let sa_safe = self.sa.step(now_ns, ego, &self.forecast, &self.fd, gamma).stats.passed_check();
            self.use_sa = sa_safe;
            if sa_safe {
                self.fd.forget_line();
            } else if decision.mode == Mode::Sa {
                if self.alone {
                    self.fd.stop_in_lane(now_ns, ego, &self.forecast);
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
        self.forecast.update(ego, obstacles);
        self.fd.stop_in_lane(now_ns, ego, &self.forecast)
    }

    /// The plan of the last step.
    pub fn plan(&self) -> &Plan {
        if self.use_sa { self.sa.plan() } else { self.fd.plan() }
    }

    /// Bounds every speed either mode aims for (see [`Forecast::set_speed_ceiling`]).
    pub fn set_speed_ceiling(&mut self, ceiling: f64) {
        self.forecast.set_speed_ceiling(ceiling);
    }

    /// Keeps both modes to a line off the track's (see [`Forecast::set_line_offset`]).
    pub fn set_line_offset(&mut self, offset: f64) {
        self.forecast.set_line_offset(offset);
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
    use lap_proto::SpeedCommand;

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
