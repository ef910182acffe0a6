//! The planner's one entry point: `Planner::step(now, &ego, &obstacles, decision) -> &Plan`.
//!
//! Architecture invariant: `step` does no I/O, reads no clock but the injected compute clock, allocates
//! nothing after construction, never panics, and reports "infeasible" as a value in the plan's stats.

use std::sync::Arc;

use lap_proto::{ControlCommand, EgoState, Mode, Obstacle, SpeedCommand, Trajectory, TrajectoryPoint};

use crate::clock::MonotonicNs;
use crate::fd::{FdConfig, FdConfigError, FdPlanner};
use crate::reference::SpeedEnvelope;
use crate::track::Track;
use crate::vehicle::VehicleParams;

/// The switcher's command vector c = {c1, c2}, as the planner applies it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    pub mode: Mode,
    pub speed: SpeedCommand,
}

impl Default for Decision {
    fn default() -> Self {
        Self { mode: Mode::Fd, speed: SpeedCommand::Keep }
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
    /// The mode's choice failed the safety check and was replaced by braking.
    pub replaced: bool,
    /// The chosen candidate's target lateral offset, m, and its speed level (1 = the reference).
    pub target_offset: f64,
    pub speed_level: f64,
}

/// A plan: the command to apply now, the trajectory it expects to drive, and its stats.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub control: ControlCommand,
    pub trajectory: Trajectory,
    pub stats: PlanStats,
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
                replaced: false,
                target_offset: 0.0,
                speed_level: 1.0,
            },
        }
    }

    /// Clears the trajectory for a new step (keeping its allocation).
    pub(crate) fn reset(&mut self, stamp_ns: u64, mode: Mode) {
        self.trajectory.stamp_ns = stamp_ns;
        self.trajectory.mode = mode;
        self.trajectory.points.clear();
        self.stats.mode = mode;
    }

    pub(crate) fn push_point(&mut self, p: TrajectoryPoint) {
        if self.trajectory.points.len() < self.trajectory.points.capacity() {
            self.trajectory.points.push(p);
        }
    }
}

/// The hybrid planner of one vehicle.
///
/// Today it has the fast-driving mode; the shape-aware mode joins it with its issue, and until then a
/// decision for SA is planned in FD and the stats say so (`stats.mode`).
#[derive(Debug)]
pub struct Planner {
    fd: FdPlanner,
}

impl Planner {
    /// A planner for `car` on `track` tracking `speed`; fails on settings that cannot work.
    pub fn new(
        track: Arc<Track>,
        speed: Arc<SpeedEnvelope>,
        car: VehicleParams,
        fd: FdConfig,
        clock: MonotonicNs,
    ) -> Result<Self, FdConfigError> {
        Ok(Self { fd: FdPlanner::new(track, speed, car, fd, clock)? })
    }

    /// One planning step at vehicle time `now_ns` for `ego` among `obstacles`, under `decision`.
    pub fn step(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], decision: Decision) -> &Plan {
        self.fd.step(now_ns, ego, obstacles, decision.speed)
    }

    /// The FD settings in use.
    pub fn fd_config(&self) -> &FdConfig {
        self.fd.config()
    }
}
