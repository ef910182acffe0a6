//! The shape-aware mode (paper sec. III-B with beta = 1, sec. III-C, SA case), after OBCA (Zhang et al.
//! 2020) and RDA (Han et al. 2023).
//!
//! SA plans with the cars' full boxes: the distance between the ego's box and each obstacle's enters
//! through the dual variables (lambda, mu) of eq. (dual), which turns it into a constraint that is linear
//! in the ego's position once the duals are fixed. The problem in states, actions and duals is non-convex,
//! so SA alternates: the dual group with the motion fixed (closed form for boxes, [`duals`]), then the
//! primal group with the duals fixed (a convex QP under the linearised eq. (1) and eq. (2), solved by
//! Clarabel, [`qp`]). Each primal solution is rolled out through the nonlinear model and is the nominal of
//! the next iteration.
//!
//! AM needs an initial motion, and a local method keeps the side of each car it starts on. The start is
//! the cheapest of the previous frame's motion (shifted to now) and the FD step's candidate paths (the
//! same tick's, so every side of every car is on offer) among those that stay on the track and whose
//! footprints keep `d_safe` from every car; with none, the one that keeps them farthest apart. SA then
//! spends its iterations on that start. The iterate it publishes is the best seen (the start included):
//! one that passes the safety check beats one that does not, then the lower cost, so more iterations never
//! make the plan worse (anytime).
//! The cost charges a lane blocked by a slower car beyond the horizon (`blocked`), and an iterate the car
//! cannot drive (outside the friction ellipse, or off the track) is never kept: the QP's model is
//! kinematic and knows no grip.
//! AM stops early once an iteration no longer moves the motion (`converged`): on most steps the warm
//! start is already near the optimum, and the further solves would change the plan by centimetres.
//!
//! The QP's shape is fixed (`max_obstacles` slots, the nearest cars; unused slots inactive), so its solver
//! is built once and only its data change. `budget_ns` bounds a step's iterations by the injected clock;
//! it is off by default because a budget makes a run depend on the machine's load (invariant 6), and on in
//! the service. Clarabel allocates inside its solve; everything else here is sized in `new`.

pub mod duals;
pub mod qp;

use std::sync::Arc;

use lap_proto::{EgoState, Mode};

use crate::clock::MonotonicNs;
use crate::forecast::{BRAKING_SHARE, Forecast, ForecastSettings, brake_in_time};
use crate::math::wrap_angle;
use crate::plan::{Candidates, ConfigError, Plan};
use crate::safety::BoxShape;
use crate::track::Track;
use crate::vehicle::{Action, ActionBounds, State, VehicleParams, ackermann_step};

use duals::{PlacedBox, separation};
use qp::{Collision, Corridor, PrimalQp, SolveError, Subproblem, Weights};

/// Settings of the SA mode. Its horizon and step are FD's: each mode seeds and replaces the other.
#[derive(Debug, Clone, PartialEq)]
pub struct SaConfig {
    /// Alternating-minimisation iterations per step, at most (the paper: 2 to 3).
    pub iterations: usize,
    /// AM has converged, and stops, once an iteration moves no planned position by more than this, m. The
    /// next tick starts from this one's plan, so AM goes on across ticks; a tick's further solves are what
    /// make its tail. At 10 cm one bench step in seven solved twice, and those made the p99; at 30 cm about
    /// one in a hundred does.
    pub converged: f64,
    /// Compute time per step after which no further iteration starts, ns; off when `None`.
    pub budget_ns: Option<u64>,
    /// Obstacle slots of the QP: the nearest cars in range fill them.
    pub max_obstacles: usize,
    /// Distance the optimisation keeps between the footprints, m; above the safety check's.
    pub d_safe: f64,
    /// A car and the ego at one step farther apart than this (centres) leave that row inactive, m.
    pub activation: f64,
    /// Distance kept from the track's edges to the car's centre, m (soft); at an angle to the track, the
    /// corners reach farther out, and the half length times the angle's sine is kept as well.
    pub edge_margin: f64,
    /// What a lane blocked by a slower car weighs in the choosing cost, in horizons of its lost speed
    /// (0: a blocked lane costs nothing beyond this horizon's speed term).
    pub blocked: f64,
    pub weights: Weights,
}

impl Default for SaConfig {
    fn default() -> Self {
        Self {
            iterations: 3,
            converged: 0.3,
            budget_ns: None,
            max_obstacles: 6,
            d_safe: 0.8,
            activation: 30.0,
            edge_margin: 1.5,
            blocked: 1.0,
            weights: Weights {
                position: 1.0,
                heading: 5.0,
                speed: 0.2,
                steer: 10.0,
                speed_rate: 1.0,
                steer_rate: 100.0,
                proximal: 0.5,
                slack_linear: 300.0,
                slack_quadratic: 3000.0,
                edge_linear: 1000.0,
                edge_quadratic: 30000.0,
            },
        }
    }
}

/// Most AM iterations SA accepts per step.
pub const MAX_ITERATIONS: usize = 20;
/// Most obstacle slots SA accepts.
pub const MAX_SLOTS: usize = 32;

impl SaConfig {
    /// Checks every field; `min_distance` is the safety check's, which `d_safe` must exceed.
    pub fn validate(&self, min_distance: f64) -> Result<(), ConfigError> {
        if !(1..=MAX_ITERATIONS).contains(&self.iterations) {
            return Err(ConfigError::Count("sa.iterations", self.iterations, MAX_ITERATIONS));
        }
        if !(1..=MAX_SLOTS).contains(&self.max_obstacles) {
            return Err(ConfigError::Count("sa.max_obstacles", self.max_obstacles, MAX_SLOTS));
        }
        let w = &self.weights;
        let positive = [
            ("sa.d_safe", self.d_safe),
            ("sa.activation", self.activation),
            ("sa.weights.speed", w.speed),
            ("sa.weights.steer", w.steer),
            ("sa.weights.slack_quadratic", w.slack_quadratic),
            ("sa.weights.edge_quadratic", w.edge_quadratic),
        ];
        if let Some(&(name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(ConfigError::NotPositive(name, v));
        }
        let non_negative = [
            ("sa.converged", self.converged),
            ("sa.edge_margin", self.edge_margin),
            ("sa.blocked", self.blocked),
            ("sa.weights.position", w.position),
            ("sa.weights.heading", w.heading),
            ("sa.weights.speed_rate", w.speed_rate),
            ("sa.weights.steer_rate", w.steer_rate),
            ("sa.weights.proximal", w.proximal),
            ("sa.weights.slack_linear", w.slack_linear),
            ("sa.weights.edge_linear", w.edge_linear),
        ];
        if let Some(&(name, v)) = non_negative.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(ConfigError::Negative(name, v));
        }
        if self.d_safe <= min_distance {
            return Err(ConfigError::SafeDistance { d_safe: self.d_safe, min_distance });
        }
        Ok(())
    }
}

