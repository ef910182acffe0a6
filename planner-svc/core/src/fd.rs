//! The fast-driving mode (paper sec. III-B with beta = 0, sec. III-C, FD case).
//!
//! Candidates are M lateral offsets across the usable width of the track, each reached by a quintic
//! transition in Frenet coordinates, crossed with K speed levels. The transitions start on the line the
//! last published FD plan drives where the car is now (stitching), so the car's drift from it is an error
//! the tracking corrects in the first action; they start at the car (offset and slope) when it is more
//! than `stitch_tolerance` off that line or the last plan was SA's.
//! For each candidate an MPC under the Ackermann dynamics (eq. 1) and the action bounds (eq. 2) gives
//! (s^(m), u^(m)): a finite-horizon LQR on the model linearised along the candidate (the unconstrained
//! MPC in closed form), rolled out through the nonlinear model with every action clamped to eq. 2.
//!
//! The search over the path choice alpha keeps the candidates whose centre keeps every obstacle's centre
//! outside a keep-out box in track coordinates (`d_safe` along, lengthened ahead by the braking distance
//! of the closing speed, and `d_safe_lateral` across), with each obstacle where the step's forecast
//! predicts it (`crate::forecast`: along the track at its lane and its share of v*); each candidate is
//! pruned at its first violating step. It picks the feasible one closest to s* (the
//! reference line at v* + gamma). With none feasible the plan says so, and brakes along the candidate that
//! kept the most clearance.
//!
//! Its choice must also pass the safety check (`crate::safety`: exact footprint distances to every car in
//! range along the horizon): a candidate that fails is refused and the next cheapest feasible one is tried;
//! if none passes, the braking candidate that keeps the footprints farthest apart is published, and the
//! stats say so (`replaced`, `exact_clearance`). A car that is already closer than the check's distance
//! (it cut in) is inside the keep-out box now, so the boxes rule out every candidate; then the exact check
//! alone judges, and it asks only that a plan come no closer ([`crate::forecast::ESCAPE_SLACK`]). Braking
//! there left two cars side by side waiting for each other, for ever (traced in an overtake at the hairpin).
//!
//! FD sees obstacles as points: no shapes, no orientations. That is what makes it fast, and what makes
//! it fail in dense traffic, where the shape-aware mode takes over. The box is the least a point model
//! needs: one distance for all directions would either hit a car from behind or never pass one on a
//! street circuit's width. The braking distance keeps a pass abortable: FD may close in fast only where
//! it is already beside the car, so a pass that stops being feasible can still end behind it.
//!
//! Architecture invariant: `step` allocates nothing; every buffer is sized in `new`.

use std::sync::Arc;

use lap_proto::{EgoState, Mode, SpeedCommand};

use crate::clock::MonotonicNs;
use crate::forecast::{BRAKING_SHARE, Forecast, ForecastSettings, brake_in_time};
use crate::math::{Matrix3, Vector2, Vector3, wrap_angle};
use crate::plan::{Candidates, ConfigError, Plan};
use crate::track::{Frenet, Track};
use crate::vehicle::{Action, ActionBounds, State, VehicleParams, ackermann_step, linearize};

/// Share of the steering lock a candidate's line may ask for in a corner.
const STEERING_SHARE: f64 = 0.8;

/// Settings of the FD mode.
#[derive(Debug, Clone, PartialEq)]
pub struct FdConfig {
    /// Horizon steps H.
    pub horizon: usize,
    /// Step length, s.
    pub dt: f64,
    /// Lateral offsets M sampled evenly across the usable width; with the line inside it, the interior offset
    /// nearest the line is moved onto it.
    pub paths: usize,
    /// Speed levels, as fractions of the reference speed; 0, braking to a stop, must be one of them (it is
    /// the fallback when nothing else is safe).
    pub speed_levels: Vec<f64>,
    /// Safety distance between centre points along the path, m (it must cover a car length).
    pub d_safe: f64,
    /// Safety distance between centre points across the path, m (it must cover a car width).
    pub d_safe_lateral: f64,
    /// Least exact distance between the footprints along a published plan, m (the safety check).
    pub min_distance: f64,
    /// Distance kept from the track's edges to the car's centre, m.
    pub edge_margin: f64,
    /// Lateral acceleration a lane change may add, m/s^2: it sets the transition length.
    pub lane_change_accel: f64,
    /// Shortest lane-change transition, m.
    pub min_transition: f64,
    /// Velocity shift v0 of the speed command (gamma in {+v0, 0, -v0}), m/s.
    pub v0: f64,
    /// The share of the tyres' grip `acc` may use: v* + v0 is capped at the speed envelope of this share
    /// (or at v*, where that is lower). Above v*'s (the planning grip, 92 % in the simulator) and below 1:
    /// with the full grip as the cap, a tracking error in a corner taken at the limit finds no grip left,
    /// and `acc` ran the car off the built-in circuit (10 cars, seed 1; clean at 96 %).
    pub acc_grip_share: f64,
    /// The share of the braking grip (with drag) a reference speed counts on to come down in time to the
    /// targets later in its horizon; the rest of the grip is the tracking's margin. With it a raised
    /// target on a braking stretch (`acc`, or a decision changed mid-braking) is approached so that the
    /// plan can still brake to the corner, rather than followed at the limit and overshot.
    pub brake_share: f64,
    /// Obstacles farther than this are ignored, m.
    pub range: f64,
    /// LQR weights: lateral and longitudinal position error (1/m^2), heading error (1/rad^2).
    pub q_lateral: f64,
    pub q_longitudinal: f64,
    pub q_heading: f64,
    /// LQR weights on the deviation from the reference speed (s^2/m^2) and wheel angle (1/rad^2).
    pub r_speed: f64,
    pub r_steer: f64,
    /// Weight of the offset from the reference line in the choice among candidates (1/m^2).
    pub w_offset: f64,
    /// Keep every pass abortable: ahead of a car, FD's keep-out box and SA's margin grow by the braking
    /// distance of the closing speed. On where the other cars may brake at any moment (racing); off where
    /// their motion is known in advance (a recorded scenario), so a committed swerve around a car that is
    /// already within braking distance is allowed. Both modes read it here.
    pub abortable_passes: bool,
    /// Start each transition at the car's own curvature (from its wheel angle) rather than straight, so a
    /// reference replanned in the middle of a lane change does not ask the steering to jump. It matters
    /// where the steering is slow for the speed (a road car's 0.4 rad/s at 20 m/s, stepped at 10 Hz). Off
    /// by default: on the built-in circuit's overtakes it passed sooner but less often (20 runs at 1, 3, 5
    /// cars: 95/75/75 % against 100/95/85 %, measured).
    pub curvature_continuity: bool,
    /// Start each step's transitions on the line of the last step's plan (its offset, slope and bend where
    /// the car is now), when that plan went out and the car is within this many metres of it, so a car
    /// that drifts off the line is steered back by the tracking feedback at once; farther off, or after
    /// the other mode's plan, the transitions start at the car. 0 turns it off. Without it every plan
    /// starts at the car with no error to correct, and a car running wide out of a corner keeps its
    /// heading error step after step.
    pub stitch_tolerance: f64,
}

