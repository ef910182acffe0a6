//! A race: the ego and its planner, background traffic, laps timed, events counted.
//!
//! The ego starts on the line at s = 0 at its reference speed (a rolling start, so lap times compare
//! with the envelope's flying lap), the traffic spread ahead. The planner sees the world only as the
//! messages a real vehicle would send it: its own `EgoState` and the `Obstacle`s in sensor range.

use std::sync::Arc;
use std::time::Instant;

use lap_planner::plan::{ConfigError, Decision};
use lap_planner::reference::speed_envelope;
use lap_proto::Mode;
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use crate::fault::ContactRecord;
use crate::perception::PerceptionNoise;
use crate::session::{Compute, PlanCounts, Session};
use crate::setup::{PlannerKind, RaceConfig, ReferenceKind, planner_name, reference_speed};
use crate::traffic::{Surprises, TrafficDriver, TrafficModel};

/// What a race gives, as printed by `lap race --json`.
#[derive(Debug, Clone, Serialize)]
pub struct RaceResult {
    pub track: String,
    pub track_length_m: f64,
    pub planner: PlannerKind,
    /// The `lap` planner's switcher policy, and the `fixed` policy's command.
    pub switcher: Option<PolicyKind>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fixed: Option<Decision>,
    pub reference: ReferenceKind,
    pub traffic: usize,
    pub traffic_model: TrafficModel,
    pub surprises: Surprises,
    pub perception: PerceptionNoise,
    pub seed: u64,
    pub laps: u32,
    /// The ego finished every lap within the time limit.
    pub completed: bool,
    /// Best lap, s (null if no lap was finished).
    pub lap_time_s: Option<f64>,
    pub lap_times_s: Vec<f64>,
    /// Average speed over the finished laps, km/h.
    pub avg_speed_kmh: Option<f64>,
    pub max_speed_kmh: f64,
    /// Contacts between the ego and another car.
    pub collisions: u64,
    /// Of those, the ones that were the ego's fault, and the others (see `fault`).
    pub collisions_at_fault: u64,
    pub collisions_not_at_fault: u64,
    /// Each contact, judged.
    pub contacts: Vec<ContactRecord>,
    /// What the background cars did: lane changes, hard brakes, and contacts and off-track events among
    /// themselves (the ego's not counted).
    pub background: Background,
    pub off_track_events: u64,
    /// Flying-lap time of the friction-limited envelope, s: the bound of this car on this line.
    pub envelope_lap_time_s: f64,
    pub sim_time_s: f64,
    pub sim_steps: u64,
    pub wall_s: f64,
    /// What LAP's planner did (zeros for CF-PP), and the time it took.
    pub plans: PlanCounts,
    pub compute: Compute,
    /// The planner's and the switcher's time per lap driven (the ego's progress over the track's
    /// length), s (null for CF-PP and for a race that went nowhere).
    pub cpu_s_per_lap: Option<f64>,
}

/// The summary `lap race` prints: the lap beside the car's bound, what the planner and switcher did, and
/// the contacts by fault.
impl std::fmt::Display for RaceResult {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let json = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
        let laps = if self.laps == 1 { "1 lap".to_string() } else { format!("{} laps", self.laps) };
        let finished = if self.completed { "completed" } else { "not completed" };
        writeln!(
            f,
            "{} on {}, {} background cars ({}), seed {}, {laps}: {finished}",
            planner_name(self.planner, self.switcher, self.fixed),
            self.track,
            self.traffic,
            json(serde_json::json!(self.traffic_model)),
            self.seed
        )?;
        let bound = self.envelope_lap_time_s;
        match self.lap_time_s {
            Some(lap) => writeln!(
                f,
                "  best lap      {lap:.2} s, {:.1} % over the car's friction-limited lap ({bound:.2} s)",
                100.0 * (lap / bound - 1.0)
            )?,
            None => writeln!(f, "  best lap      none finished (the car's friction-limited lap: {bound:.2} s)")?,
        }
        let avg = self.avg_speed_kmh.map_or("-".into(), |v| format!("{v:.1}"));
        writeln!(f, "  speed         {avg} km/h on average, {:.1} km/h at most", self.max_speed_kmh)?;
        let p = &self.plans;
        if p.plans > 0 {
            let sa = 100.0 * p.sa as f64 / p.plans as f64;
            writeln!(f, "  modes         SA in {sa:.0} % of {} plans, FD in the rest", p.plans)?;
            writeln!(
                f,
                "  safety check  {} plans handed to the other mode after failing it, {} failing it whatever the alternative",
                p.replaced, p.unsafe_plans
            )?;
        }
        if self.switcher.is_some() {
            writeln!(
                f,
                "  switcher      {} decisions applied, {} dropped, {} from a fallback policy; {} safety overrides to SA",
                p.decisions, p.decisions_dropped, p.decision_fallbacks, p.overrides
            )?;
        }
        writeln!(
            f,
            "  contacts      {} ({} the ego's fault, {} not)",
            self.collisions, self.collisions_at_fault, self.collisions_not_at_fault
        )?;
        writeln!(f, "  off-track     {}", self.off_track_events)?;
        if let Some(cpu) = self.cpu_s_per_lap {
            writeln!(f, "  CPU per lap   {cpu:.2} s (planner and switcher)")?;
        }
        write!(
            f,
            "  simulated     {} steps, {:.1} s in {:.2} s of wall time",
            self.sim_steps, self.sim_time_s, self.wall_s
        )
    }
}

