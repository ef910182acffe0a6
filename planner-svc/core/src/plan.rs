//! What a planning step produces and is asked for: the plan (command, trajectory, stats), the
//! switcher's decision it applies, the settings errors of both modes, and the candidate motions one mode
//! offers the other as starts.

use lap_proto::{AckermannCommand, ControlCommand, EgoState, Mode, SpeedCommand, Trajectory, TrajectoryPoint};

use crate::math::wrap_angle;
use crate::vehicle::{Action, State, VehicleParams, actuate};

/// A planner setting that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{0} must be within 1..={2}, got {1}")]
    Count(&'static str, usize, usize),
    /// The speed levels, of which there may be at most this many.
    #[error("fd.speed_levels must hold at most {0} shares of v* within [0, 1.5], 0 (braking) among them")]
    SpeedLevels(usize),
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
    /// car is closer already (see [`crate::forecast::ESCAPE_SLACK`]). A plan below it failed the check.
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

/// The candidate motions of one mode's step, offered to the other as starts (FD's to SA).
pub(crate) trait Candidates {
    /// How many there are.
    fn count(&self) -> usize;
    /// Candidate k's states (H + 1) and actions (H).
    fn candidate(&self, k: usize) -> Option<(&[State], &[Action])>;
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