impl Default for FdConfig {
    fn default() -> Self {
        Self {
            horizon: 20,
            dt: 0.1,
            paths: 9,
            speed_levels: vec![1.0, 0.85, 0.7, 0.5, 0.0],
            d_safe: 6.0,
            d_safe_lateral: 2.5,
            min_distance: 0.3,
            edge_margin: 1.5,
            lane_change_accel: 3.0,
            min_transition: 12.0,
            v0: 3.0,
            acc_grip_share: 0.96,
            brake_share: 0.92,
            range: 150.0,
            q_lateral: 1.0,
            q_longitudinal: 0.05,
            q_heading: 10.0,
            r_speed: 0.5,
            r_steer: 20.0,
            w_offset: 0.2,
            abortable_passes: true,
            curvature_continuity: false,
            stitch_tolerance: 1.0,
        }
    }
}

impl FdConfig {
    /// Candidates per step: paths x speed levels.
    pub fn candidates(&self) -> usize {
        self.paths * self.speed_levels.len()
    }

    /// The settings of the step's forecast, and those SA shares.
    pub fn forecast(&self) -> ForecastSettings {
        ForecastSettings {
            horizon: self.horizon,
            dt: self.dt,
            range: self.range,
            // One beside us (centre less than half the box back) is still ours to avoid.
            beside: 0.5 * self.d_safe,
            min_distance: self.min_distance,
            acc_grip_share: self.acc_grip_share,
            brake_share: self.brake_share,
            abortable_passes: self.abortable_passes,
        }
    }

    /// Checks every field, so that a planner built from it cannot divide by zero, loop without end or
    /// plan NaN.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_HORIZON).contains(&self.horizon) {
            return Err(ConfigError::Count("fd.horizon", self.horizon, MAX_HORIZON));
        }
        if !(1..=MAX_PATHS).contains(&self.paths) {
            return Err(ConfigError::Count("fd.paths", self.paths, MAX_PATHS));
        }
        let levels = &self.speed_levels;
        if levels.len() > MAX_SPEED_LEVELS || levels.iter().any(|l| !(0.0..=1.5).contains(l)) || !levels.contains(&0.0)
        {
            return Err(ConfigError::SpeedLevels(MAX_SPEED_LEVELS));
        }
        let positive = [
            ("fd.dt", self.dt),
            ("fd.d_safe", self.d_safe),
            ("fd.d_safe_lateral", self.d_safe_lateral),
            ("fd.acc_grip_share", self.acc_grip_share),
            ("fd.brake_share", self.brake_share),
            ("fd.lane_change_accel", self.lane_change_accel),
            ("fd.min_transition", self.min_transition),
            ("fd.range", self.range),
            ("fd.r_speed", self.r_speed),
            ("fd.r_steer", self.r_steer),
        ];
        if let Some(&(name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(ConfigError::NotPositive(name, v));
        }
        let non_negative = [
            ("fd.min_distance", self.min_distance),
            ("fd.edge_margin", self.edge_margin),
            ("fd.v0", self.v0),
            ("fd.q_lateral", self.q_lateral),
            ("fd.q_longitudinal", self.q_longitudinal),
            ("fd.q_heading", self.q_heading),
            ("fd.w_offset", self.w_offset),
            ("fd.stitch_tolerance", self.stitch_tolerance),
        ];
        if let Some(&(name, v)) = non_negative.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(ConfigError::Negative(name, v));
        }
        Ok(())
    }
}

/// Longest horizon FD accepts, steps.
pub const MAX_HORIZON: usize = 200;
/// Most lateral offsets FD accepts.
pub const MAX_PATHS: usize = 41;
/// Most speed levels FD accepts.
pub const MAX_SPEED_LEVELS: usize = 10;

/// A lateral transition d(sigma) from (d0, slope0, bend0) to (d1, 0, 0) over `length` m of arc, then d1:
/// the quintic that starts where the car is in offset, slope and second derivative (the car's own
/// curvature against the line's), so the reference does not ask the steering to jump.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Transition {
    c: [f64; 6],
    length: f64,
    end: f64,
}

impl Transition {
    fn new(d0: f64, slope0: f64, bend0: f64, d1: f64, length: f64) -> Self {
        let (h, v, a, t) = (d1 - d0, slope0, bend0, length);
        let c = [
            d0,
            v,
            0.5 * a,
            (20.0 * h - 12.0 * v * t - 3.0 * a * t * t) / (2.0 * t.powi(3)),
            (-30.0 * h + 16.0 * v * t + 3.0 * a * t * t) / (2.0 * t.powi(4)),
            (12.0 * h - 6.0 * v * t - a * t * t) / (2.0 * t.powi(5)),
        ];
        Self { c, length, end: d1 }
    }