/// Which subproblems SA keeps (a copy each: this allocates, so it is off by default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Recording {
    #[default]
    Off,
    /// The ones Clarabel failed on: the fixtures of the replay tests.
    Failures,
    /// Every one: the input of the cvxpy check.
    All,
}

/// A subproblem SA solved (or failed to), as recorded.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recorded {
    pub problem: Subproblem,
    /// Clarabel's optimal objective, constants included; `None` when the solve failed.
    pub objective: Option<f64>,
    pub error: Option<String>,
}

/// Room left between a published footprint and the track's edge for the car's tracking error, m.
const EDGE_TOLERANCE: f64 = 0.2;

/// How far ahead of the horizon's end a slower car blocks its lane, m.
const BLOCKED_RANGE: f64 = 40.0;

/// The seed index of the warm start.
const WARM: usize = usize::MAX;

/// Solves a subproblem on its own (replays of dumped ones).
pub fn solve_subproblem(problem: &Subproblem) -> Result<f64, SolveError> {
    let mut qp = PrimalQp::new(problem.horizon(), problem.slots, problem.weights)?;
    qp.solve(problem).map(|s| s.objective)
}

/// A motion: H + 1 states and H actions, with its cost, its exact clearance, and by how much it falls
/// short of SA's margins (d_safe plus the braking distance of each closing speed) at worst.
#[derive(Debug, Clone)]
struct Motion {
    states: Vec<State>,
    actions: Vec<Action>,
    cost: f64,
    clearance: f64,
    deficit: f64,
}

impl Motion {
    fn new(horizon: usize) -> Self {
        Self {
            states: vec![State::zeros(); horizon + 1],
            actions: vec![Action::zeros(); horizon],
            cost: f64::INFINITY,
            clearance: 0.0,
            deficit: f64::INFINITY,
        }
    }

    fn copy_from(&mut self, other: &Motion) {
        self.states.copy_from_slice(&other.states);
        self.actions.copy_from_slice(&other.actions);
        self.cost = other.cost;
        self.clearance = other.clearance;
        self.deficit = other.deficit;
    }

    /// Passing the safety check first; then keeping the margins, and among those the lower cost; short of
    /// them, the smaller shortfall (which favours braking); failing the check, the larger clearance.
    fn better_than(&self, other: &Motion, min_distance: f64) -> bool {
        let (safe, other_safe) = (self.clearance >= min_distance, other.clearance >= min_distance);
        if safe != other_safe {
            return safe;
        }
        if !safe {
            return self.clearance > other.clearance;
        }
        match (self.deficit <= 0.0, other.deficit <= 0.0) {
            (true, true) => self.cost < other.cost,
            (false, false) => self.deficit < other.deficit,
            (keeps, _) => keeps,
        }
    }
}

/// The SA planner of one vehicle.
#[derive(Debug)]
pub struct SaPlanner {
    track: Arc<Track>,
    car: VehicleParams,
    config: SaConfig,
    clock: MonotonicNs,
    dt: f64,
    horizon: usize,
    min_distance: f64,
    bounds: ActionBounds,
    ego_shape: BoxShape,
    hint: Option<usize>,
    qp: PrimalQp,
    sub: Subproblem,
    /// The tracked obstacles in the QP's slots, nearest first, with their distance now.
    slots: Vec<(f64, usize)>,
    /// Where the line at v* + gamma would be at steps 1..=H: the measure of a motion's progress.
    pace: Vec<[f64; 2]>,
    /// The line's curvature at each step of the reference, 1/m.
    bends: Vec<f64>,
    /// The track point at the pace's end: where a motion's end is searched from (no whole-loop search).
    end_hint: Option<usize>,
    /// Seeds' costs and indices, sorted each step.
    seeds: Vec<(f64, usize)>,
    /// AM's iterate (and the warm start while seeds are chosen), and the best motion seen this step.
    current: Motion,
    best: Motion,
    /// The last published motion's actions and states and the time they started, for the warm start.
    previous: Vec<Action>,
    previous_states: Vec<State>,
    previous_at: Option<u64>,
    recording: Recording,
    recorded: Vec<Recorded>,
    plan: Plan,
}

impl SaPlanner {
    /// A planner for `car` on `track` with the forecast's horizon, step and safety check (`shared`), seeded
    /// each step with up to `candidates` motions; the settings are checked first.
    pub fn new(
        track: Arc<Track>,
        car: VehicleParams,
        config: SaConfig,
        shared: &ForecastSettings,
        candidates: usize,
        clock: MonotonicNs,
    ) -> Result<Self, ConfigError> {
        let (horizon, dt, min_distance) = (shared.horizon, shared.dt, shared.min_distance);
        config.validate(min_distance)?;
        let qp = PrimalQp::new(horizon, config.max_obstacles, config.weights)
            .map_err(|e| ConfigError::Solver(e.to_string()))?;
        let mut sub = Subproblem::new(horizon, config.max_obstacles, config.weights);
        let ego_shape = BoxShape { half_length: 0.5 * car.length, half_width: 0.5 * car.width };
        let bounds = ActionBounds::for_vehicle(&car, dt);
        sub.dt = dt;
        sub.wheelbase = car.wheelbase;
        sub.ego_half_length = ego_shape.half_length;
        sub.ego_half_width = ego_shape.half_width;
        sub.u_min = [bounds.u_min[0], bounds.u_min[1]];
        sub.u_max = [bounds.u_max[0], bounds.u_max[1]];
        Ok(Self {
            slots: Vec::with_capacity(config.max_obstacles + 1),
            seeds: Vec::with_capacity(candidates + 1),
            pace: vec![[0.0; 2]; horizon],
            bends: vec![0.0; horizon],
            end_hint: None,
            current: Motion::new(horizon),
            best: Motion::new(horizon),
            previous: vec![Action::zeros(); horizon],
            previous_states: vec![State::zeros(); horizon + 1],
            previous_at: None,
            recording: Recording::Off,
            recorded: Vec::new(),
            plan: Plan::with_capacity(horizon + 1),
            track,
            car,
            config,
            clock,
            dt,
            horizon,
            min_distance,
            bounds,
            ego_shape,
            hint: None,
            qp,
            sub,
        })
    }

