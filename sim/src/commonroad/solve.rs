//! Planning a CommonRoad problem in closed loop, and writing the solution.
//!
//! At each of the scenario's time steps the planner sees the ego (the KS model's state) and every
//! obstacle present then (recorded states, as a sensor would report them), plans, and its first command
//! becomes the KS inputs for that step. The run ends at the first state inside a goal, or at the goal's
//! last time step. Clearance and collisions are measured afterwards with exact footprints (parry2d), and
//! steps off the road by the checker's rule (`road::RoadArea`), so the figures printed are ours and the
//! checker's verdict stays independent.
//!
//! The goal sets the pace: where its region lies along the route, the planner's speeds are bounded
//! (`Planner::set_speed_ceiling`) so that the ego reaches the region no earlier than its time window
//! opens and no faster than its speed window allows ([`GoalSchedule`]); where the ego would be late at the
//! route's own speeds, the bound does nothing.
//!
//! `lap` switches mode once a second by looking ahead: the obstacles' recorded motion is the benchmark's
//! prediction, so the switcher drives the other mode from the present state to the end of the problem
//! and takes it only if that drive ends better (fewer obstacles touched, then fewer steps off the road,
//! then the goal reached) than the rest of the drive it follows. Its first choice is between FD and SA
//! each driving the whole problem, so it ends at least as well, by these measures, as the better one.

use std::sync::Arc;
use std::time::Instant;

use lap_planner::clock::monotonic_ns;
use lap_planner::fd::FdConfig;
use lap_planner::plan::{ConfigError, Decision};
use lap_planner::planner::Planner;
use lap_planner::reference::{SpeedEnvelope, speed_envelope};
use lap_planner::sa::SaConfig;
use lap_proto::{EgoState, Footprint, Mode, Obstacle, Pose2, SpeedCommand, Vec2};
use parry2d_f64::math::{Pose, Vector};
use parry2d_f64::shape::{ConvexPolygon, Cuboid};
use serde::Serialize;

use super::ks::{BMW_320I, KsState, VEHICLE_TYPE};
use super::road::{Road, RoadError};
use super::scenario::{GoalPosition, GoalState, Point, Scenario, ScenarioObstacle, Shape, polygon_contains};

/// Which planner drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CommonRoadPlanner {
    /// LAP: FD or SA, the switcher looking ahead once a second.
    Lap,
    /// Fast driving only.
    Fd,
    /// Shape-aware only.
    Sa,
}

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct CommonRoadConfig {
    pub planner: CommonRoadPlanner,
    pub fd: FdConfig,
    pub sa: SaConfig,
    /// Time steps between the `lap` switcher's decisions (10: 1 s at CommonRoad's 0.1 s).
    pub switch_every: u64,
    /// Share of the friction circle the reference speed plans with.
    pub grip_share: f64,
    /// CommonRoad cost function named in the solution's benchmark id.
    pub cost_function: String,
}

impl Default for CommonRoadConfig {
    /// The planners' defaults, scaled to a road car among recorded traffic: LAP; lane changes may use up
    /// to 8 m/s^2 of lateral acceleration (the BMW's circle is 11.5) and start at the car's own curvature
    /// (its steering is slow: 0.4 rad/s), FD tracks its line five times harder than on a circuit, the car's
    /// centre keeps 1.1 m from the road's edge (half its width plus 0.3 m), and passes need not stay
    /// abortable (the obstacles follow their recordings: none brakes in front of the ego by surprise).
    /// Plans start at the car, not on the last plan's line: each step drives its plan's whole first
    /// action, so nothing is put off, and the correction back to the line asked more of the BMW's slow
    /// steering than the checker's model gives (`ZAM_Over-1_1` became infeasible, measured).
    fn default() -> Self {
        Self {
            planner: CommonRoadPlanner::Lap,
            fd: FdConfig {
                lane_change_accel: 8.0,
                min_transition: 8.0,
                edge_margin: 1.1,
                q_lateral: 5.0,
                abortable_passes: false,
                curvature_continuity: true,
                stitch_tolerance: 0.0,
                ..FdConfig::default()
            },
            sa: SaConfig { edge_margin: 1.1, ..SaConfig::default() },
            switch_every: 10,
            grip_share: 0.8,
            cost_function: "SM1".into(),
        }
    }
}