    /// Offset, slope and second derivative at arc `sigma` from the start.
    fn eval(&self, sigma: f64) -> (f64, f64, f64) {
        if sigma >= self.length {
            return (self.end, 0.0, 0.0);
        }
        let x = sigma.max(0.0);
        let c = &self.c;
        let d = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
        let d1 = c[1] + x * (2.0 * c[2] + x * (3.0 * c[3] + x * (4.0 * c[4] + x * 5.0 * c[5])));
        let d2 = 2.0 * c[2] + x * (6.0 * c[3] + x * (12.0 * c[4] + x * 20.0 * c[5]));
        (d, d1, d2)
    }
}

/// The buffers of one candidate.
#[derive(Debug, Clone)]
struct Candidate {
    offset: f64,
    level: f64,
    transition: Transition,
    reference: Vec<State>,
    reference_u: Vec<Action>,
    /// Arc length of the candidate's reference at each step, m (unwrapped from the ego's).
    arc: Vec<f64>,
    /// Reference-line (s*) offset of the candidate at each step, m.
    line_offset: Vec<f64>,
    v_star: Vec<f64>,
    states: Vec<State>,
    actions: Vec<Action>,
    cost: f64,
    clearance: f64,
    feasible: bool,
}

/// The line a step chose, for the next step to start on (`FdConfig::stitch_tolerance`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Chosen {
    stamp_ns: u64,
    /// Arc length where its transition starts, m.
    s0: f64,
    transition: Transition,
}

/// The FD planner of one vehicle.
#[derive(Debug)]
pub struct FdPlanner {
    track: Arc<Track>,
    car: VehicleParams,
    config: FdConfig,
    clock: MonotonicNs,
    bounds: ActionBounds,
    candidates: Vec<Candidate>,
    /// The feasible candidates, cheapest first (sized for all of them).
    order: Vec<usize>,
    gains: Vec<(crate::math::Matrix2x3<f64>, Vector2<f64>)>,
    plan: Plan,
    chosen: Option<Chosen>,
    /// Scratch: one candidate's target speed and its line's curvature per step.
    caps: Vec<f64>,
    bends: Vec<f64>,
}

impl FdPlanner {
    /// A planner for `car` on `track`; the settings are checked first.
    pub fn new(
        track: Arc<Track>,
        car: VehicleParams,
        config: FdConfig,
        clock: MonotonicNs,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let h = config.horizon;
        let candidate = Candidate {
            offset: 0.0,
            level: 1.0,
            transition: Transition::new(0.0, 0.0, 0.0, 0.0, 1.0),
            reference: vec![State::zeros(); h + 1],
            reference_u: vec![Action::zeros(); h],
            arc: vec![0.0; h + 1],
            line_offset: vec![0.0; h + 1],
            v_star: vec![0.0; h + 1],
            states: vec![State::zeros(); h + 1],
            actions: vec![Action::zeros(); h],
            cost: 0.0,
            clearance: f64::INFINITY,
            feasible: false,
        };
        Ok(Self {
            caps: vec![0.0; h + 1],
            bends: vec![0.0; h + 1],
            bounds: ActionBounds::for_vehicle(&car, config.dt),
            candidates: vec![candidate; config.candidates()],
            order: Vec::with_capacity(config.candidates()),
            gains: vec![(crate::math::Matrix2x3::zeros(), Vector2::zeros()); h],
            plan: Plan::with_capacity(h + 1),
            track,
            car,
            config,
            clock,
            chosen: None,
        })
    }

    pub fn config(&self) -> &FdConfig {
        &self.config
    }

    /// One FD step for `ego` against this step's `forecast`; see the module doc.
    pub fn step(&mut self, now_ns: u64, ego: &EgoState, forecast: &Forecast, speed_cmd: SpeedCommand) -> &Plan {
        let gamma = self.speed_shift(speed_cmd);
        self.plan_step(now_ns, ego, forecast, gamma, false)
    }

    /// A step that brakes to a stop (speed level 0, within the grip) in the lane the car is in: of the
    /// braking candidates, the one whose target offset is nearest the car's that passes the checks, else
    /// the safest braking one.
    pub fn stop_in_lane(&mut self, now_ns: u64, ego: &EgoState, forecast: &Forecast) -> &Plan {
        self.plan_step(now_ns, ego, forecast, 0.0, true)
    }