    pub fn config(&self) -> &SaConfig {
        &self.config
    }

    /// The plan of the last step.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Which subproblems to keep from now on.
    pub fn record(&mut self, recording: Recording) {
        self.recording = recording;
    }

    /// The subproblems recorded since the last call.
    pub fn take_recorded(&mut self) -> Vec<Recorded> {
        std::mem::take(&mut self.recorded)
    }

    /// One SA step at `now_ns` for `ego` against this step's `forecast`, seeded with the `candidates` of
    /// FD's step at this same instant, under the speed shift `gamma` (m/s).
    pub(crate) fn step(
        &mut self,
        now_ns: u64,
        ego: &EgoState,
        forecast: &Forecast,
        candidates: &dyn Candidates,
        gamma: f64,
    ) -> &Plan {
        let started = (self.clock)();
        let start = State::new(ego.pose.x, ego.pose.y, ego.pose.yaw);
        let prev = Action::new(ego.speed.max(0.0), ego.steer_angle);
        self.build_reference(ego, forecast, gamma);
        self.fill_slots(forecast, ego);
        let examined = self.choose_seed(now_ns, forecast, candidates, &start, &prev);

        let mut iterations = 0;
        let mut failed = 0;
        let mut min_dual_distance = f64::INFINITY;
        // The next iteration is assumed to take as long as the longest so far: Clarabel's time varies
        // between iterations of one step, and the budget is there for the step's deadline.
        let mut longest_iteration = 0;
        for _ in 0..self.config.iterations {
            let elapsed = (self.clock)().saturating_sub(started);
            if self.config.budget_ns.is_some_and(|b| elapsed + longest_iteration > b) {
                break;
            }
            let t0 = (self.clock)();
            min_dual_distance = self.fill_subproblem(forecast, &start, &prev);
            let solved = self.qp.solve(&self.sub);
            iterations += 1;
            if self.recording == Recording::All || (self.recording == Recording::Failures && solved.is_err()) {
                let (objective, error) = match &solved {
                    Ok(s) => (Some(s.objective), None),
                    Err(e) => (None, Some(e.to_string())),
                };
                self.recorded.push(Recorded { problem: self.sub.clone(), objective, error });
            }
            if solved.is_err() {
                failed += 1;
                break;
            }
            // AM goes on from its own iterate; the best one seen is what gets published.
            for h in 0..self.horizon {
                self.current.actions[h] = self.qp.action(h);
            }
            roll_out(&self.car, &self.bounds, self.dt, &start, &prev, &mut self.current);
            self.current.cost = self.cost(forecast, &self.current.states, &self.current.actions);
            self.current.clearance = forecast.clearance_of(&self.current.states);
            self.current.deficit = self.deficit(forecast, &self.current.states, &self.current.actions);
            // The QP's corridor is soft and its model knows no grip: an iterate the car cannot drive is not kept.
            if self.drivable(&prev, &self.current.states, &self.current.actions)
                && self.current.better_than(&self.best, self.min_distance)
            {
                self.best.copy_from(&self.current);
            }
            longest_iteration = longest_iteration.max((self.clock)().saturating_sub(t0));
            if self.qp.largest_move() < self.config.converged {
                break;
            }
        }

        self.plan.write(Mode::Sa, now_ns, &self.car, ego, self.dt, &self.best.states, &self.best.actions);
        self.previous.copy_from_slice(&self.best.actions);
        self.previous_states.copy_from_slice(&self.best.states);
        self.previous_at = Some(now_ns);
        let last = self.best.states[self.horizon];
        let at_end = self.track.project(last[0], last[1], self.hint);
        let stats = &mut self.plan.stats;
        stats.feasible = self.best.clearance >= self.min_distance && self.best.deficit <= 0.0;
        stats.candidates = examined;
        stats.feasible_candidates = usize::from(self.best.deficit <= 0.0);
        stats.obstacles = self.slots.len();
        stats.min_clearance = min_dual_distance;
        stats.exact_clearance = self.best.clearance;
        stats.required_clearance = forecast.required_clearance();
        stats.replaced = false;
        stats.target_offset = at_end.d;
        let v_end = self.best.actions[self.horizon - 1][0];
        stats.speed_level = v_end / self.sub.reference_speeds[self.horizon - 1].max(1.0);
        stats.iterations = iterations;
        stats.failed_solves = failed;
        stats.solve_ns = (self.clock)().saturating_sub(started);
        &self.plan
    }