/// Why a problem could not be planned at all.
#[derive(Debug, thiserror::Error)]
pub enum SolveError {
    #[error(transparent)]
    Road(#[from] RoadError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("the route's reference speed is degenerate")]
    Speed,
    #[error("switch_every must be at least 1 time step")]
    SwitchEvery,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub scenario: String,
    pub planner: CommonRoadPlanner,
    pub reached_goal: bool,
    /// The time step of the first state inside a goal.
    pub goal_time_step: Option<u64>,
    /// The last time step of any goal: where the run gives up.
    pub last_time_step: u64,
    /// Smallest exact distance between the ego's and an obstacle's footprint over the run, m (null with
    /// no obstacle present).
    pub min_clearance_m: Option<f64>,
    /// Obstacles the ego's footprint touched.
    pub collisions: usize,
    /// Time steps with part of the ego's footprint outside the lanelet network, the initial one included.
    pub off_road_steps: usize,
    /// Steps planned, the compute time of all of them, and the slowest one, ms.
    pub steps: usize,
    pub planning_time_ms: f64,
    pub max_step_ms: f64,
    /// Steps whose published plan came from SA.
    pub sa_steps: usize,
    /// `lap`: mode switches taken, and drives looked ahead.
    pub switches: usize,
    pub lookaheads: usize,
    /// The route, by lanelet.
    pub route: Vec<u64>,
    /// Without the goal: why not (where the drive was against the goal's region and windows).
    pub missed: Option<String>,
    #[serde(skip)]
    pub states: Vec<KsState>,
}

/// Plans `scenario`'s problem with `config`.
pub fn solve(scenario: &Scenario, config: &CommonRoadConfig) -> Result<Outcome, SolveError> {
    if config.switch_every == 0 {
        return Err(SolveError::SwitchEvery);
    }
    let car = BMW_320I.vehicle();
    let road = Road::new(scenario)?;
    let track = Arc::new(road.track.clone());
    let envelope = speed_envelope(&track, &car.with_grip_share(config.grip_share));
    let curvature_rate = BMW_320I.max_steer_rate / BMW_320I.wheelbase();
    let speeds = reference_speeds(&track, envelope.speeds(), &road.speed_limits, curvature_rate);
    let speed = Arc::new(SpeedEnvelope::from_speeds(speeds, track.ds()).ok_or(SolveError::Speed)?);
    let schedule = GoalSchedule::new(scenario, &road);
    let driver = Driver { scenario, road: &road, track, speed, config, schedule };

    let problem = &scenario.problem;
    let initial = problem.initial;
    let start = KsState {
        time_step: initial.time_step,
        x: initial.position[0],
        y: initial.position[1],
        steering_angle: 0.0,
        velocity: initial.velocity,
        orientation: initial.orientation,
    };
    let mut spent = Spent::default();
    let (mut switches, mut lookaheads) = (0, 0);
    let drive = match config.planner {
        CommonRoadPlanner::Fd => driver.drive(start, Mode::Fd, &mut spent)?,
        CommonRoadPlanner::Sa => driver.drive(start, Mode::Sa, &mut spent)?,
        CommonRoadPlanner::Lap => {
            // `ahead`: the drive followed, its state `at` the present one; `states` and `modes`: those driven.
            let (fd, sa) = (driver.drive(start, Mode::Fd, &mut spent)?, driver.drive(start, Mode::Sa, &mut spent)?);
            lookaheads += 2;
            let mut ahead = if driver.score(&sa.states, sa.goal_time_step) < driver.score(&fd.states, fd.goal_time_step)
            {
                sa
            } else {
                fd
            };
            let (mut at, mut states, mut modes) = (0, vec![start], Vec::new());
            loop {
                let take = (config.switch_every as usize).min(ahead.modes.len() - at);
                states.extend_from_slice(&ahead.states[at + 1..=at + take]);
                modes.extend_from_slice(&ahead.modes[at..at + take]);
                at += take;
                if at == ahead.modes.len() {
                    break Drive { mode: ahead.mode, states, modes, goal_time_step: ahead.goal_time_step };
                }
                let other = match ahead.mode {
                    Mode::Fd => Mode::Sa,
                    Mode::Sa => Mode::Fd,
                };
                let alternative = driver.drive(ahead.states[at], other, &mut spent)?;
                lookaheads += 1;
                let rest = driver.score(&ahead.states[at..], ahead.goal_time_step);
                if driver.score(&alternative.states, alternative.goal_time_step) < rest {
                    switches += 1;
                    (ahead, at) = (alternative, 0);
                }
            }
        }
    };
    let (min_clearance_m, collisions) = clearance(scenario, &drive.states);
    let missed = drive.goal_time_step.is_none().then(|| missed(scenario, &road, &drive.states));
    Ok(Outcome {
        scenario: scenario.id.clone(),
        planner: config.planner,
        reached_goal: drive.goal_time_step.is_some(),
        goal_time_step: drive.goal_time_step,
        last_time_step: driver.last_time_step(),
        min_clearance_m,
        collisions,
        off_road_steps: drive.states.iter().filter(|s| off_road(&road, s)).count(),
        steps: spent.steps,
        planning_time_ms: spent.total_ns as f64 / 1e6,
        max_step_ms: spent.max_ns as f64 / 1e6,
        sa_steps: drive.modes.iter().filter(|m| **m == Mode::Sa).count(),
        switches,
        lookaheads,
        route: road.lanelets,
        missed,
        states: drive.states,
    })
}

/// The planner's steps over a run, and their compute time (all of each step: FD, and SA when it ran).
#[derive(Debug, Default)]
struct Spent {
    steps: usize,
    total_ns: u128,
    max_ns: u128,
}

/// One mode driving from a state to the end of the problem: the states from the first on, and the mode
/// of the plan each step published.
#[derive(Debug, Clone)]
struct Drive {
    mode: Mode,
    states: Vec<KsState>,
    modes: Vec<Mode>,
    goal_time_step: Option<u64>,
}

/// What drives the problem: its road, the planner's track and reference speed, the settings.
struct Driver<'a> {
    scenario: &'a Scenario,
    road: &'a Road,
    track: Arc<lap_planner::track::Track>,
    speed: Arc<SpeedEnvelope>,
    config: &'a CommonRoadConfig,
    schedule: Option<GoalSchedule>,
}