    fn plan_step(&mut self, now_ns: u64, ego: &EgoState, forecast: &Forecast, gamma: f64, stop: bool) -> &Plan {
        let started = (self.clock)();
        let at = *forecast.ego();
        let start = State::new(ego.pose.x, ego.pose.y, ego.pose.yaw);
        let required = forecast.required_clearance();

        let h = self.config.horizon;
        let (lo, hi) = self.usable_width(at.s, ego.speed.max(0.0) * self.config.dt * h as f64 + 10.0);
        let here = self.track.sample(at.s);
        // The car's own line's slope dd/ds, to first order in kappa d (the exact (1 - kappa d) tan(error)
        // made the car run wide in Macau's 7 m corners, measured).
        let slope0 = wrap_angle(ego.pose.yaw - here.heading).tan().clamp(-1.0, 1.0);
        // Its second derivative: the car's curvature less the line's, to the same order.
        let bend = (ego.steer_angle.tan() / self.car.wheelbase - here.curvature).clamp(-0.5, 0.5);
        let bend0 = if self.config.curvature_continuity && bend.is_finite() { bend } else { 0.0 };
        let (d0, slope0, bend0) = self.stitched(now_ns, &at).unwrap_or((at.d, slope0, bend0));
        let prev = Action::new(ego.speed.max(0.0), ego.steer_angle);

        let levels = self.config.speed_levels.len();
        let mut feasible_count = 0;
        for k in 0..self.candidates.len() {
            let (m, level) = (k / levels, self.config.speed_levels[k % levels]);
            let offset = self.offset(m, lo, hi, forecast.line_offset());
            self.build_reference(forecast, k, at.s, d0, (slope0, bend0), offset, level, gamma, ego);
            self.solve_lqr(k);
            self.roll_out(k, &start, &prev, forecast.line_offset());
            self.check(forecast, k);
            feasible_count += usize::from(self.candidates[k].feasible);
        }

        // The cheapest candidate that keeps FD's keep-out boxes and passes the exact safety check; else the
        // braking candidate that keeps the footprints farthest apart. `replaced` says the check changed
        // FD's own choice. A car already closer than `min_distance` is inside its keep-out box now, which
        // rules out every candidate: the exact check alone judges them then.
        let escaping = required < self.config.min_distance;
        self.order.clear();
        let candidates = &self.candidates;
        let allowed = |k: usize| !stop || candidates[k].level == 0.0;
        self.order.extend((0..candidates.len()).filter(|&k| allowed(k) && (escaping || candidates[k].feasible)));
        let key = |k: usize| if stop { (candidates[k].offset - d0).abs() } else { candidates[k].cost };
        self.order.sort_unstable_by(|&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
        let exact_clearance = |k: usize| forecast.clearance_of(&self.candidates[k].states);
        let safe = self.order.iter().map(|&k| (k, exact_clearance(k))).find(|&(_, e)| e >= required);
        let (best, exact) = safe.unwrap_or_else(|| self.safest_braking(forecast));
        let replaced = self.order.first().is_some_and(|&k| k != best);
        self.emit(now_ns, ego, best, feasible_count, forecast.obstacle_count());
        self.chosen = Some(Chosen { stamp_ns: now_ns, s0: at.s, transition: self.candidates[best].transition });
        self.plan.stats.exact_clearance = exact;
        self.plan.stats.required_clearance = required;
        self.plan.stats.replaced = replaced;
        self.plan.stats.solve_ns = (self.clock)().saturating_sub(started);
        &self.plan
    }

    /// Offset, slope and bend of the last step's line where the car is now, if that step is no older than
    /// the horizon and the car is within `stitch_tolerance` of it.
    fn stitched(&self, now_ns: u64, at: &Frenet) -> Option<(f64, f64, f64)> {
        let chosen = self.chosen.as_ref()?;
        let age_s = now_ns.checked_sub(chosen.stamp_ns)? as f64 * 1e-9;
        if age_s > self.config.horizon as f64 * self.config.dt {
            return None;
        }
        let (d, slope, bend) = chosen.transition.eval(self.track.signed_gap(chosen.s0, at.s));
        ((at.d - d).abs() < self.config.stitch_tolerance).then_some((d, slope, bend))
    }

    /// Path m's target offset: M evenly across [lo, hi]; when the line kept to lies inside, the interior
    /// offset nearest it is moved onto it (the extremes stay, so both sides keep a candidate).
    fn offset(&self, m: usize, lo: f64, hi: f64, line: f64) -> f64 {
        let paths = self.config.paths;
        let at = |m: usize| if paths == 1 { 0.5 * (lo + hi) } else { lo + (hi - lo) * m as f64 / (paths - 1) as f64 };
        let interior = 1..paths.saturating_sub(1);
        let nearest = interior.clone().min_by(|&a, &b| (at(a) - line).abs().total_cmp(&(at(b) - line).abs()));
        if Some(m) == nearest && lo < line && line < hi { line } else { at(m) }
    }

    /// The lateral range a car's centre may use from `s` over `preview` m: (right, left) offsets. It keeps
    /// `edge_margin` from the edges, and keeps off the inside of corners where the line's curvature,
    /// kappa / (1 - kappa d), would ask for more than 80 % of the steering lock.
    fn usable_width(&self, s: f64, preview: f64) -> (f64, f64) {
        let preview = if preview.is_finite() { preview.clamp(0.0, self.track.length()) } else { 0.0 };
        let steps = (preview / self.track.ds()).ceil() as usize;
        let tightest = 1.0 / (STEERING_SHARE * self.car.max_steer.tan() / self.car.wheelbase);
        let (mut lo, mut hi) = (f64::MIN, f64::MAX);
        for k in 0..=steps.max(1) {
            let p = self.track.sample(s + k as f64 * self.track.ds());
            lo = lo.max(-p.width_right + self.config.edge_margin);
            hi = hi.min(p.width_left - self.config.edge_margin);
            if p.curvature > 0.0 {
                hi = hi.min(1.0 / p.curvature - tightest);
            } else if p.curvature < 0.0 {
                lo = lo.max(tightest - 1.0 / -p.curvature);
            }
        }
        if lo <= hi { (lo, hi) } else { (0.5 * (lo + hi), 0.5 * (lo + hi)) }
    }

    /// The candidate's reference: speeds (accelerating or braking within the car's limits towards the
    /// level's target), arc positions, the transition's offsets, and the states and actions along them.
    #[allow(clippy::too_many_arguments)]
    fn build_reference(
        &mut self,
        forecast: &Forecast,
        k: usize,
        s0: f64,
        d0: f64,
        (slope0, bend0): (f64, f64),
        offset: f64,
        level: f64,
        gamma: f64,
        ego: &EgoState,
    ) {
        let cfg = &self.config;
        let car = &self.car;
        let dt = cfg.dt;
        let v_now = ego.speed.max(0.0);
        let length = cfg.min_transition.max(v_now * ((5.77 * (offset - d0).abs()) / cfg.lane_change_accel).sqrt());
        let transition = Transition::new(d0, slope0, bend0, offset, length);
        // Each step's target along a first run of the speeds, lowered where braking in time asks it.
        let (mut s, mut v) = (s0, v_now);
        let (caps, bends) = (&mut self.caps, &mut self.bends);
        for (h, (cap, bend)) in caps.iter_mut().zip(bends.iter_mut()).enumerate() {
            let (d, slope, curv) = transition.eval(s - s0);
            let target = forecast.target_speed(s, d, gamma);
            *cap = if level > 0.0 { level * target } else { 0.0 };
            let squeeze = (1.0 - self.track.sample(s).curvature * d).max(0.2);
            *bend = self.track.sample(s).curvature / squeeze + curv;
            if h < cfg.horizon {
                let up = (car.drive_accel_at(v).min(car.grip_long) - car.drag_decel_at(v)).max(0.0) * dt;
                v = cap.clamp((v - car.grip_long * dt).max(0.0), v + up);
                s += v * dt / squeeze.hypot(slope);
            }
        }
        brake_in_time(caps, bends, car, cfg.brake_share, dt);
        let c = &mut self.candidates[k];
        c.offset = offset;
        c.level = level;
        c.transition = transition;
        let (mut s, mut v) = (s0, v_now);
        let mut prev_heading = ego.pose.yaw;
        for (h, &cap) in caps.iter().enumerate() {
            let p = self.track.sample(s);
            let (d, slope, curv) = transition.eval(s - s0);
            let (x, y, track_heading) = self.track.to_world(s, d);
            // On a line at offset d, a metre of track arc is `stretch` metres of path.
            let squeeze = (1.0 - p.curvature * d).max(0.2);
            let stretch = squeeze.hypot(slope);
            let heading = prev_heading + wrap_angle(track_heading + (slope / squeeze).atan() - prev_heading);
            prev_heading = heading;
            c.reference[h] = State::new(x, y, heading);
            c.arc[h] = s;
            c.line_offset[h] = d;
            c.v_star[h] = if level > 0.0 { cap / level } else { forecast.target_speed(s, d, gamma) };
            if h == cfg.horizon {
                break;
            }
            // The targets are braking-feasible now: follow them down as fast as they fall.
            let up = (car.drive_accel_at(v).min(car.grip_long) - car.drag_decel_at(v)).max(0.0) * dt;
            v = cap.clamp((v - car.grip_long * dt).max(0.0), v + up);
            let path_curvature = p.curvature / squeeze + curv;
            c.reference_u[h] =
                Action::new(v, (car.wheelbase * path_curvature).atan().clamp(-car.max_steer, car.max_steer));
            s += v * dt / stretch;
        }
    }

    /// Finite-horizon LQR with an affine term about the candidate's reference (the RDA linearisation),
    /// costing the lateral, longitudinal and heading errors and the deviations from the reference actions.
    fn solve_lqr(&mut self, k: usize) {
        let cfg = &self.config;
        let c = &self.candidates[k];
        let r = crate::math::Matrix2::new(cfg.r_speed, 0.0, 0.0, cfg.r_steer);
        let q_at = |h: usize| {
            let (sin, cos) = c.reference[h][2].sin_cos();
            let (ql, qn) = (cfg.q_longitudinal, cfg.q_lateral);
            Matrix3::new(
                ql * cos * cos + qn * sin * sin,
                (ql - qn) * sin * cos,
                0.0,
                (ql - qn) * sin * cos,
                ql * sin * sin + qn * cos * cos,
                0.0,
                0.0,
                0.0,
                cfg.q_heading,
            )
        };
        let mut p = q_at(cfg.horizon);
        let mut p_lin = Vector3::zeros();
        for h in (0..cfg.horizon).rev() {
            let lin = linearize(&c.reference[h], &c.reference_u[h], self.car.wheelbase, cfg.dt);
            let residual = lin.predict(&c.reference[h], &c.reference_u[h]) - c.reference[h + 1];
            let pb = p * lin.b;
            let quu = r + lin.b.transpose() * pb;
            let qux = pb.transpose() * lin.a;
            let qu = lin.b.transpose() * (p * residual + p_lin);
            let inv = quu.try_inverse().unwrap_or_else(crate::math::Matrix2::zeros);
            let gain = -inv * qux;
            let feed = -inv * qu;
            self.gains[h] = (gain, feed);
            p_lin = lin.a.transpose() * (p * residual + p_lin) + qux.transpose() * feed;
            p = q_at(h) + lin.a.transpose() * p * lin.a + qux.transpose() * gain;
            p = 0.5 * (p + p.transpose());
        }
    }

    /// Closed-loop rollout through the nonlinear model, each action clamped to the bounds of eq. 2 (and to
    /// what the engine gives at that speed); the candidate's cost is its distance from s* at v* + gamma.
    fn roll_out(&mut self, k: usize, start: &State, prev: &Action, line: f64) {
        let cfg = &self.config;
        let car = &self.car;
        let c = &mut self.candidates[k];
        c.states[0] = *start;
        let mut last = *prev;
        let mut cost = 0.0;
        for h in 0..cfg.horizon {
            let mut err = c.states[h] - c.reference[h];
            err[2] = wrap_angle(err[2]);
            let (gain, feed) = &self.gains[h];
            let wanted = c.reference_u[h] + gain * err + feed;
            let mut u = self.bounds.clamp(&last, &wanted);
            let engine = (car.drive_accel_at(last[0]) - car.drag_decel_at(last[0])).max(0.0) * cfg.dt;
            u[0] = u[0].min(last[0] + engine);
            if !u[0].is_finite() || !u[1].is_finite() {
                u = last;
            }
            c.actions[h] = u;
            c.states[h + 1] = ackermann_step(&c.states[h], &u, car.wheelbase, cfg.dt);
            last = u;
            let dv = u[0] - c.v_star[h];
            let e = c.states[h + 1] - c.reference[h + 1];
            cost += cfg.w_offset * (c.line_offset[h + 1] - line).powi(2) + e[0] * e[0] + e[1] * e[1] + dv * dv;
        }
        c.cost = cost;
    }

    /// Feasibility against the obstacles' predicted centres, from the current step, pruned at the first
    /// violation. Separations are measured in track coordinates (arc and offset), which stay meaningful in
    /// a hairpin where a rotation into the path's heading does not; the clearance is the smallest distance
    /// between centres there.
    fn check(&mut self, forecast: &Forecast, k: usize) {
        let (a, b) = (self.config.d_safe, self.config.d_safe_lateral);
        let brake = 2.0 * BRAKING_SHARE * self.car.grip_long;
        let c = &mut self.candidates[k];
        let mut clearance = f64::INFINITY;
        let mut feasible = true;
        'steps: for h in 0..=self.config.horizon {
            let (sin, cos) = c.reference[h][2].sin_cos();
            let (ex, ey) = (c.states[h][0] - c.reference[h][0], c.states[h][1] - c.reference[h][1]);
            let (ego_s, ego_d) = (c.arc[h] + cos * ex + sin * ey, c.line_offset[h] - sin * ex + cos * ey);
            let v = c.actions[h.min(self.config.horizon - 1)][0];
            for i in (0..forecast.obstacle_count()).filter(|&i| forecast.ahead(i)) {
                let (o_s, o_d, o_v) = forecast.obstacle_on_track(i, h);
                let along = o_s - ego_s;
                let across = (o_d - ego_d).abs();
                clearance = clearance.min(along.hypot(across));
                let closing = (v - o_v).max(0.0);
                let reach = if along > 0.0 && self.config.abortable_passes { a + closing * closing / brake } else { a };
                if !(along.abs() >= reach || across >= b) {
                    feasible = false;
                    break 'steps;
                }
            }
        }
        c.clearance = clearance;
        c.feasible = feasible;
    }