    /// The reference speeds v* + gamma, moving towards it within the car's acceleration and braking limits
    /// from the car's speed, and the pace: where the line would be at them.
    fn build_reference(&mut self, ego: &EgoState, forecast: &Forecast, gamma: f64) {
        let at = self.track.project(ego.pose.x, ego.pose.y, self.hint);
        self.hint = Some(at.index);
        let car = &self.car;
        let (mut s, mut v) = (at.s, ego.speed.max(0.0));
        // The targets along the line, lowered where braking in time asks it (as FD's).
        for h in 0..self.horizon {
            let target = forecast.target_speed(s, 0.0, gamma);
            let up = (car.drive_accel_at(v).min(car.grip_long) - car.drag_decel_at(v)).max(0.0) * self.dt;
            v = target.clamp((v - car.grip_long * self.dt).max(0.0), v + up);
            self.sub.reference_speeds[h] = target;
            self.bends[h] = self.track.sample(s).curvature;
            s += v * self.dt;
        }
        let (speeds, bends) = (&mut self.sub.reference_speeds, &self.bends);
        brake_in_time(speeds, bends, car, forecast.settings().brake_share, self.dt);
        let (mut s, mut v) = (at.s, ego.speed.max(0.0));
        for h in 0..self.horizon {
            let target = self.sub.reference_speeds[h];
            let up = (car.drive_accel_at(v).min(car.grip_long) - car.drag_decel_at(v)).max(0.0) * self.dt;
            v = target.clamp((v - car.grip_long * self.dt).max(0.0), v + up);
            self.sub.reference_speeds[h] = v;
            s += v * self.dt;
            let (x, y, _) = self.track.to_world(s, 0.0);
            self.pace[h] = [x, y];
        }
        let points = self.track.points().len();
        self.end_hint = Some((self.track.wrap_s(s) / self.track.ds()) as usize % points);
    }

    /// The nearest tracked obstacles fill the slots.
    fn fill_slots(&mut self, forecast: &Forecast, ego: &EgoState) {
        self.slots.clear();
        for i in 0..forecast.obstacle_count() {
            let (_, pose) = forecast.obstacle_at(i, 0);
            let distance = (pose.0 - ego.pose.x).hypot(pose.1 - ego.pose.y);
            self.slots.push((distance, i));
            self.slots.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            self.slots.truncate(self.config.max_obstacles);
        }
    }

    /// The start of AM (see the module doc) into `best`; returns how many seeds were examined.
    fn choose_seed(
        &mut self,
        now_ns: u64,
        forecast: &Forecast,
        candidates: &dyn Candidates,
        start: &State,
        prev: &Action,
    ) -> usize {
        // The previous motion, shifted to now and driven from where the car is, steered back onto its
        // path: replayed open loop, a drift since it was planned would be planned again, tick after tick.
        let shift = self.previous_at.and_then(|at| now_ns.checked_sub(at)).map(|age| age as f64 * 1e-9 / self.dt);
        let warm = shift.filter(|s| *s < self.horizon as f64);
        self.seeds.clear();
        if let Some(shift) = warm {
            let at = |v: &[State], t: f64| {
                let (k, frac) = (t.floor() as usize, t.fract());
                let (a, b) = (v[k.min(self.horizon)], v[(k + 1).min(self.horizon)]);
                a + (b - a) * frac
            };
            for h in 0..self.horizon {
                let t = h as f64 + shift;
                let (k, frac) = (t.floor() as usize, t.fract());
                let a = self.previous[k.min(self.horizon - 1)];
                let b = self.previous[(k + 1).min(self.horizon - 1)];
                self.current.actions[h] = a + (b - a) * frac;
            }
            let (previous, horizon) = (&self.previous_states, self.horizon);
            let path = |h: usize| Some(at(previous, (h as f64 + shift).min(horizon as f64)));
            roll_out_tracking(&self.car, &self.bounds, self.dt, start, prev, &mut self.current, path);
            if self.stays_on_track(&self.current.states) {
                self.seeds.push((self.cost(forecast, &self.current.states, &self.current.actions), WARM));
            }
        }
        for k in 0..candidates.count() {
            if let Some((states, actions)) = candidates.candidate(k) {
                self.seeds.push((self.cost(forecast, states, actions), k));
            }
        }
        self.seeds.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // In order of cost, until one keeps the margins and passes the check; else the best by
        // `Motion::better_than`. FD's paths too must stay on the track (its lane targets do, the motion to
        // a target need not; the warm start was checked above); with none that does, any start will do.
        let (mut chosen, mut chosen_rank) = (WARM, (false, f64::NEG_INFINITY, f64::INFINITY));
        let mut examined = 0;
        for on_track_only in [true, false] {
            for &(_, k) in &self.seeds {
                let (states, actions) = self.seed(candidates, k);
                if on_track_only && k != WARM && !self.stays_on_track(states) {
                    continue;
                }
                examined += 1;
                let clearance = forecast.clearance_of(states);
                let deficit = if clearance >= self.min_distance {
                    self.deficit(forecast, states, actions)
                } else {
                    f64::INFINITY
                };
                let better = match (clearance >= self.min_distance, chosen_rank.0) {
                    (true, false) => true,
                    (false, true) => false,
                    (false, false) => clearance > chosen_rank.1,
                    (true, true) => deficit < chosen_rank.2,
                };
                if better {
                    (chosen, chosen_rank) = (k, (clearance >= self.min_distance, clearance, deficit));
                }
                if deficit <= 0.0 {
                    break;
                }
            }
            if examined > 0 {
                break;
            }
        }
        match candidates.candidate(chosen) {
            Some((states, actions)) => {
                self.best.states.copy_from_slice(states);
                self.best.actions.copy_from_slice(actions);
            }
            None => self.best.copy_from(&self.current),
        }
        self.best.cost = self.cost(forecast, &self.best.states, &self.best.actions);
        (self.best.clearance, self.best.deficit) = (chosen_rank.1, chosen_rank.2);
        self.current.copy_from(&self.best);
        examined
    }

