//! What a race is set up from: the ego's planner, the reference speed it tracks, and the race's settings
//! (shared by the race loop and the planner session it drives).

use std::sync::Arc;

use lap_planner::fd::FdConfig;
use lap_planner::offline_pp::offline_pp_envelope;
use lap_planner::plan::Decision;
use lap_planner::reference::{SpeedEnvelope, speed_envelope};
use lap_planner::sa::SaConfig;
use lap_planner::track::Track;
use lap_planner::vehicle::VehicleParams;
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use crate::perception::PerceptionNoise;
use crate::switcher::Switcher;
use crate::traffic::TrafficConfig;

/// The ego's planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerKind {
    /// The paper's CF-based PP: pure pursuit, car following, no lane changes.
    CfPp,
    /// LAP's fast-driving mode only: sampled paths, tree search, obstacles as points.
    Fd,
    /// LAP's shape-aware mode only: full footprints through the duals, alternating minimisation.
    Sa,
    /// FD by itself: a plan that fails the safety check is never replaced by SA's (`fd` falls back to SA).
    FdAlone,
    /// SA by itself: a plan that fails the safety check is replaced by braking to a stop in the lane, not
    /// by FD's plan (as `sa` does).
    SaAlone,
    /// The paper's RDA benchmark analogue: the shape-aware MPC replanned at 20 Hz, its command held between.
    Rda,
    /// FD on the same track without obstacles: the paper's upper bound (it drives through other cars).
    Optimistic,
    /// LAP: FD or SA and the speed command as the switcher decides, through planner-svc's arbiter.
    Lap,
}

/// A planner's name in reports: `fd`, or `lap (rag)` for the `lap` planner with its switcher policy
/// (`lap (fixed sa/acc)` with the `fixed` policy's command).
pub fn planner_name(planner: PlannerKind, switcher: Option<PolicyKind>, fixed: Option<Decision>) -> String {
    let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
    match (switcher, fixed) {
        (Some(PolicyKind::Fixed), Some(command)) => format!("{} (fixed {command})", name(serde_json::json!(planner))),
        (Some(policy), _) => format!("{} ({})", name(serde_json::json!(planner)), name(serde_json::json!(policy))),
        (None, _) => name(serde_json::json!(planner)),
    }
}

/// RDA's planning rate, Hz (the paper: "its operation frequency (i.e., 20 Hz)").
pub const RDA_RATE_HZ: f64 = 20.0;

/// Which offline reference speed v* the planners track.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReferenceKind {
    /// Friction-limited forward-backward profile.
    Envelope,
    /// The paper's offline pure-pursuit run.
    Pp,
}

/// Everything a race needs.
#[derive(Debug, Clone)]
pub struct RaceConfig {
    pub track: Arc<Track>,
    pub car: VehicleParams,
    pub planner: PlannerKind,
    pub reference: ReferenceKind,
    pub traffic: TrafficConfig,
    pub laps: u32,
    /// Physics and control rate, Hz.
    pub rate_hz: f64,
    /// The planner sees cars within this distance, m.
    pub sensor_range: f64,
    /// The errors of what the planner sees of them.
    pub perception: PerceptionNoise,
    /// Settings of the FD and SA modes.
    pub fd: FdConfig,
    pub sa: SaConfig,
    /// Share of the grip LAP's planners plan with (their v* is the envelope of the car at this grip).
    pub planning_grip: f64,
    /// Record the paths for a plot.
    pub record: bool,
    /// Write the subproblems SA's solver fails on into this directory (replayable fixtures).
    pub dump_failures: Option<std::path::PathBuf>,
    /// The mode switcher of the `lap` planner.
    pub switcher: Option<Arc<Switcher>>,
}

impl RaceConfig {
    /// A race on `track` with the embedded defaults.
    pub fn new(track: Arc<Track>) -> Self {
        Self {
            track,
            car: VehicleParams::metagrandprix(),
            planner: PlannerKind::CfPp,
            reference: ReferenceKind::Envelope,
            traffic: TrafficConfig::default(),
            laps: 1,
            rate_hz: 100.0,
            sensor_range: 150.0,
            perception: PerceptionNoise::NONE,
            fd: FdConfig::default(),
            sa: SaConfig::default(),
            planning_grip: 0.92,
            record: false,
            dump_failures: None,
            switcher: None,
        }
    }
}

/// The reference speed v* for `kind`.
pub fn reference_speed(track: &Track, car: &VehicleParams, kind: ReferenceKind) -> SpeedEnvelope {
    match kind {
        ReferenceKind::Envelope => speed_envelope(track, car),
        ReferenceKind::Pp => offline_pp_envelope(track, car),
    }
}