    /// The braking candidate with the largest exact clearance (ties: the larger FD clearance), and that
    /// clearance.
    fn safest_braking(&self, forecast: &Forecast) -> (usize, f64) {
        (0..self.candidates.len())
            .filter(|&k| self.candidates[k].level == 0.0)
            .map(|k| (k, forecast.clearance_of(&self.candidates[k].states)))
            .max_by(|a, b| {
                a.1.total_cmp(&b.1).then(self.candidates[a.0].clearance.total_cmp(&self.candidates[b.0].clearance))
            })
            .unwrap_or((0, 0.0))
    }

    /// gamma of the speed command (M2): +v0, 0 or -v0.
    pub(crate) fn speed_shift(&self, command: SpeedCommand) -> f64 {
        match command {
            SpeedCommand::Acc => self.config.v0,
            SpeedCommand::Keep => 0.0,
            SpeedCommand::Dec => -self.config.v0,
        }
    }

    /// The plan of the last step.
    pub(crate) fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The last plan was not published (the other mode's was): the next step starts at the car.
    pub(crate) fn forget_line(&mut self) {
        self.chosen = None;
    }

    /// Marks the last plan as published in place of the other mode's.
    pub(crate) fn mark_replacing(&mut self) {
        self.plan.stats.replaced = true;
    }

    /// Writes the chosen candidate into the plan: the command from its first action, its trajectory.
    fn emit(&mut self, now_ns: u64, ego: &EgoState, best: usize, feasible_count: usize, obstacles: usize) {
        let c = &self.candidates[best];
        self.plan.write(Mode::Fd, now_ns, &self.car, ego, self.config.dt, &c.states, &c.actions);
        let stats = &mut self.plan.stats;
        stats.feasible = feasible_count > 0;
        stats.candidates = self.candidates.len();
        stats.feasible_candidates = feasible_count;
        stats.min_clearance = c.clearance;
        stats.obstacles = obstacles;
        stats.target_offset = c.offset;
        stats.speed_level = c.level;
    }
}

impl Candidates for FdPlanner {
    fn count(&self) -> usize {
        self.candidates.len()
    }