    /// Seed k: FD's candidate k, or the warm start (in `current`).
    fn seed<'a>(&'a self, candidates: &'a dyn Candidates, k: usize) -> (&'a [State], &'a [Action]) {
        if k == WARM {
            (&self.current.states, &self.current.actions)
        } else {
            candidates.candidate(k).unwrap_or((&self.current.states, &self.current.actions))
        }
    }

    /// Whether the footprint stays within the track's edges, less `EDGE_TOLERANCE` for the tracking error,
    /// along `states` (from step 1).
    fn stays_on_track(&self, states: &[State]) -> bool {
        let mut hint = self.hint;
        states.iter().skip(1).all(|s| {
            let at = self.track.project(s[0], s[1], hint);
            hint = Some(at.index);
            let p = self.track.sample(at.s);
            let (sin, cos) = wrap_angle(s[2] - p.heading).sin_cos();
            let extent = self.ego_shape.half_length * sin.abs() + self.ego_shape.half_width * cos.abs();
            at.d + extent <= p.width_left - EDGE_TOLERANCE && at.d - extent >= -p.width_right + EDGE_TOLERANCE
        })
    }

    /// Whether the car can drive the motion: within the friction ellipse at every step (the lateral
    /// acceleration v^2 tan(psi) / L, and the longitudinal one the tyres give against drag, within the grip
    /// that leaves) and on the track.
    fn drivable(&self, prev: &Action, states: &[State], actions: &[Action]) -> bool {
        let car = &self.car;
        let mut before = prev[0];
        actions.iter().all(|u| {
            let lateral = u[0] * u[0] * u[1].tan() / car.wheelbase;
            let longitudinal = (u[0] - before) / self.dt + car.drag_decel_at(u[0]);
            before = u[0];
            lateral.abs() <= car.grip_lat && longitudinal.abs() <= car.long_grip_left(lateral)
        }) && self.stays_on_track(states)
    }

    /// How far a motion falls short of its margin from the cars in the slots, at worst over the steps, m
    /// (0: it keeps every margin).
    fn deficit(&self, forecast: &Forecast, states: &[State], actions: &[Action]) -> f64 {
        let abortable = forecast.settings().abortable_passes;
        let mut deficit = 0.0f64;
        for h in 1..=self.horizon {
            let s = states[h];
            let ego = PlacedBox::new(&self.ego_shape, (s[0], s[1], s[2]));
            for &(_, index) in &self.slots {
                let (shape, pose) = forecast.obstacle_at(index, h);
                if (pose.0 - s[0]).hypot(pose.1 - s[1]) > self.config.activation {
                    continue;
                }
                let obstacle = PlacedBox::new(&shape, pose);
                let (distance, duals) = separation(&ego, &obstacle);
                let v = velocities(forecast, states, actions, h, index, self.dt);
                let (margin, _) =
                    margin(&self.config, &self.car, abortable, duals.normal(&obstacle), (&ego, &obstacle), v);
                deficit = deficit.max(margin - distance);
            }
        }
        deficit
    }

    /// The cost a published motion is chosen by: its distance from the pace (lateral and lost progress)
    /// and from v* + gamma, and the lane it ends in when a slower car blocks it. The QP's own cost is its
    /// contouring form (lateral error and speed).
    fn cost(&self, forecast: &Forecast, states: &[State], actions: &[Action]) -> f64 {
        let w = &self.config.weights;
        let mut cost = 0.0;
        for h in 0..self.horizon {
            let r = self.pace[h];
            let s = states[h + 1];
            cost += w.position * ((s[0] - r[0]).powi(2) + (s[1] - r[1]).powi(2));
            cost += w.speed * (actions[h][0] - self.sub.reference_speeds[h]).powi(2);
        }
        cost + self.blocked(forecast, &states[self.horizon])
    }

    /// The cost of ending at `end` behind a slower car: within a 2 s horizon following it costs little, so
    /// a car beside one and behind the next would plan to move out later at every step. A car up to
    /// `BLOCKED_RANGE` ahead of the end, slower than v* + gamma there, charges the speed term of
    /// `blocked` more horizons at its speed, in proportion to how much it overlaps the end's lane (across,
    /// both half widths and `d_safe`).
    fn blocked(&self, forecast: &Forecast, end: &State) -> f64 {
        if self.config.blocked == 0.0 {
            return 0.0;
        }
        let at = self.track.project(end[0], end[1], self.end_hint);
        let target = self.sub.reference_speeds[self.horizon - 1];
        let mut worst = 0.0f64;
        for &(_, i) in &self.slots {
            let (s, d, v) = forecast.obstacle_on_track(i, self.horizon);
            let gap = self.track.signed_gap(at.s, s);
            if gap <= 0.0 || gap > BLOCKED_RANGE || v >= target {
                continue;
            }
            let lane =
                self.ego_shape.half_width + forecast.obstacle_at(i, self.horizon).0.half_width + self.config.d_safe;
            let overlap = (1.0 - (d - at.d).abs() / lane).max(0.0);
            worst = worst.max(overlap * (target - v).powi(2));
        }
        self.config.blocked * self.config.weights.speed * self.horizon as f64 * worst
    }

    /// The subproblem about AM's current iterate: the dual step for every slot and step, the corridor,
    /// the rate bounds; returns the smallest dual (box-to-box) distance along the nominal.
    fn fill_subproblem(&mut self, forecast: &Forecast, start: &State, prev: &Action) -> f64 {
        let abortable = forecast.settings().abortable_passes;
        let sub = &mut self.sub;
        for (n, s) in sub.nominal_states.iter_mut().zip(&self.current.states) {
            *n = [s[0], s[1], s[2]];
        }
        for (n, a) in sub.nominal_actions.iter_mut().zip(&self.current.actions) {
            *n = [a[0], a[1]];
        }
        sub.start = [start[0], start[1], start[2]];
        sub.prev_action = [prev[0], prev[1]];
        let car = &self.car;
        for h in 0..self.horizon {
            let before = if h == 0 { sub.prev_action[0] } else { sub.nominal_actions[h - 1][0] };
            let engine = (car.drive_accel_at(before) - car.drag_decel_at(before)).max(0.0) * self.dt;
            sub.du_min[h] = [self.bounds.du_min[0], self.bounds.du_min[1]];
            sub.du_max[h] = [engine.min(self.bounds.du_max[0]), self.bounds.du_max[1]];
        }
        let mut hint = self.hint;
        let mut closest = f64::INFINITY;
        for h in 1..=self.horizon {
            let nominal = sub.nominal_states[h];
            let at = self.track.project(nominal[0], nominal[1], hint);
            hint = Some(at.index);
            let p = self.track.sample(at.s);
            let (ox, oy, heading) = self.track.to_world(at.s, forecast.line_offset());
            // s* where the nominal is along the line kept to: the position cost is the lateral (contouring) error,
            // and progress comes from the speed term; its heading unwrapped next to the nominal's.
            sub.reference_states[h] = [ox, oy, nominal[2] + wrap_angle(heading - nominal[2])];
            let corner = self.ego_shape.half_length * wrap_angle(nominal[2] - p.heading).sin().abs();
            sub.corridor[h - 1] = Corridor {
                normal: [-p.heading.sin(), p.heading.cos()],
                origin: [ox, oy],
                lo: -p.width_right + self.config.edge_margin + corner,
                hi: p.width_left - self.config.edge_margin - corner,
            };
            let ego = PlacedBox::new(&self.ego_shape, (nominal[0], nominal[1], nominal[2]));
            for i in 0..self.config.max_obstacles {
                let slot = &mut sub.collisions[i * self.horizon + h - 1];
                *slot = Collision::default();
                let Some(&(_, index)) = self.slots.get(i) else { continue };
                let (shape, pose) = forecast.obstacle_at(index, h);
                if (pose.0 - nominal[0]).hypot(pose.1 - nominal[1]) > self.config.activation {
                    continue;
                }
                let obstacle = PlacedBox::new(&shape, pose);
                let (distance, duals) = separation(&ego, &obstacle);
                closest = closest.min(distance);
                let v = velocities(forecast, &self.current.states, &self.current.actions, h, index, self.dt);
                let (margin, margin_slope) =
                    margin(&self.config, &self.car, abortable, duals.normal(&obstacle), (&ego, &obstacle), v);
                *slot = Collision { active: true, obstacle, duals, margin, margin_slope };
            }
        }
        closest
    }
}