impl Driver<'_> {
    /// The last time step of any goal: where a drive gives up.
    fn last_time_step(&self) -> u64 {
        let problem = &self.scenario.problem;
        problem.goals.iter().map(|g| g.time.1).max().unwrap_or(problem.initial.time_step)
    }

    /// `mode` under `keep`, a fresh planner, from `start` until a goal or the last time step.
    fn drive(&self, start: KsState, mode: Mode, spent: &mut Spent) -> Result<Drive, ConfigError> {
        let (scenario, config) = (self.scenario, self.config);
        let car = BMW_320I.vehicle();
        let (fd, sa) = (config.fd.clone(), config.sa.clone());
        let mut planner = Planner::new(self.track.clone(), self.speed.clone(), car, fd, sa, monotonic_ns)?;
        let last_time_step = self.last_time_step();
        let decision = Decision { mode, speed: SpeedCommand::Keep };
        let (mut state, mut states, mut modes) = (start, vec![start], Vec::new());
        let mut obstacles = Vec::new();
        let goal_time_step = loop {
            if scenario.problem.goals.iter().any(|g| goal_reached(scenario, g, &state)) {
                break Some(state.time_step);
            }
            if state.time_step >= last_time_step {
                break None;
            }
            let stamp_ns = stamp(scenario, state.time_step);
            obstacles_at(scenario, state.time_step, &mut obstacles);
            let ego = EgoState {
                stamp_ns,
                pose: Pose2 { x: state.x, y: state.y, yaw: state.orientation },
                speed: state.velocity,
                yaw_rate: state.velocity / BMW_320I.wheelbase() * state.steering_angle.tan(),
                accel: 0.0,
                steer_angle: state.steering_angle,
            };
            if let Some(schedule) = &self.schedule {
                let at = self.track.project(state.x, state.y, None).s;
                planner.set_speed_ceiling(schedule.ceiling(&self.track, at, state.time_step, scenario.dt));
                planner.set_line_offset(schedule.line(&self.track, at));
            }
            let started = Instant::now();
            let plan = planner.step(stamp_ns, &ego, &obstacles, decision);
            let took = started.elapsed().as_nanos();
            (spent.steps, spent.total_ns, spent.max_ns) =
                (spent.steps + 1, spent.total_ns + took, spent.max_ns.max(took));
            modes.push(plan.stats.mode);
            let command = plan.ackermann_at(&ego);
            let inputs = BMW_320I.inputs_towards(&state, command.steering_angle, command.speed, scenario.dt);
            state = BMW_320I.step(&state, inputs, scenario.dt);
            states.push(state);
        };
        Ok(Drive { mode, states, modes, goal_time_step })
    }

    /// How well a drive through `states` ends, lower better: obstacles touched, steps off the road,
    /// short of the goal.
    fn score(&self, states: &[KsState], goal_time_step: Option<u64>) -> (usize, usize, bool) {
        let touched = clearance(self.scenario, states).1;
        let off = states.iter().filter(|s| off_road(self.road, s)).count();
        (touched, off, goal_time_step.is_none())
    }
}

