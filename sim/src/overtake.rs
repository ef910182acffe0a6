//! The overtaking scenario of the paper's Fig. 3: the ego starts behind N background cars driving as a
//! dense group and must pass them all.
//!
//! Each run draws, from its seed, where on the track the group is, its speed (one share of v* for the
//! whole group, so it stays together), each car's lane and the gaps between them. A run succeeds when the
//! ego is ahead of every car within `distance_limit` metres, with no collision and no off-track event; a
//! run that has not got that far when time runs out (a stopped ego) has failed.

use std::sync::Arc;

use lap_planner::track::Track;
use lap_planner::vehicle::VehicleParams;
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use lap_planner::plan::{ConfigError, Decision};
use lap_planner::reference::SpeedEnvelope;

use crate::perception::PerceptionNoise;
use crate::rng::Rng;
use crate::session::{Compute, PlanCounts, Session};
use crate::setup::{PlannerKind, RaceConfig, reference_speed};
use crate::switcher::Switcher;
use crate::traffic::{TrafficConfig, TrafficDriver};

/// A car counts as passed once the ego's centre is this far ahead of its centre, m (a car length and a
/// margin).
const PASSED_BY: f64 = 6.0;

/// The scenario's settings.
#[derive(Debug, Clone)]
pub struct OvertakeConfig {
    pub track: Arc<Track>,
    pub car: VehicleParams,
    pub planner: PlannerKind,
    pub opponents: usize,
    pub runs: usize,
    pub seed: u64,
    /// The ego must pass them all within this distance, m.
    pub distance_limit: f64,
    /// The group drives at a share of v* drawn from this band.
    pub group_speed: (f64, f64),
    /// Gaps between consecutive cars of the group, m (centre to centre), drawn from this band.
    pub group_gap: (f64, f64),
    /// The group's drivers (the model, its lanes and surprises; the count and seed are the run's).
    pub traffic: TrafficConfig,
    /// The errors of what the planner sees of them.
    pub perception: PerceptionNoise,
    /// Write the subproblems SA's solver fails on into this directory.
    pub dump_failures: Option<std::path::PathBuf>,
    /// The mode switcher of the `lap` planner.
    pub switcher: Option<Arc<Switcher>>,
}

impl OvertakeConfig {
    pub fn new(track: Arc<Track>, planner: PlannerKind, opponents: usize) -> Self {
        Self {
            track,
            car: VehicleParams::metagrandprix(),
            planner,
            opponents,
            runs: 20,
            seed: 1,
            distance_limit: 2500.0,
            group_speed: (0.55, 0.65),
            group_gap: (9.0, 16.0),
            traffic: TrafficConfig::default(),
            perception: PerceptionNoise::NONE,
            dump_failures: None,
            switcher: None,
        }
    }
}

/// One run's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct OvertakeRun {
    pub seed: u64,
    pub success: bool,
    /// Cars the ego was ahead of when the run ended.
    pub passed: usize,
    /// The ego's contacts, and those that were its fault.
    pub collisions: u64,
    pub collisions_at_fault: u64,
    pub off_track_events: u64,
    /// Time to pass them all (or until the run ended), s.
    pub time_s: f64,
    pub distance_m: f64,
    /// What LAP's planner did (zeros for CF-PP), and the time it took.
    pub plans: PlanCounts,
    pub compute: Compute,
}

/// What `lap overtake --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct OvertakeResult {
    pub track: String,
    pub planner: PlannerKind,
    /// The `lap` planner's switcher policy, and the `fixed` policy's command.
    pub switcher: Option<PolicyKind>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fixed: Option<Decision>,
    pub opponents: usize,
    pub runs: usize,
    pub success_rate: f64,
    /// Collisions over all runs, and those that were the ego's fault.
    pub collisions: u64,
    pub collisions_at_fault: u64,
    /// Mean time to pass the group over the successful runs, s (null if none succeeded).
    pub mean_time_s: Option<f64>,
    pub outcomes: Vec<OvertakeRun>,
}