/// The distance to keep from `obstacle` along the separating direction `n` (obstacle to ego), and how it
/// grows with the ego's speed (m per m/s): d_safe plus, when passes must stay `abortable`, the braking
/// distance of the speed at which the ego closes in along n, in the share that n points along the obstacle
/// and while the ego is in the obstacle's lane (behind it braking is the way out; once the ego is a d_safe
/// clear of it sideways, steering away is, and the distance kept is d_safe; in between the share ramps).
/// The QP takes the margin linearised in that speed, so a solution faster than its nominal keeps the larger
/// margin it needs.
fn margin(
    config: &SaConfig,
    car: &VehicleParams,
    abortable: bool,
    n: [f64; 2],
    (ego, obstacle): (&PlacedBox, &PlacedBox),
    velocities: Velocities,
) -> (f64, f64) {
    if !abortable {
        return (config.d_safe, 0.0);
    }
    let Velocities { heading, speed, other } = velocities;
    let (sin, cos) = heading.sin_cos();
    let (n_ego, n_other) = (n[0] * cos + n[1] * sin, n[0] * other[0] + n[1] * other[1]);
    let closing = (n_other - n_ego * speed).max(0.0);
    let (o_sin, o_cos) = obstacle.yaw.sin_cos();
    let along = n[0] * o_cos + n[1] * o_sin;
    let in_lane = 1.0 - (clear_sideways(ego, obstacle) / config.d_safe).clamp(0.0, 1.0);
    let per_closing = in_lane * along * along / (2.0 * BRAKING_SHARE * car.grip_long);
    (config.d_safe + per_closing * closing * closing, -2.0 * per_closing * closing * n_ego)
}

/// How far the ego's box is clear of `obstacle`'s sides, across the obstacle's heading, m (<= 0: the ego
/// is in its lane, ahead of it, behind it or touching it).
fn clear_sideways(ego: &PlacedBox, obstacle: &PlacedBox) -> f64 {
    let (sin, cos) = obstacle.yaw.sin_cos();
    let across = (ego.y - obstacle.y) * cos - (ego.x - obstacle.x) * sin;
    let (d_sin, d_cos) = (ego.yaw - obstacle.yaw).sin_cos();
    let reach = ego.half_length * d_sin.abs() + ego.half_width * d_cos.abs();
    across.abs() - reach - obstacle.half_width
}

/// The ego's heading and speed at step h (h >= 1) of a motion, and the tracked obstacle's velocity as
/// predicted there.
#[derive(Debug, Clone, Copy)]
struct Velocities {
    heading: f64,
    speed: f64,
    other: [f64; 2],
}

fn velocities(
    forecast: &Forecast,
    states: &[State],
    actions: &[Action],
    h: usize,
    index: usize,
    dt: f64,
) -> Velocities {
    let ((_, now), (_, before)) = (forecast.obstacle_at(index, h), forecast.obstacle_at(index, h - 1));
    Velocities {
        heading: states[h][2],
        speed: actions[h - 1][0],
        other: [(now.0 - before.0) / dt, (now.1 - before.1) / dt],
    }
}

/// The warm start's correction: the lateral error to the path it follows decays at this rate, 1/s,
/// critically damped.
const WARM_TRACKING_RATE: f64 = 1.5;

/// Drives `motion.actions` from `start` through the nonlinear model, each action clamped to eq. (2) and to
/// what the engine gives at that speed (as FD's rollout does); the clamped actions replace the asked ones.
fn roll_out(car: &VehicleParams, bounds: &ActionBounds, dt: f64, start: &State, prev: &Action, motion: &mut Motion) {
    roll_out_tracking(car, bounds, dt, start, prev, motion, |_| None);
}