/// Deceleration the reference speed and the goal schedule count on to come down to a lower speed
/// ahead (a posted limit, a bend, the goal's speed window), m/s^2.
const BRAKING: f64 = 3.0;

/// The reference speed at each of `track`'s points: `envelope`'s (the friction circle's), within the
/// posted `limits`, and within what the steering can follow. The car's curvature changes at most
/// `curvature_rate` per second (its steering rate over its wheelbase: the least, at small wheel
/// angles), so where the line's curvature changes by dk/ds per metre, no faster than `curvature_rate /
/// |dk/ds|`; faster, the car turns in late and runs wide out of the bend. Each bound is approached
/// braking at [`BRAKING`].
fn reference_speeds(
    track: &lap_planner::track::Track,
    envelope: &[f64],
    limits: &[f64],
    curvature_rate: f64,
) -> Vec<f64> {
    let points = track.points();
    let (n, ds) = (points.len(), track.ds());
    let mut speeds: Vec<f64> = (0..n)
        .map(|i| {
            let dk = (points[(i + 1) % n].curvature - points[(i + n - 1) % n].curvature) / (2.0 * ds);
            envelope[i].min(limits[i]).min(curvature_rate / dk.abs())
        })
        .collect();
    // Backwards round the loop twice: the second pass carries the first's end over the seam.
    for _ in 0..2 {
        for i in (0..n).rev() {
            let next = speeds[(i + 1) % n];
            speeds[i] = speeds[i].min((next * next + 2.0 * BRAKING * ds).sqrt());
        }
    }
    speeds
}

/// How far into its time window the schedule aims to reach the goal, at most, steps.
const GOAL_AIM_STEPS: u64 = 10;
/// From this far ahead of the goal region, the planner keeps to the region's line, m.
const GOAL_LINE_PREVIEW_M: f64 = 150.0;
/// A goal region farther than this from the route's line is not on the route, m.
const GOAL_OFF_ROUTE_M: f64 = 15.0;

/// Where and when the first goal with a region on the route wants the ego: the region's extent along
/// the route, the step to aim for (a little into the time window: `GOAL_AIM_STEPS` or half the window),
/// and the speed window.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalSchedule {
    /// Arc lengths of the region's first and last point on the route's track, m.
    pub from_s: f64,
    pub to_s: f64,
    /// The region's middle across the route's line (left positive), m.
    pub offset: f64,
    /// The first step of the time window, and the step aimed for.
    pub open_step: u64,
    pub aim_step: u64,
    pub speeds: (f64, f64),
}

impl GoalSchedule {
    /// The schedule of `scenario`'s first goal whose region lies along `road`, if any.
    pub fn new(scenario: &Scenario, road: &Road) -> Option<Self> {
        let track = &road.track;
        let start = scenario.problem.initial;
        let s0 = track.project(start.position[0], start.position[1], None).s;
        scenario.problem.goals.iter().find_map(|goal| {
            let points: Vec<Point> = match goal.position.as_ref()? {
                GoalPosition::Shapes(shapes) => shapes.iter().flat_map(shape_points).collect(),
                GoalPosition::Lanelets(ids) => ids
                    .iter()
                    .filter(|id| road.lanelets.contains(id))
                    .filter_map(|id| scenario.lanelet(*id))
                    .flat_map(|l| l.left.iter().chain(&l.right).copied())
                    .collect(),
            };
            let on_route: Vec<(f64, f64)> = points
                .iter()
                .map(|p| track.project(p[0], p[1], None))
                .filter(|f| f.d.abs() <= GOAL_OFF_ROUTE_M)
                .map(|f| (ahead_of(track, s0, f.s), f.d))
                .collect();
            let from = on_route.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let to = on_route.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
            let offset = on_route.iter().map(|p| p.1).sum::<f64>() / on_route.len().max(1) as f64;
            (from <= to).then(|| {
                let (open, close) = goal.time;
                let velocity = goal.velocity.map_or((0.0, f64::INFINITY), |v| (v.start.max(0.0), v.end.max(0.0)));
                GoalSchedule {
                    from_s: s0 + from,
                    to_s: s0 + to,
                    offset,
                    open_step: open,
                    aim_step: open + GOAL_AIM_STEPS.min(close.saturating_sub(open) / 2),
                    speeds: velocity,
                }
            })
        })
    }