/// Runs the scenario `config.runs` times, seeds `seed, seed + 1, ...`.
pub fn run(config: &OvertakeConfig) -> Result<OvertakeResult, ConfigError> {
    let mut race = RaceConfig::new(config.track.clone());
    race.car = config.car.clone();
    race.planner = config.planner;
    race.dump_failures = config.dump_failures.clone();
    race.switcher = config.switcher.clone();
    race.perception = config.perception;
    let reference = Arc::new(reference_speed(&config.track, &race.car, race.reference));
    let outcomes = (0..config.runs as u64)
        .map(|k| one(config, &race, &reference, config.seed + k))
        .collect::<Result<Vec<_>, _>>()?;
    let wins: Vec<&OvertakeRun> = outcomes.iter().filter(|o| o.success).collect();
    Ok(OvertakeResult {
        track: config.track.name().to_string(),
        planner: config.planner,
        switcher: config.switcher.as_ref().map(|s| s.policy()),
        fixed: config.switcher.as_ref().and_then(|s| s.fixed()),
        opponents: config.opponents,
        runs: outcomes.len(),
        success_rate: wins.len() as f64 / outcomes.len().max(1) as f64,
        collisions: outcomes.iter().map(|o| o.collisions).sum(),
        collisions_at_fault: outcomes.iter().map(|o| o.collisions_at_fault).sum(),
        mean_time_s: (!wins.is_empty()).then(|| wins.iter().map(|o| o.time_s).sum::<f64>() / wins.len() as f64),
        outcomes,
    })
}

fn one(
    config: &OvertakeConfig,
    race: &RaceConfig,
    reference: &Arc<SpeedEnvelope>,
    seed: u64,
) -> Result<OvertakeRun, ConfigError> {
    let mut rng = Rng::new(seed);
    let track = &config.track;
    let start = rng.range(0.0, track.length());
    let share = rng.range(config.group_speed.0, config.group_speed.1);
    let mut s = start + 30.0;
    let group: Vec<(f64, TrafficDriver)> = (0..config.opponents)
        .map(|_| {
            let across = rng.unit();
            let car = (s, TrafficDriver::of_model(&config.traffic, across, share, &mut rng));
            s += rng.range(config.group_gap.0, config.group_gap.1);
            car
        })
        .collect();
    let ego_speed = share * reference.speed_at(start);
    let race = RaceConfig {
        traffic: TrafficConfig { count: config.opponents, seed, ..config.traffic.clone() },
        ..race.clone()
    };
    let mut session = Session::new(&race, reference.clone(), (start, 0.0, ego_speed), group)?;
    // A group driving at 55 % of v* covers the distance limit in well under this.
    let time_limit =
        4.0 * config.distance_limit / reference.speeds().iter().copied().fold(f64::INFINITY, f64::min).max(1.0);

    // The group stays within a few hundred metres of the ego, so the shortest signed gap on the loop
    // tells who is ahead.
    let passed = |session: &Session| {
        let cars = session.world().cars();
        cars[1..].iter().filter(|c| track.signed_gap(c.at.s, cars[0].at.s) >= PASSED_BY).count()
    };
    loop {
        session.step();
        let ego = &session.world().cars()[0];
        let all_passed = passed(&session) == config.opponents;
        let out_of_time = session.world().time() > time_limit;
        if all_passed
            || ego.collisions > 0
            || ego.off_track_events > 0
            || ego.progress > config.distance_limit
            || out_of_time
        {
            return Ok(OvertakeRun {
                seed,
                success: all_passed && ego.collisions == 0 && ego.off_track_events == 0,
                passed: passed(&session),
                collisions: ego.collisions,
                collisions_at_fault: session.judge().at_fault(),
                off_track_events: ego.off_track_events,
                time_s: session.world().time(),
                distance_m: ego.progress,
                plans: session.plans(),
                compute: session.compute(),
            });
        }
    }
}
