//! Planning a CommonRoad problem in closed loop, and writing the solution.
//!
//! At each of the scenario's time steps the planner sees the ego (the KS model's state) and every
//! obstacle present then (recorded states, as a sensor would report them), plans, and its first command
//! becomes the KS inputs for that step. The run ends at the first state inside a goal, or at the goal's
//! last time step. Clearance and collisions are measured afterwards with exact footprints (parry2d), so
//! the figures printed are ours and the checker's verdict stays independent.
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
use lap_planner::planner::{ConfigError, Decision, Planner};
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
    /// Time steps with part of the ego's footprint outside the route's lanes.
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
    let speeds = envelope.speeds().iter().zip(&road.speed_limits).map(|(v, limit)| v.min(*limit)).collect();
    let speed = Arc::new(SpeedEnvelope::from_speeds(speeds, track.ds()).ok_or(SolveError::Speed)?);
    let driver = Driver { scenario, road: &road, track, speed, config };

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

/// Whether part of the ego's footprint lies outside the route's lanes.
fn off_road(road: &Road, s: &KsState) -> bool {
    let at = road.track.project(s.x, s.y, None);
    let p = road.track.sample(at.s);
    let rel = s.orientation - p.heading;
    let extent = 0.5 * (BMW_320I.length * rel.sin().abs() + BMW_320I.width * rel.cos().abs());
    at.d + extent > p.width_left || at.d - extent < -p.width_right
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