    /// The speed bound for the ego at `state`: no faster than arrives at the region's middle at the aimed
    /// step with a speed in the window (the car's speed falling linearly to it on the way), and no
    /// faster than braking at `BRAKING` comes down to the window's top by the region's start, but
    /// not below the window's bottom where that speed would not arrive early; none once the ego is past
    /// the region. `at` is the ego's arc length on `track`, `step` the present time step.
    pub fn ceiling(&self, track: &lap_planner::track::Track, at: f64, step: u64, dt: f64) -> f64 {
        let (to_start, to_end) = (ahead_of(track, at, self.from_s), ahead_of(track, at, self.to_s));
        if to_end < 0.0 {
            return f64::INFINITY;
        }
        // Inside the speed window by a quarter of it (at most 1 m/s): the car runs a little under its bound.
        let margin = 0.25 * (self.speeds.1 - self.speeds.0).min(4.0);
        let (low, high) = (self.speeds.0 + margin, self.speeds.1 - margin);
        let mut ceiling = (high * high + 2.0 * BRAKING * to_start.max(0.0)).sqrt();
        let left_s = self.aim_step.saturating_sub(step) as f64 * dt;
        if left_s > 0.0 {
            let to_middle = 0.5 * (to_start.max(0.0) + to_end);
            let arrive = (to_middle / left_s).clamp(low, high);
            ceiling = ceiling.min((2.0 * to_middle / left_s - arrive).max(0.0));
        }
        // Never slower than the window's bottom where that is not early: at it, the region's start comes
        // no sooner than the window opens.
        let to_open_s = self.open_step.saturating_sub(step) as f64 * dt;
        if low * to_open_s <= to_start.max(0.0) {
            ceiling = ceiling.max(low);
        }
        ceiling
    }

    /// The line to keep to with the ego at arc length `at`: across to the region's middle once the region
    /// is within `GOAL_LINE_PREVIEW_M` ahead (until past it), else the route's own.
    pub fn line(&self, track: &lap_planner::track::Track, at: f64) -> f64 {
        let (to_start, to_end) = (ahead_of(track, at, self.from_s), ahead_of(track, at, self.to_s));
        if to_start <= GOAL_LINE_PREVIEW_M && to_end >= 0.0 { self.offset } else { 0.0 }
    }
}

/// How far `s` lies ahead of `from` along the (closed) track, within half its length either way, m.
fn ahead_of(track: &lap_planner::track::Track, from: f64, s: f64) -> f64 {
    let length = track.length();
    (s - from + 0.5 * length).rem_euclid(length) - 0.5 * length
}