    fn candidate(&self, k: usize) -> Option<(&[State], &[Action])> {
        self.candidates.get(k).map(|c| (&c.states[..], &c.actions[..]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::frozen_ns;
    use crate::reference::{SpeedEnvelope, speed_envelope, speed_envelope_scaled};
    use crate::testutil::{car_at, ego_at};
    use lap_proto::Obstacle;

    /// FD with the forecast the planner would hand it.
    struct Fd {
        fd: FdPlanner,
        forecast: Forecast,
    }

    impl Fd {
        fn new(track: &Arc<Track>, speed: Arc<SpeedEnvelope>, config: FdConfig) -> Self {
            let car = VehicleParams::metagrandprix();
            let forecast = Forecast::new(track.clone(), speed, &car, config.forecast());
            Self { fd: FdPlanner::new(track.clone(), car, config, frozen_ns).expect("valid settings"), forecast }
        }

        fn step(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], command: SpeedCommand) -> &Plan {
            self.forecast.update(ego, obstacles);
            self.fd.step(now_ns, ego, &self.forecast, command)
        }
    }

    fn planner() -> (Fd, Arc<Track>) {
        let track = Arc::new(Track::builtin());
        let speed = Arc::new(speed_envelope(&track, &VehicleParams::metagrandprix()));
        (Fd::new(&track, speed, FdConfig::default()), track)
    }

    #[test]
    fn a_speed_ceiling_and_a_line_of_the_callers_are_kept() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 20.0);
        fd.forecast.set_speed_ceiling(12.0);
        fd.forecast.set_line_offset(2.0);
        let plan = fd.step(0, &ego, &[], SpeedCommand::Acc);
        assert!(plan.stats.feasible, "{:?}", plan.stats);
        assert_eq!(plan.stats.target_offset, 2.0, "the line asked for");
        let last = plan.trajectory.points.last().expect("a trajectory");
        assert!((last.v - 12.0).abs() < 0.05, "down to the ceiling: {last:?}");
        // Lifted, the free road's line and speed again.
        fd.forecast.set_speed_ceiling(f64::INFINITY);
        fd.forecast.set_line_offset(0.0);
        let plan = fd.step(100_000_000, &ego, &[], SpeedCommand::Keep);
        assert_eq!(plan.stats.target_offset, 0.0);
        assert!(plan.trajectory.points.last().expect("a trajectory").v > 20.0);
    }