/// As [`roll_out`], with each wheel angle corrected towards `path(h)` where it gives one, the state the
/// motion should be in at step h: its lateral and heading errors fed back through the curvature.
fn roll_out_tracking(
    car: &VehicleParams,
    bounds: &ActionBounds,
    dt: f64,
    start: &State,
    prev: &Action,
    motion: &mut Motion,
    path: impl Fn(usize) -> Option<State>,
) {
    motion.states[0] = *start;
    let mut last = *prev;
    let w = WARM_TRACKING_RATE;
    for h in 0..motion.actions.len() {
        let mut wanted = motion.actions[h];
        if let Some(target) = path(h) {
            let s = motion.states[h];
            let (sin, cos) = target[2].sin_cos();
            let lateral = -sin * (s[0] - target[0]) + cos * (s[1] - target[1]);
            let heading = wrap_angle(s[2] - target[2]);
            let v = wanted[0].max(5.0);
            let correction = -(2.0 * w * heading / v + w * w * lateral / (v * v));
            let steer = (wanted[1].tan() + car.wheelbase * correction).atan();
            if steer.is_finite() {
                wanted[1] = steer;
            }
        }
        let mut u = bounds.clamp(&last, &wanted);
        let engine = (car.drive_accel_at(last[0]) - car.drag_decel_at(last[0])).max(0.0) * dt;
        u[0] = u[0].min(last[0] + engine);
        if !u[0].is_finite() || !u[1].is_finite() {
            u = last;
        }
        motion.actions[h] = u;
        motion.states[h + 1] = ackermann_step(&motion.states[h], &u, car.wheelbase, dt);
        last = u;
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU64, Ordering};

    use super::*;
    use crate::clock::frozen_ns;
    use crate::plan::Decision;
    use crate::planner::Planner;
    use crate::reference::speed_envelope;
    use crate::testutil::{car_at, ego_at};
    use lap_proto::{Obstacle, SpeedCommand};

    fn planner(sa: SaConfig, clock: MonotonicNs) -> (Planner, Arc<Track>) {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        let fd = crate::fd::FdConfig::default();
        (Planner::new(track.clone(), speed, car, fd, sa, clock).expect("valid settings"), track)
    }

    const SA: Decision = Decision { mode: Mode::Sa, speed: SpeedCommand::Keep };

    #[test]
    fn the_warm_start_is_steered_back_onto_its_path() {
        let car = VehicleParams::metagrandprix();
        let (dt, horizon) = (0.1, 20);
        let bounds = ActionBounds::for_vehicle(&car, dt);
        // The path runs along the x axis at 30 m/s; the car starts half a metre to its left, parallel.
        let path = |h: usize| Some(State::new(3.0 * h as f64, 0.0, 0.0));
        let (start, prev) = (State::new(0.0, 0.5, 0.0), Action::new(30.0, 0.0));
        let mut motion = Motion::new(horizon);
        motion.actions.fill(Action::new(30.0, 0.0));
        roll_out_tracking(&car, &bounds, dt, &start, &prev, &mut motion, path);
        let end = motion.states[horizon];
        assert!(end[1].abs() < 0.1, "{end:?}");
        assert!(motion.states.iter().all(|s| s[1] > -0.05), "no overshoot: {:?}", motion.states);
        // Replayed open loop, the same actions keep the offset.
        motion.actions.fill(Action::new(30.0, 0.0));
        roll_out(&car, &bounds, dt, &start, &prev, &mut motion);
        assert!((motion.states[horizon][1] - 0.5).abs() < 1e-9);
    }

    #[test]
    fn on_a_free_road_it_keeps_the_line_and_accelerates() {
        let (mut p, track) = planner(SaConfig::default(), frozen_ns);
        let plan = p.step(0, &ego_at(&track, 100.0, 0.0, 30.0), &[], SA);
        // The seed is already the optimum: AM has converged after one iteration.
        assert_eq!((plan.stats.mode, plan.stats.iterations, plan.stats.failed_solves), (Mode::Sa, 1, 0));
        assert!(plan.stats.feasible && plan.stats.target_offset.abs() < 0.1, "{:?}", plan.stats);
        assert!(plan.control.throttle > 0.0 && plan.trajectory.points[20].v > 30.0, "{:?}", plan.control);
    }

    #[test]
    fn a_slower_car_ahead_is_passed_or_followed_keeping_the_margins() {
        let (mut p, track) = planner(SaConfig::default(), frozen_ns);
        for gap in [15.0, 25.0, 60.0] {
            let plan = p.step(0, &ego_at(&track, 100.0, 0.0, 27.0), &[car_at(&track, 1, 100.0 + gap, 0.3, 16.0)], SA);
            let stats = plan.stats;
            assert_eq!(stats.mode, Mode::Sa, "{gap}: {stats:?}");
            assert!(stats.feasible && stats.exact_clearance >= SaConfig::default().d_safe, "{gap}: {stats:?}");
        }
    }

    #[test]
    fn drifting_to_the_edge_beside_a_car_the_plan_stays_on_the_track() {
        // Out of the hairpin of the built-in circuit: the ego 2.7 m left of the line and still heading
        // out, level with a slower car on the right that it is passing.
        let (mut p, track) = planner(SaConfig::default(), frozen_ns);
        let mut ego = ego_at(&track, 4104.0, 2.7, 20.0);
        ego.pose.yaw += 0.04;
        let car = car_at(&track, 1, 4105.0, -0.66, 13.0);
        let plan = p.step(0, &ego, &[car], SA);
        assert_eq!(plan.stats.mode, Mode::Sa, "{:?}", plan.stats);
        let sa = p.sa();
        assert!(sa.stays_on_track(&sa.best.states), "{:?}", sa.best.states);
    }

    #[test]
    fn behind_a_slower_car_it_moves_to_the_lane_with_room_to_pass() {
        // 45 m ahead at 22 m/s against 30: within the horizon following costs no speed at all.
        let offset = |blocked: f64| {
            let (mut p, track) = planner(SaConfig { blocked, ..SaConfig::default() }, frozen_ns);
            let car = car_at(&track, 1, 145.0, 0.0, 22.0);
            let stats = p.step(0, &ego_at(&track, 100.0, 0.0, 30.0), &[car], SA).stats;
            assert!(stats.mode == Mode::Sa && stats.feasible, "{blocked}: {stats:?}");
            stats.target_offset
        };
        assert!(offset(0.0).abs() < 0.1, "stays in the car's lane");
        assert!(offset(1.0).abs() > 3.0, "moves out of it");
    }

    #[test]
    fn a_blocked_road_falls_back_to_braking() {
        let (mut p, track) = planner(SaConfig::default(), frozen_ns);
        let wall: Vec<Obstacle> = (0..5).map(|k| car_at(&track, k, 112.0, -5.0 + 2.5 * k as f64, 0.0)).collect();
        let plan = p.step(0, &ego_at(&track, 100.0, 0.0, 25.0), &wall, SA);
        assert!(!plan.stats.feasible || plan.stats.mode == Mode::Fd, "{:?}", plan.stats);
        assert!(plan.control.brake > 0.5 && plan.control.throttle == 0.0, "{:?}", plan.control);
    }

    /// A clock that moves 1 ms per reading.
    fn busy_ns() -> u64 {
        static NOW: AtomicU64 = AtomicU64::new(0);
        NOW.fetch_add(1_000_000, Ordering::Relaxed)
    }

    #[test]
    fn the_time_budget_stops_further_iterations() {
        let config = SaConfig { budget_ns: Some(4_000_000), converged: 0.0, ..SaConfig::default() };
        let (mut p, track) = planner(config, busy_ns);
        let plan = p.step(0, &ego_at(&track, 100.0, 0.0, 30.0), &[], SA);
        assert!((1..3).contains(&plan.stats.iterations), "{:?}", plan.stats);
    }

    #[test]
    fn without_a_convergence_tolerance_am_runs_every_iteration() {
        let (mut p, track) = planner(SaConfig { converged: 0.0, ..SaConfig::default() }, frozen_ns);
        assert_eq!(p.step(0, &ego_at(&track, 100.0, 0.0, 30.0), &[], SA).stats.iterations, 3);
    }

    #[test]
    fn a_car_at_an_angle_to_the_edge_keeps_its_corner_from_it() {
        let (mut p, track) = planner(SaConfig::default(), frozen_ns);
        // 2 m left of the line, heading for the left edge at 0.15 rad.
        let mut ego = ego_at(&track, 100.0, 2.0, 20.0);
        ego.pose.yaw += 0.15;
        p.step(0, &ego, &[], SA);
        let sa = p.sa();
        let (c, nominal) = (sa.sub.corridor[0], sa.sub.nominal_states[1]);
        let line = sa.track.sample(sa.track.project(nominal[0], nominal[1], None).s);
        let yaw = wrap_angle(nominal[2] - line.heading);
        // The corridor is the edges less the margin, and less what the corners reach beyond the centre.
        let corner = 0.5 * VehicleParams::metagrandprix().length * yaw.sin().abs();
        let margin = SaConfig::default().edge_margin + corner;
        assert!(yaw > 0.05 && corner > 0.1, "{yaw}");
        assert!((c.hi - (line.width_left - margin)).abs() < 1e-9, "{c:?}");
        assert!((c.lo - (margin - line.width_right)).abs() < 1e-9, "{c:?}");
    }

    #[test]
    fn the_margin_grows_with_the_speed_closing_in_as_its_slope_says() {
        let (config, car) = (SaConfig::default(), VehicleParams::metagrandprix());
        // A car ahead, driving along x at 20 m/s; the ego behind it, the separating direction pointing back.
        let ahead = PlacedBox { x: 20.0, y: 0.0, yaw: 0.0, half_length: 2.345, half_width: 0.925 };
        let behind = PlacedBox { x: 10.0, ..ahead };
        let at = |speed: f64| Velocities { heading: 0.0, speed, other: [20.0, 0.0] };
        let (m, slope) = margin(&config, &car, true, [-1.0, 0.0], (&behind, &ahead), at(30.0));
        let (faster, _) = margin(&config, &car, true, [-1.0, 0.0], (&behind, &ahead), at(30.001));
        assert!(m > config.d_safe && slope > 0.0, "{m} {slope}");
        assert!(((faster - m) / 0.001 - slope).abs() < 1e-3 * slope, "{slope} vs {}", (faster - m) / 0.001);
        // Slower than the car, or beside it, the margin is d_safe and does not grow.
        assert_eq!(margin(&config, &car, true, [-1.0, 0.0], (&behind, &ahead), at(15.0)), (config.d_safe, 0.0));
        assert_eq!(margin(&config, &car, true, [0.0, -1.0], (&behind, &ahead), at(30.0)), (config.d_safe, 0.0));
        // Behind it but out of its lane, corner to corner: half clear of it, half the braking distance;
        // a d_safe clear, none.
        let diagonal = [-std::f64::consts::FRAC_1_SQRT_2, -std::f64::consts::FRAC_1_SQRT_2];
        let half_clear = PlacedBox { y: -(2.0 * ahead.half_width + 0.5 * config.d_safe), ..behind };
        let clear = PlacedBox { y: -(2.0 * ahead.half_width + config.d_safe), ..behind };
        let (in_lane, _) = margin(&config, &car, true, diagonal, (&behind, &ahead), at(30.0));
        let (half, _) = margin(&config, &car, true, diagonal, (&half_clear, &ahead), at(30.0));
        assert!((half - config.d_safe - 0.5 * (in_lane - config.d_safe)).abs() < 1e-9, "{half} {in_lane}");
        assert_eq!(margin(&config, &car, true, diagonal, (&clear, &ahead), at(30.0)), (config.d_safe, 0.0));
    }

    #[test]
    fn settings_that_cannot_work_are_refused() {
        let ok = SaConfig::default();
        assert_eq!(ok.validate(0.3), Ok(()));
        let bad = [
            SaConfig { iterations: 0, ..ok.clone() },
            SaConfig { max_obstacles: 0, ..ok.clone() },
            SaConfig { d_safe: 0.2, ..ok.clone() },
            SaConfig { activation: f64::NAN, ..ok.clone() },
            SaConfig { converged: -0.1, ..ok.clone() },
            SaConfig { blocked: -1.0, ..ok.clone() },
            SaConfig { weights: Weights { proximal: -1.0, ..ok.weights }, ..ok.clone() },
        ];
        for config in bad {
            assert!(config.validate(0.3).is_err(), "{config:?}");
        }
    }
}