/// The corners (or for a circle, the four extreme points) of a shape.
fn shape_points(shape: &Shape) -> Vec<Point> {
    match shape {
        Shape::Rectangle { length, width, center, orientation } => {
            let (sin, cos) = orientation.sin_cos();
            [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
                .iter()
                .map(|(l, w)| {
                    let (dx, dy) = (0.5 * length * l, 0.5 * width * w);
                    [center[0] + cos * dx - sin * dy, center[1] + sin * dx + cos * dy]
                })
                .collect()
        }
        Shape::Circle { radius, center } => [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
            .iter()
            .map(|(x, y)| [center[0] + radius * x, center[1] + radius * y])
            .collect(),
        Shape::Polygon { vertices } => vertices.clone(),
    }
}

/// Why a drive through `states` missed the first goal: never in its region (and how near it came), in
/// it only outside its time window, or in both at a speed or heading outside its windows.
fn missed(scenario: &Scenario, road: &Road, states: &[KsState]) -> String {
    let Some(goal) = scenario.problem.goals.first() else { return "the problem has no goal".into() };
    let region = GoalState { time: (0, u64::MAX), orientation: None, velocity: None, ..goal.clone() };
    let inside: Vec<&KsState> = states.iter().filter(|s| goal_reached(scenario, &region, s)).collect();
    let (open, close) = goal.time;
    if inside.is_empty() {
        let Some(schedule) = GoalSchedule::new(scenario, road) else {
            return format!(
                "never in the goal region, which is not along the route; its time window is steps {open}-{close}"
            );
        };
        // The nearest the drive came to the region along the route, and when.
        let middle = 0.5 * (schedule.from_s + schedule.to_s);
        let (gap, step, across) = states
            .iter()
            .map(|s| {
                let f = road.track.project(s.x, s.y, None);
                (ahead_of(&road.track, f.s, middle), s.time_step, schedule.offset - f.d)
            })
            .min_by(|a, b| a.0.abs().total_cmp(&b.0.abs()))
            .unwrap_or((f64::NAN, 0, f64::NAN));
        return format!(
            "never in the goal region: nearest its middle at step {step}, {:.1} m {} along the route and {:.1} m \
             to the {} of it; its time window is steps {open}-{close}",
            gap.abs(),
            if gap >= 0.0 { "short of it" } else { "past it" },
            across.abs(),
            if across >= 0.0 { "right" } else { "left" },
        );
    }
    let (first, last) = (inside[0].time_step, inside[inside.len() - 1].time_step);
    let timely: Vec<&&KsState> = inside.iter().filter(|s| (open..=close).contains(&s.time_step)).collect();
    if timely.is_empty() {
        return format!("in the goal region at steps {first}-{last} only, its time window is steps {open}-{close}");
    }
    let range = |values: &mut dyn Iterator<Item = f64>| {
        values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
    };
    let (slow, fast) = range(&mut timely.iter().map(|s| s.velocity));
    let (left, right) = range(&mut timely.iter().map(|s| s.orientation));
    let window =
        |i: Option<super::scenario::Interval>| i.map_or("any".into(), |i| format!("{:.2} to {:.2}", i.start, i.end));
    format!(
        "in the goal region within its time window at {slow:.2} to {fast:.2} m/s heading {left:.2} to {right:.2} rad \
         (its windows: {} m/s, heading {} rad)",
        window(goal.velocity),
        window(goal.orientation)
    )
}

/// The planner's clock at `time_step`: the scenario's time, from 1 s (stamps must be positive).
fn stamp(scenario: &Scenario, time_step: u64) -> u64 {
    1_000_000_000 + (time_step as f64 * scenario.dt * 1e9).round() as u64
}

/// The obstacles present at `time_step`, as the planner takes them.
fn obstacles_at(scenario: &Scenario, time_step: u64, out: &mut Vec<Obstacle>) {
    out.clear();
    for o in &scenario.obstacles {
        if let Some(s) = o.at(time_step) {
            out.push(Obstacle {
                id: o.id,
                stamp_ns: stamp(scenario, time_step),
                pose: Pose2 { x: s.position[0], y: s.position[1], yaw: s.orientation },
                velocity: Vec2 { x: s.velocity * s.orientation.cos(), y: s.velocity * s.orientation.sin() },
                footprint: footprint(o),
            });
        }
    }
}

/// An obstacle's footprint in its own frame: a centred rectangle is a box, anything else the convex hull
/// of its shapes.
fn footprint(o: &ScenarioObstacle) -> Footprint {
    if let [Shape::Rectangle { length, width, center: [0.0, 0.0], orientation: 0.0 }] = o.shapes.as_slice() {
        return Footprint::Box { length: *length, width: *width };
    }
    let hull = outline(&o.shapes);
    Footprint::Polygon { vertices: hull.points().iter().map(|p| Vec2 { x: p.x, y: p.y }).collect() }
}

/// The convex hull of shapes (circles as circumscribed octagons), in their frame.
fn outline(shapes: &[Shape]) -> ConvexPolygon {
    let mut points = Vec::new();
    for shape in shapes {
        match shape {
            Shape::Rectangle { length, width, center, orientation } => {
                let (sin, cos) = orientation.sin_cos();
                for (l, w) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
                    let (dx, dy) = (0.5 * length * l, 0.5 * width * w);
                    points.push(Vector::new(center[0] + cos * dx - sin * dy, center[1] + sin * dx + cos * dy));
                }
            }
            Shape::Circle { radius, center } => {
                let r = radius / (std::f64::consts::PI / 8.0).cos();
                for k in 0..8 {
                    let a = std::f64::consts::PI / 4.0 * k as f64;
                    points.push(Vector::new(center[0] + r * a.cos(), center[1] + r * a.sin()));
                }
            }
            Shape::Polygon { vertices } => points.extend(vertices.iter().map(|v| Vector::new(v[0], v[1]))),
        }
    }
    // The parser keeps only positive sizes and polygons of 3 points or more, so a hull exists unless
    // every point is on one line: then a sliver around them.
    ConvexPolygon::from_convex_hull(&points).unwrap_or_else(|| {
        let mut fattened = points.clone();
        fattened.extend(points.iter().map(|p| Vector::new(p.x + 1e-3, p.y + 1e-3)));
        ConvexPolygon::from_convex_hull(&fattened).expect("a fattened line has area")
    })
}

fn ego_shape() -> Cuboid {
    Cuboid::new(Vector::new(0.5 * BMW_320I.length, 0.5 * BMW_320I.width))
}

/// The least exact distance from the ego to any obstacle over `states`, and how many obstacles it touched.
fn clearance(scenario: &Scenario, states: &[KsState]) -> (Option<f64>, usize) {
    let ego = ego_shape();
    let mut least: Option<f64> = None;
    let mut touched = 0;
    for o in &scenario.obstacles {
        let shape = outline(&o.shapes);
        let mut hit = false;
        for s in states {
            let Some(at) = o.at(s.time_step) else { continue };
            let pose = Pose::new(Vector::new(at.position[0], at.position[1]), at.orientation);
            let ego_pose = Pose::new(Vector::new(s.x, s.y), s.orientation);
            let d = parry2d_f64::query::distance(&ego_pose, &ego, &pose, &shape).map_or(0.0, |d| d.distance);
            least = Some(least.map_or(d, |l| l.min(d)));
            hit |= d <= 0.0;
        }
        touched += usize::from(hit);
    }
    (least, touched)
}

/// Whether part of the ego's footprint lies outside the lanelet network (the checker's road boundary).
fn off_road(road: &Road, s: &KsState) -> bool {
    !road.area.holds([s.x, s.y], s.orientation, BMW_320I.length, BMW_320I.width)
}

/// Whether `state` satisfies `goal`: its time, and its position, orientation and speed where given.
fn goal_reached(scenario: &Scenario, goal: &GoalState, state: &KsState) -> bool {
    let p = [state.x, state.y];
    let inside = match &goal.position {
        None => true,
        Some(GoalPosition::Shapes(shapes)) => shapes.iter().any(|shape| shape_contains(shape, p)),
        Some(GoalPosition::Lanelets(ids)) => ids.iter().filter_map(|id| scenario.lanelet(*id)).any(|l| l.contains(p)),
    };
    let orientation = goal.orientation.is_none_or(|i| {
        let width = i.end - i.start;
        width >= std::f64::consts::TAU || (state.orientation - i.start).rem_euclid(std::f64::consts::TAU) <= width
    });
    (goal.time.0..=goal.time.1).contains(&state.time_step)
        && inside
        && orientation
        && goal.velocity.is_none_or(|i| i.contains(state.velocity))
}

fn shape_contains(shape: &Shape, p: Point) -> bool {
    match shape {
        Shape::Rectangle { length, width, center, orientation } => {
            let (sin, cos) = orientation.sin_cos();
            let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
            (cos * dx + sin * dy).abs() <= 0.5 * length && (-sin * dx + cos * dy).abs() <= 0.5 * width
        }
        Shape::Circle { radius, center } => (p[0] - center[0]).hypot(p[1] - center[1]) <= *radius,
        Shape::Polygon { vertices } => polygon_contains(vertices, p),
    }
}

/// The solution file: the ego's states as a KS trajectory of vehicle type 2, under the configured cost
/// function, with the planning time in seconds.
pub fn solution_xml(scenario: &Scenario, outcome: &Outcome, cost_function: &str) -> String {
    let mut xml = String::from("<?xml version=\"1.0\" ?>\n");
    xml += &format!(
        "<CommonRoadSolution benchmark_id=\"KS{VEHICLE_TYPE}:{cost_function}:{}:{}\" computation_time=\"{}\">\n",
        scenario.id,
        scenario.version,
        (outcome.planning_time_ms / 1e3).max(1e-6)
    );
    xml += &format!("  <ksTrajectory planningProblem=\"{}\">\n", scenario.problem.id);
    for s in &outcome.states {
        xml += &format!(
            "    <ksState><x>{}</x><y>{}</y><steeringAngle>{}</steeringAngle><velocity>{}</velocity>\
             <orientation>{}</orientation><time>{}</time></ksState>\n",
            s.x, s.y, s.steering_angle, s.velocity, s.orientation, s.time_step
        );
    }
    xml + "  </ksTrajectory>\n</CommonRoadSolution>\n"
}

#[cfg(test)]
mod tests {
    use std::f64::consts::FRAC_PI_2;

    use lap_planner::track::{Track, Waypoint};

    use super::*;

    #[test]
    fn the_reference_speed_lets_the_steering_wind_on_and_brakes_for_every_bound() {
        // A stadium: 200 m straights joined by half circles of 15 m, whose curvature steps at each join.
        let at = |x: f64, y: f64| Waypoint { x, y, width_left: 4.0, width_right: 4.0 };
        let half_circle = |cx: f64, from: f64| {
            (0..15)
                .map(move |k| from + std::f64::consts::PI * k as f64 / 15.0)
                .map(move |a| (cx + 15.0 * a.cos(), 15.0 + 15.0 * a.sin()))
        };
        let mut line: Vec<Waypoint> = (0..40).map(|k| at(5.0 * k as f64, 0.0)).collect();
        line.extend(half_circle(200.0, -FRAC_PI_2).map(|(x, y)| at(x, y)));
        line.extend((0..40).map(|k| at(200.0 - 5.0 * k as f64, 30.0)));
        line.extend(half_circle(0.0, FRAC_PI_2).map(|(x, y)| at(x, y)));
        let track = Track::from_waypoints("stadium", &line).expect("a track");
        let n = track.points().len();
        let (fast, limits) = (vec![30.0; n], vec![25.0; n]);
        let rate = BMW_320I.max_steer_rate / BMW_320I.wheelbase();
        let speeds = reference_speeds(&track, &fast, &limits, rate);
        let ds = track.ds();
        for i in 0..n {
            let p = &track.points()[i];
            let dk = (track.points()[(i + 1) % n].curvature - track.points()[(i + n - 1) % n].curvature) / (2.0 * ds);
            assert!(speeds[i] <= 25.0 && speeds[i] * dk.abs() <= rate + 1e-9, "at {i}: {} m/s, {p:?}", speeds[i]);
            // Slowing down ahead never asks more than the braking counted on.
            let next = speeds[(i + 1) % n];
            assert!(speeds[i] * speeds[i] - next * next <= 2.0 * BRAKING * ds + 1e-9, "at {i}");
        }
        // The joins are slow (the steering cannot wind on 1/15 m^-1 at speed: the track's line eases the
        // step over some metres, 13.2 m/s); mid-straight the limit holds.
        let slowest = speeds.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(slowest < 15.0, "{slowest}");
        let mid = track.project(100.0, 0.0, None).s;
        assert!((speeds[(mid / ds) as usize % n] - 25.0).abs() < 1e-9);
        // Without the steering's bound, only the limit.
        assert!(reference_speeds(&track, &fast, &limits, f64::INFINITY).iter().all(|v| (v - 25.0).abs() < 1e-9));
    }

    #[test]
    fn the_goal_schedule_paces_the_ego_into_its_windows() {
        let track = Track::builtin();
        let mut schedule =
            GoalSchedule { from_s: 200.0, to_s: 210.0, offset: 1.5, open_step: 95, aim_step: 100, speeds: (0.0, 1e9) };
        // 105 m to the region's middle in 10 s, no speed window: 10.5 m/s all the way.
        assert!((schedule.ceiling(&track, 100.0, 0, 0.1) - 10.5).abs() < 1e-6);
        // Arriving at 2.25 m/s (the 0-3 m/s window less a quarter of it): the speed falls linearly from
        // 18.75 m/s to it.
        schedule.speeds = (0.0, 3.0);
        assert!((schedule.ceiling(&track, 100.0, 0, 0.1) - 18.75).abs() < 1e-6);
        // Past the aimed step, braking at 3 m/s^2 to 2.25 m/s by the region's start; past the region, none.
        assert!((schedule.ceiling(&track, 100.0, 120, 0.1) - (2.25f64.powi(2) + 600.0).sqrt()).abs() < 1e-6);
        assert_eq!(schedule.ceiling(&track, 220.0, 0, 0.1), f64::INFINITY);
        // The line: the region's from 150 m before it until past it.
        assert_eq!(schedule.line(&track, 100.0), 1.5);
        assert_eq!(schedule.line(&track, 220.0), 0.0);
    }
}