    #[test]
    fn on_a_free_road_it_keeps_the_line_at_the_reference_speed() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        let plan = fd.step(0, &ego, &[], SpeedCommand::Keep);
        assert!(plan.stats.feasible);
        assert_eq!(plan.stats.feasible_candidates, plan.stats.candidates);
        assert_eq!((plan.stats.target_offset, plan.stats.speed_level), (0.0, 1.0));
        assert_eq!(plan.trajectory.points.len(), 21);
        assert!(plan.control.throttle > 0.0 && plan.control.brake == 0.0);
    }

    #[test]
    fn a_slow_car_ahead_is_passed_beside_and_a_near_one_waited_for() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        let plan = fd.step(0, &ego, &[car_at(&track, 1, 170.0, 0.0, 15.0)], SpeedCommand::Keep);
        assert!(plan.stats.feasible);
        assert!(plan.stats.target_offset.abs() >= FdConfig::default().d_safe_lateral, "{:?}", plan.stats);
        assert_eq!(plan.stats.speed_level, 1.0);
        // Too near to get beside in time at this speed: it slows down behind instead.
        let plan = fd.step(0, &ego, &[car_at(&track, 1, 125.0, 0.0, 15.0)], SpeedCommand::Keep);
        assert!(plan.stats.feasible && plan.stats.speed_level < 1.0, "{:?}", plan.stats);
    }

    #[test]
    fn a_blocked_road_is_reported_infeasible_and_brakes() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        let wall: Vec<Obstacle> = (0..5).map(|k| car_at(&track, k, 110.0, -5.0 + 2.5 * k as f64, 0.0)).collect();
        let plan = fd.step(0, &ego, &wall, SpeedCommand::Keep);
        assert!(!plan.stats.feasible);
        assert_eq!(plan.stats.feasible_candidates, 0);
        assert_eq!(plan.stats.speed_level, 0.0);
        assert!(plan.control.brake > 0.5 && plan.control.throttle == 0.0, "{:?}", plan.control);
    }

    #[test]
    fn the_speed_command_shifts_the_reference_within_the_friction_envelope() {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        // As the planners run: v* with 92 % of the grip, `acc`'s ceiling at 96 %.
        let planned = Arc::new(speed_envelope_scaled(&track, &car, 0.92));
        let limit = speed_envelope_scaled(&track, &car, FdConfig::default().acc_grip_share);
        let mut fd = Fd::new(&track, planned.clone(), FdConfig::default());
        // In the long sweeper, at v*: there the shift is reachable both ways.
        let s = 2040.0;
        let ego = ego_at(&track, s, 0.0, planned.speed_at(s));
        let plan_speeds = |fd: &mut Fd, cmd| -> Vec<f64> {
            fd.step(0, &ego, &[], cmd).trajectory.points.iter().map(|p| p.v).collect()
        };
        let (acc, keep, dec) = (
            plan_speeds(&mut fd, SpeedCommand::Acc),
            plan_speeds(&mut fd, SpeedCommand::Keep),
            plan_speeds(&mut fd, SpeedCommand::Dec),
        );
        assert!(acc[20] > keep[20] && keep[20] > dec[20], "{} {} {}", acc[20], keep[20], dec[20]);
        // v* + v0 would be beyond the ceiling here: `acc` stops at it.
        assert!(planned.speed_at(s) + FdConfig::default().v0 > limit.speed_at(s));
        assert!(acc.iter().all(|&v| v <= limit.speed_at(s) + 0.05), "{acc:?} vs {}", limit.speed_at(s));
    }

    #[test]
    fn a_plan_the_safety_check_refuses_is_replaced_by_a_safe_one() {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        // A point model far too small for the cars: it would drive into the one ahead.
        let careless = FdConfig { d_safe: 1.0, d_safe_lateral: 0.5, ..FdConfig::default() };
        let mut fd = Fd::new(&track, speed, careless);
        // Closing at 10 m/s with 15 m between the bumpers: avoidable, but not by squeezing past.
        let ego = ego_at(&track, 100.0, 0.0, 25.0);
        let ahead = [car_at(&track, 1, 120.0, 0.0, 15.0)];
        let plan = fd.step(0, &ego, &ahead, SpeedCommand::Keep);
        // Its own choice squeezed past; the check refused it and a slower candidate that keeps the
        // footprints apart went out instead.
        assert!(plan.stats.replaced, "{:?}", plan.stats);
        assert!(plan.stats.exact_clearance >= FdConfig::default().min_distance, "{:?}", plan.stats);
        assert!(plan.stats.speed_level < 1.0 && plan.control.throttle == 0.0, "{:?} {:?}", plan.stats, plan.control);
        // With FD's own settings the same scene needs no replacement, and the plan keeps its distance.
        let (mut fd, _) = planner();
        let plan = fd.step(0, &ego, &ahead, SpeedCommand::Keep);
        assert!(
            !plan.stats.replaced && plan.stats.exact_clearance >= FdConfig::default().min_distance,
            "{:?}",
            plan.stats
        );
    }

    #[test]
    fn the_safety_check_sees_cars_coming_up_from_behind() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        // A slow car ahead invites a pass; two fast cars just behind in the side lanes make it unsafe.
        let scene = [
            car_at(&track, 1, 170.0, 0.0, 15.0),
            car_at(&track, 2, 94.0, -3.0, 38.0),
            car_at(&track, 3, 94.0, 3.0, 38.0),
        ];
        let plan = fd.step(0, &ego, &scene, SpeedCommand::Keep);
        assert_eq!(plan.stats.obstacles, 3);
        assert!(plan.stats.exact_clearance >= FdConfig::default().min_distance, "{:?}", plan.stats);
        assert!(plan.stats.target_offset.abs() < 2.0, "{:?}", plan.stats);
    }

    #[test]
    fn a_car_stopped_too_close_beside_us_does_not_hold_us_for_ever() {
        let (mut fd, track) = planner();
        // Stopped side by side, 0.25 m between the footprints (a car cut in), its nose level with our
        // middle: no plan keeps `min_distance`, so every one fails the check as such.
        let ego = ego_at(&track, 100.0, 2.5, 0.0);
        let beside = [car_at(&track, 1, 97.7, 2.5 - 0.25 - 1.85, 0.0)];
        let plan = fd.step(0, &ego, &beside, SpeedCommand::Keep).clone();
        let min_distance = FdConfig::default().min_distance;
        let required = fd.forecast.required_clearance();
        assert!((required - (0.25 - crate::forecast::ESCAPE_SLACK)).abs() < 1e-6, "{required}");
        assert_eq!(plan.stats.required_clearance, required);
        // A plan that comes no closer than now drives away (it passes the check: the stats say so); braking
        // would leave both cars waiting.
        let exact = plan.stats.exact_clearance;
        assert!(exact >= plan.stats.required_clearance && exact < min_distance, "{:?}", plan.stats);
        assert!(!plan.stats.replaced && plan.stats.speed_level > 0.0, "{:?}", plan.stats);
        assert!(plan.control.throttle > 0.0, "{:?}", plan.control);
        // Once clear, the full distance is required again.
        let ahead = ego_at(&track, 108.0, 2.5, 5.0);
        let clear = fd.step(1_000_000_000, &ahead, &beside, SpeedCommand::Keep);
        assert_eq!(clear.stats.required_clearance, min_distance);
    }

    #[test]
    fn cars_behind_do_not_hold_it_up() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 0.0);
        let plan = fd.step(0, &ego, &[car_at(&track, 1, 95.0, 0.5, 0.0)], SpeedCommand::Keep);
        assert!(plan.stats.feasible && plan.control.throttle > 0.0);
    }

    #[test]
    fn settings_that_cannot_work_are_refused() {
        let ok = FdConfig::default();
        assert_eq!(ok.validate(), Ok(()));
        let bad = [
            FdConfig { speed_levels: vec![], ..ok.clone() },
            FdConfig { speed_levels: vec![1.0, 0.85, 0.7], ..ok.clone() },
            FdConfig { dt: -0.1, ..ok.clone() },
            FdConfig { dt: f64::NAN, ..ok.clone() },
            FdConfig { lane_change_accel: 0.0, ..ok.clone() },
            FdConfig { horizon: 0, ..ok.clone() },
            FdConfig { paths: 0, ..ok.clone() },
            FdConfig { w_offset: -1.0, ..ok.clone() },
        ];
        for config in bad {
            assert!(config.validate().is_err(), "{config:?}");
        }
    }

    #[test]
    fn the_line_itself_is_a_candidate_on_an_asymmetric_road() {
        let (fd, _) = planner();
        let offsets: Vec<f64> = (0..9).map(|m| fd.fd.offset(m, -3.0, 5.0, 0.0)).collect();
        assert!(offsets.contains(&0.0), "{offsets:?}");
        assert_eq!((offsets[0], offsets[8]), (-3.0, 5.0));
    }

    #[test]
    fn a_car_that_drifts_off_its_line_is_steered_back_at_once() {
        let (_, track) = planner();
        // The first wheel angle 10 ms after a plan on the line, with the car `drift` m left of it by then.
        let first_steer = |stitch_tolerance: f64, drift: f64| {
            let car = VehicleParams::metagrandprix();
            let speed = Arc::new(speed_envelope(&track, &car));
            let config = FdConfig { stitch_tolerance, ..FdConfig::default() };
            let mut fd = Fd::new(&track, speed, config);
            fd.step(0, &ego_at(&track, 100.0, 0.0, 30.0), &[], SpeedCommand::Keep);
            let drifted = ego_at(&track, 100.3, drift, 30.0);
            fd.step(10_000_000, &drifted, &[], SpeedCommand::Keep).ackermann_at(&drifted).steering_angle
        };
        // On the last step's line the drift is an error the feedback corrects in the first action; from the
        // car, the plan starts where it is and puts most of the correction off (measured: 0.011 against
        // 0.004 rad).
        let stitched = first_steer(1.0, 0.1) - first_steer(1.0, 0.0);
        let from_the_car = first_steer(0.0, 0.1) - first_steer(0.0, 0.0);
        assert!(from_the_car < 0.0 && stitched < 2.5 * from_the_car, "{stitched} {from_the_car}");
    }

    #[test]
    fn transition_meets_its_boundary_conditions() {
        let t = Transition::new(1.0, 0.1, 0.02, -2.0, 40.0);
        let (d, slope, bend) = t.eval(0.0);
        assert!((d - 1.0).abs() < 1e-12 && (slope - 0.1).abs() < 1e-12 && (bend - 0.02).abs() < 1e-12);
        let (d, slope, curv) = t.eval(40.0 - 1e-9);
        assert!((d + 2.0).abs() < 1e-6 && slope.abs() < 1e-6 && curv.abs() < 1e-6);
        assert_eq!(t.eval(100.0), (-2.0, 0.0, 0.0));
    }
}