/// What the background cars did over a race.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Background {
    pub lane_changes: u64,
    pub hard_brakes: u64,
    pub contacts: u64,
    pub off_track_events: u64,
}

impl Background {
    fn of(session: &Session) -> Self {
        let world = session.world();
        let counts = session.traffic_counts();
        Self {
            lane_changes: counts.lane_changes,
            hard_brakes: counts.hard_brakes,
            contacts: world.stats().contacts - world.cars()[0].collisions,
            off_track_events: world.cars()[1..].iter().map(|c| c.off_track_events).sum(),
        }
    }
}

/// Paths recorded for plotting: the ego's points and every other car's (x, y).
#[derive(Debug, Clone, Default)]
pub struct RaceTrace {
    pub ego: Vec<TracePoint>,
    pub others: Vec<Vec<(f64, f64)>>,
}

/// Where the ego was, how fast, and in which mode it planned (CF-PP: none).
#[derive(Debug, Clone, Copy)]
pub struct TracePoint {
    pub x: f64,
    pub y: f64,
    pub speed: f64,
    pub mode: Option<Mode>,
}

/// Runs a race; `progress` is called now and then with the fraction of the distance done.
pub fn run(config: &RaceConfig, progress: impl FnMut(f64)) -> Result<(RaceResult, RaceTrace), ConfigError> {
    run_with(config, progress, |session| {
        session.step();
        true
    })
}

/// Runs a race whose every step is `step` (the ego's planner in-process, or one over the wire); a step that
/// returns false ends the race where it is.
pub fn run_with(
    config: &RaceConfig,
    mut progress: impl FnMut(f64),
    mut step: impl FnMut(&mut Session) -> bool,
) -> Result<(RaceResult, RaceTrace), ConfigError> {
    let wall = Instant::now();
    let track = config.track.clone();
    let length = track.length();
    let envelope_lap = speed_envelope(&track, &config.car).lap_time();
    let reference = Arc::new(reference_speed(&track, &config.car, config.reference));

    let traffic = TrafficDriver::spawn(&config.traffic, length, 0.0);
    let mut session = Session::new(config, reference.clone(), (0.0, 0.0, reference.speed_at(0.0)), traffic)?;
    let dt = session.world().dt();

    let goal = length * f64::from(config.laps);
    let time_limit = f64::from(config.laps) * (4.0 * envelope_lap).max(600.0);
    let mut trace = RaceTrace { others: vec![Vec::new(); config.traffic.count], ..Default::default() };
    let mut lap_times = Vec::new();
    let mut lap_start = 0.0;
    let mut done = 0.0;
    while session.world().time() < time_limit && lap_times.len() < config.laps as usize {
        let before = session.world().cars()[0].progress;
        if !step(&mut session) {
            break;
        }
        let world = session.world();
        let after = world.cars()[0].progress;
        let next_lap = length * (lap_times.len() + 1) as f64;
        if after >= next_lap && before < next_lap {
            // Interpolate the crossing inside the step.
            let crossed = world.time() - dt * (after - next_lap) / (after - before).max(1e-12);
            lap_times.push(crossed - lap_start);
            lap_start = crossed;
        }
        let steps = world.stats().steps;
        if config.record && steps.is_multiple_of(10) {
            let s = &world.cars()[0].state;
            let mode = session.last_stats().map(|stats| stats.mode);
            trace.ego.push(TracePoint { x: s.x, y: s.y, speed: s.speed, mode });
            if steps.is_multiple_of(50) {
                for (path, car) in trace.others.iter_mut().zip(&world.cars()[1..]) {
                    path.push((car.state.x, car.state.y));
                }
            }
        }
        if steps.is_multiple_of(100) {
            done = (after / goal).clamp(done, 1.0);
            progress(done);
        }
    }
    progress(1.0);

    let world = session.world();
    let ego_car = &world.cars()[0];
    let completed = lap_times.len() == config.laps as usize;
    let finished_time: f64 = lap_times.iter().sum();
    let result = RaceResult {
        track: track.name().to_string(),
        track_length_m: length,
        planner: config.planner,
        switcher: config.switcher.as_ref().map(|s| s.policy()),
        fixed: config.switcher.as_ref().and_then(|s| s.fixed()),
        reference: config.reference,
        traffic: config.traffic.count,
        traffic_model: config.traffic.model,
        surprises: config.traffic.surprises,
        perception: config.perception,
        seed: config.traffic.seed,
        laps: config.laps,
        completed,
        lap_time_s: lap_times.iter().copied().reduce(f64::min),
        avg_speed_kmh: (!lap_times.is_empty()).then(|| 3.6 * length * lap_times.len() as f64 / finished_time),
        lap_times_s: lap_times,
        max_speed_kmh: 3.6 * ego_car.max_speed,
        collisions: ego_car.collisions,
        collisions_at_fault: session.judge().at_fault(),
        collisions_not_at_fault: ego_car.collisions - session.judge().at_fault(),
        contacts: session.judge().contacts().to_vec(),
        background: Background::of(&session),
        off_track_events: ego_car.off_track_events,
        envelope_lap_time_s: envelope_lap,
        sim_time_s: world.time(),
        sim_steps: world.stats().steps,
        wall_s: wall.elapsed().as_secs_f64(),
        plans: session.plans(),
        compute: session.compute(),
        cpu_s_per_lap: (config.planner != PlannerKind::CfPp && ego_car.progress > 0.0)
            .then(|| session.compute().total_s() * length / ego_car.progress),
    };
    Ok((result, trace))
}
