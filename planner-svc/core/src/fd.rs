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
//! of the closing speed, and `d_safe_lateral` across), with each obstacle predicted along the track at its
//! lane and its share of v* (constant speed on a straight, braking where the reference brakes); each
//! candidate is pruned at its first violating step. It picks the feasible one closest to s* (the
//! reference line at v* + gamma). With none feasible the plan says so, and brakes along the candidate that
//! kept the most clearance.
//!
//! Its choice must also pass the safety check (`crate::safety`: exact footprint distances to every car in
//! range along the horizon): a candidate that fails is refused and the next cheapest feasible one is tried;
//! if none passes, the braking candidate that keeps the footprints farthest apart is published, and the
//! stats say so (`replaced`, `exact_clearance`). A car that is already closer than the check's distance
//! (it cut in) is inside the keep-out box now, so the boxes rule out every candidate; then the exact check
//! alone judges, and it asks only that a plan come no closer ([`ESCAPE_SLACK`]). Braking there left two
//! cars side by side waiting for each other, for ever (traced in an overtake at the hairpin).
//!
//! FD sees obstacles as points: no shapes, no orientations. That is what makes it fast, and what makes
//! it fail in dense traffic, where the shape-aware mode takes over. The box is the least a point model
//! needs: one distance for all directions would either hit a car from behind or never pass one on a
//! street circuit's width. The braking distance keeps a pass abortable: FD may close in fast only where
//! it is already beside the car, so a pass that stops being feasible can still end behind it.
//!
//! Architecture invariant: `step` allocates nothing; every buffer is sized in `new`.

use std::sync::Arc;

use lap_proto::{EgoState, Mode, Obstacle, SpeedCommand};

use crate::clock::MonotonicNs;
use crate::math::{Matrix3, Vector2, Vector3, wrap_angle};
use crate::planner::{ConfigError, Plan};
use crate::reference::{SpeedEnvelope, speed_envelope_scaled};
use crate::safety::{BoxShape, box_distance};
use crate::track::{Frenet, Track};
use crate::vehicle::{Action, ActionBounds, State, VehicleParams, ackermann_step, linearize};

/// Share of the braking grip the keep-out box counts on when it lengthens by the braking distance.
pub(crate) const BRAKING_SHARE: f64 = 0.7;

/// Share of the steering lock a candidate's line may ask for in a corner.
const STEERING_SHARE: f64 = 0.8;

/// Largest number of obstacles FD considers (the nearest ones); the rest are beyond its range anyway.
pub const MAX_FD_OBSTACLES: usize = 32;
/// Closer to a car than `min_distance` already, a plan may still come this much closer, m: one driving
/// on alongside keeps the distance only to rounding.
pub const ESCAPE_SLACK: f64 = 0.01;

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
            return Err(ConfigError::SpeedLevels);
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

/// One obstacle, placed on the track for prediction: it keeps its share of v*, so it brakes for the
/// corners ahead as the reference does (on a straight that is constant speed), and goes on moving
/// sideways as it does now, the motion fading over [`LATERAL_FADE_S`] and never off the road.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tracked {
    s: f64,
    d: f64,
    share: f64,
    /// Its speed across the track now, m/s (left positive).
    lateral_speed: f64,
    /// Its heading relative to the track's, kept over the horizon.
    rel_yaw: f64,
    shape: BoxShape,
    /// Not behind us: the search avoids it. Cars behind yield to the car ahead, but the safety check
    /// still sees them.
    ahead: bool,
}

/// A car's sideways motion is predicted to fade with this time constant, s: a lane change or a drift to
/// the inside of a corner goes on for a second or two, then the car holds its new line.
pub const LATERAL_FADE_S: f64 = 1.0;

/// One tracked obstacle at one horizon step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Predicted {
    s: f64,
    d: f64,
    v: f64,
    pose: (f64, f64, f64),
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

/// The speed to aim for at `s` on a line `d` m off the track's under the shift `gamma`: v* + gamma, no
/// faster than the car's friction `limit` there, or v* where that is lower (`acc` in a corner taken at
/// v* must not ask for more than the tyres give, see [`FdConfig::acc_grip_share`]); on the inside of a
/// corner, where the line's radius is the track's times (1 - kappa d), as much slower as the same
/// lateral grip asks.
fn target_speed(track: &Track, speed: &SpeedEnvelope, limit: &SpeedEnvelope, s: f64, d: f64, gamma: f64) -> f64 {
    let v = speed.speed_at(s);
    let inside = (1.0 - track.sample(s).curvature * d).clamp(0.25, 1.0);
    (v + gamma).clamp(0.0, limit.speed_at(s).max(v)) * inside.sqrt()
}

/// Lowers `speeds` (one per planning step of `dt` s, on `car`, on a line of `curvature` 1/m at each step)
/// where a later one could not be reached braking at `brake_share` of the grip the cornering leaves,
/// with the drag: a reference must leave the tracking its margin.
pub(crate) fn brake_in_time(speeds: &mut [f64], curvature: &[f64], car: &VehicleParams, brake_share: f64, dt: f64) {
    let share = brake_share.clamp(0.01, 1.0);
    for h in (0..speeds.len().saturating_sub(1)).rev() {
        let next = speeds[h + 1];
        // The grip left to a car of `share` of this one's grip.
        let lateral = next * next * curvature.get(h + 1).copied().unwrap_or(0.0);
        let grip = share * car.long_grip_left(lateral / share);
        speeds[h] = speeds[h].min(next + (grip + car.drag_decel_at(next)) * dt);
    }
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
    speed: Arc<SpeedEnvelope>,
    /// The car's friction-limited envelope at `acc_grip_share`: the ceiling of v* + gamma.
    limit: SpeedEnvelope,
    car: VehicleParams,
    config: FdConfig,
    clock: MonotonicNs,
    bounds: ActionBounds,
    hint: Option<usize>,
    candidates: Vec<Candidate>,
    /// The feasible candidates, cheapest first (sized for all of them).
    order: Vec<usize>,
    gains: Vec<(crate::math::Matrix2x3<f64>, Vector2<f64>)>,
    tracked: Vec<Tracked>,
    /// Each tracked obstacle at each step, step-major: `[h * tracked.len() + i]`.
    predicted: Vec<Predicted>,
    ego_shape: BoxShape,
    plan: Plan,
    chosen: Option<Chosen>,
    /// The exact clearance this step's plans must keep, m (see [`FdPlanner::required_clearance`]).
    required: f64,
    /// Scratch: one candidate's target speed and its line's curvature per step.
    caps: Vec<f64>,
    bends: Vec<f64>,
    /// The caller's bound on every target speed, m/s (see [`FdPlanner::set_speed_ceiling`]).
    ceiling: f64,
    /// The line to keep to, m off the track's (see [`FdPlanner::set_line_offset`]).
    line: f64,
}

impl FdPlanner {
    /// A planner for `car` on `track` tracking `speed`; the settings are checked first.
    pub fn new(
        track: Arc<Track>,
        speed: Arc<SpeedEnvelope>,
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
            required: config.min_distance,
            caps: vec![0.0; h + 1],
            bends: vec![0.0; h + 1],
            bounds: ActionBounds::for_vehicle(&car, config.dt),
            candidates: vec![candidate; config.candidates()],
            order: Vec::with_capacity(config.candidates()),
            gains: vec![(crate::math::Matrix2x3::zeros(), Vector2::zeros()); h],
            tracked: Vec::with_capacity(MAX_FD_OBSTACLES),
            predicted: vec![Predicted::default(); MAX_FD_OBSTACLES * (h + 1)],
            ego_shape: BoxShape { half_length: 0.5 * car.length, half_width: 0.5 * car.width },
            plan: Plan::with_capacity(h + 1),
            limit: speed_envelope_scaled(&track, &car, config.acc_grip_share),
            track,
            speed,
            car,
            config,
            clock,
            hint: None,
            chosen: None,
            ceiling: f64::INFINITY,
            line: 0.0,
        })
    }

    pub fn config(&self) -> &FdConfig {
        &self.config
    }

    /// One FD step; see the module doc.
    pub fn step(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], speed_cmd: SpeedCommand) -> &Plan {
        let gamma = self.speed_shift(speed_cmd);
        self.plan_step(now_ns, ego, obstacles, gamma, false)
    }

    /// A step that brakes to a stop (speed level 0, within the grip) in the lane the car is in: of the
    /// braking candidates, the one whose target offset is nearest the car's that passes the checks, else
    /// the safest braking one.
    pub fn stop_in_lane(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle]) -> &Plan {
        self.plan_step(now_ns, ego, obstacles, 0.0, true)
    }

    fn plan_step(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], gamma: f64, stop: bool) -> &Plan {
        let started = (self.clock)();
        let at = self.track.project(ego.pose.x, ego.pose.y, self.hint);
        self.hint = Some(at.index);
        self.track_obstacles(ego, &at, obstacles);
        self.predict();
        let start = State::new(ego.pose.x, ego.pose.y, ego.pose.yaw);
        self.required = self.required_now(&start);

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
            let offset = self.offset(m, lo, hi);
            self.build_reference(k, at.s, d0, (slope0, bend0), offset, level, gamma, ego);
            self.solve_lqr(k);
            self.roll_out(k, &start, &prev);
            self.check(k);
            feasible_count += usize::from(self.candidates[k].feasible);
        }

        // The cheapest candidate that keeps FD's keep-out boxes and passes the exact safety check; else the
        // braking candidate that keeps the footprints farthest apart. `replaced` says the check changed
        // FD's own choice. A car already closer than `min_distance` is inside its keep-out box now, which
        // rules out every candidate: the exact check alone judges them then.
        let escaping = self.required < self.config.min_distance;
        self.order.clear();
        let candidates = &self.candidates;
        let allowed = |k: usize| !stop || candidates[k].level == 0.0;
        self.order.extend((0..candidates.len()).filter(|&k| allowed(k) && (escaping || candidates[k].feasible)));
        let key = |k: usize| if stop { (candidates[k].offset - d0).abs() } else { candidates[k].cost };
        self.order.sort_unstable_by(|&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
        let safe = self.order.iter().map(|&k| (k, self.exact_clearance(k))).find(|&(_, e)| e >= self.required);
        let (best, exact) = safe.unwrap_or_else(|| self.safest_braking());
        let replaced = self.order.first().is_some_and(|&k| k != best);
        self.emit(now_ns, ego, best, feasible_count);
        self.chosen = Some(Chosen { stamp_ns: now_ns, s0: at.s, transition: self.candidates[best].transition });
        self.plan.stats.exact_clearance = exact;
        self.plan.stats.required_clearance = self.required;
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

    /// The obstacles within range, placed on the track (the nearest ones if there are more than
    /// [`MAX_FD_OBSTACLES`]).
    fn track_obstacles(&mut self, ego: &EgoState, at: &Frenet, obstacles: &[Obstacle]) {
        self.tracked.clear();
        let ego_s = at.s;
        let pose = (ego.pose.x, ego.pose.y, ego.pose.yaw);
        for o in obstacles {
            let dist = (o.pose.x - ego.pose.x).hypot(o.pose.y - ego.pose.y);
            if dist.is_nan() || dist > self.config.range {
                continue;
            }
            let (f, speed) = self.track.place(at, pose, (o.pose.x, o.pose.y), (o.velocity.x, o.velocity.y));
            if !f.d.is_finite() {
                continue;
            }
            let gap = self.track.signed_gap(ego_s, f.s);
            // One beside us (centre less than half the box back) is still ours to avoid.
            let ahead = gap >= -0.5 * self.config.d_safe;
            let share = speed.max(0.0) / self.speed.speed_at(f.s).max(1.0);
            let heading = self.track.sample(f.s).heading;
            let rel_yaw = wrap_angle(o.pose.yaw - heading);
            let lateral_speed = o.velocity.y * heading.cos() - o.velocity.x * heading.sin();
            let lateral_speed = if lateral_speed.is_finite() { lateral_speed } else { 0.0 };
            let shape = BoxShape::of(&o.footprint);
            let entry = Tracked { s: ego_s + gap, d: f.d, share, lateral_speed, rel_yaw, shape, ahead };
            if self.tracked.len() < MAX_FD_OBSTACLES {
                self.tracked.push(entry);
            } else if let Some(far) = self
                .tracked
                .iter_mut()
                .max_by(|a, b| (a.s - ego_s).abs().total_cmp(&(b.s - ego_s).abs()))
                .filter(|far| (far.s - ego_s).abs() > (entry.s - ego_s).abs())
            {
                *far = entry;
            }
        }
    }

    /// Each tracked obstacle over the horizon: at its share of v* along the track, and across it moving
    /// sideways as now, fading (see [`Tracked`]), its body kept on the road.
    fn predict(&mut self) {
        let n = self.tracked.len();
        let dt = self.config.dt;
        for (i, o) in self.tracked.iter().enumerate() {
            let mut s = o.s;
            for h in 0..=self.config.horizon {
                let t = h as f64 * dt;
                let fade = (-t / LATERAL_FADE_S).exp();
                let p = self.track.sample(s);
                let drift = o.d + o.lateral_speed * LATERAL_FADE_S * (1.0 - fade);
                let (lo, hi) = (o.shape.half_width - p.width_right, p.width_left - o.shape.half_width);
                // Where it is already beyond that, it stays where it is.
                let d = if lo <= hi { drift.clamp(lo.min(o.d), hi.max(o.d)) } else { o.d };
                let v = o.share * self.speed.speed_at(s);
                let (x, y, heading) = self.track.to_world(s, d);
                self.predicted[h * n + i] = Predicted { s, d, v, pose: (x, y, heading + o.rel_yaw) };
                s += v * dt;
            }
        }
    }

    /// Path m's target offset: M evenly across [lo, hi]; when the line kept to lies inside, the interior
    /// offset nearest it is moved onto it (the extremes stay, so both sides keep a candidate).
    fn offset(&self, m: usize, lo: f64, hi: f64) -> f64 {
        let paths = self.config.paths;
        let at = |m: usize| if paths == 1 { 0.5 * (lo + hi) } else { lo + (hi - lo) * m as f64 / (paths - 1) as f64 };
        let interior = 1..paths.saturating_sub(1);
        let line = self.line;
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
            let target = target_speed(&self.track, &self.speed, &self.limit, s, d, gamma).min(self.ceiling);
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
            c.v_star[h] = if level > 0.0 {
                cap / level
            } else {
                target_speed(&self.track, &self.speed, &self.limit, s, d, gamma).min(self.ceiling)
            };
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
    fn roll_out(&mut self, k: usize, start: &State, prev: &Action) {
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
            cost += cfg.w_offset * (c.line_offset[h + 1] - self.line).powi(2) + e[0] * e[0] + e[1] * e[1] + dv * dv;
        }
        c.cost = cost;
    }

    /// Feasibility against the obstacles' predicted centres, from the current step, pruned at the first
    /// violation. Separations are measured in track coordinates (arc and offset), which stay meaningful in
    /// a hairpin where a rotation into the path's heading does not; the clearance is the smallest distance
    /// between centres there.
    fn check(&mut self, k: usize) {
        let (a, b) = (self.config.d_safe, self.config.d_safe_lateral);
        let brake = 2.0 * BRAKING_SHARE * self.car.grip_long;
        let c = &mut self.candidates[k];
        let mut clearance = f64::INFINITY;
        let mut feasible = true;
        let n = self.tracked.len();
        'steps: for h in 0..=self.config.horizon {
            let (sin, cos) = c.reference[h][2].sin_cos();
            let (ex, ey) = (c.states[h][0] - c.reference[h][0], c.states[h][1] - c.reference[h][1]);
            let (ego_s, ego_d) = (c.arc[h] + cos * ex + sin * ey, c.line_offset[h] - sin * ex + cos * ey);
            let v = c.actions[h.min(self.config.horizon - 1)][0];
            for (_, p) in self.tracked.iter().zip(&self.predicted[h * n..(h + 1) * n]).filter(|(o, _)| o.ahead) {
                let (o_s, o_v) = (p.s, p.v);
                let along = o_s - ego_s;
                let across = (p.d - ego_d).abs();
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
    fn safest_braking(&self) -> (usize, f64) {
        (0..self.candidates.len())
            .filter(|&k| self.candidates[k].level == 0.0)
            .map(|k| (k, self.exact_clearance(k)))
            .max_by(|a, b| {
                a.1.total_cmp(&b.1).then(self.candidates[a.0].clearance.total_cmp(&self.candidates[b.0].clearance))
            })
            .unwrap_or((0, 0.0))
    }

    /// The exact clearance a plan from `start` must keep: `min_distance`, or, when another car is already
    /// closer than that (it cut in), the clearance now less [`ESCAPE_SLACK`]. A plan may then never
    /// bring the footprints closer than they are, and one that draws away is published instead of
    /// braking beside the car, which may be waiting for us to go.
    fn required_now(&self, start: &State) -> f64 {
        let now = self.clearance_at(0, start);
        if now > 0.0 && now < self.config.min_distance { now - ESCAPE_SLACK } else { self.config.min_distance }
    }

    /// The exact clearance the last step's plans had to keep, m: the safety check of both modes.
    pub(crate) fn required_clearance(&self) -> f64 {
        self.required
    }

    /// The smallest exact distance between the ego's footprint along candidate k and every obstacle's in
    /// range at the same step, m.
    fn exact_clearance(&self, k: usize) -> f64 {
        self.clearance_of(&self.candidates[k].states)
    }

    /// The smallest exact distance between the ego's footprint along `states` and every tracked
    /// obstacle's at the same step, m (see [`crate::safety`]), from the first planned step on: where the
    /// car is now no plan can change.
    pub(crate) fn clearance_of(&self, states: &[State]) -> f64 {
        let steps = states.iter().enumerate().take(self.config.horizon + 1).skip(1);
        steps.map(|(h, s)| self.clearance_at(h, s)).fold(f64::INFINITY, f64::min)
    }

    /// The smallest exact distance between the ego's footprint at `s` and every tracked obstacle's at
    /// step h, m.
    fn clearance_at(&self, h: usize, s: &State) -> f64 {
        let n = self.tracked.len();
        (self.tracked.iter().zip(&self.predicted[h * n..(h + 1) * n]))
            .map(|(o, p)| box_distance(&self.ego_shape, (s[0], s[1], s[2]), &o.shape, p.pose))
            .fold(f64::INFINITY, f64::min)
    }

    /// The obstacles this step tracked (in range, nearest first is not guaranteed).
    pub(crate) fn obstacle_count(&self) -> usize {
        self.tracked.len()
    }

    /// Tracked obstacle i's box and its predicted pose at step h.
    pub(crate) fn obstacle_at(&self, i: usize, h: usize) -> (BoxShape, (f64, f64, f64)) {
        (self.tracked[i].shape, self.predicted[h * self.tracked.len() + i].pose)
    }

    /// Tracked obstacle i as predicted at step h in track coordinates: arc length (unwrapped from the
    /// ego's), offset and speed.
    pub(crate) fn obstacle_on_track(&self, i: usize, h: usize) -> (f64, f64, f64) {
        let p = self.predicted[h * self.tracked.len() + i];
        (p.s, p.d, p.v)
    }

    /// The candidates of this step: states (H + 1) and actions (H).
    pub(crate) fn candidate_paths(&self) -> impl Iterator<Item = (&[State], &[Action])> {
        self.candidates.iter().map(|c| (&c.states[..], &c.actions[..]))
    }

    /// The speed the planners aim for at `s` on a line `d` m off the track's under the shift `gamma` (see
    /// [`target_speed`]).
    pub(crate) fn target_speed(&self, s: f64, d: f64, gamma: f64) -> f64 {
        target_speed(&self.track, &self.speed, &self.limit, s, d, gamma).min(self.ceiling)
    }

    /// Keeps to the line `offset` m off the track's (left positive) instead of the track's own, from the
    /// next step on: the candidates' cost of leaving a line is measured from it, and one candidate runs on
    /// it. A caller that wants a lane other than the track's (a goal in the next lane) sets it here.
    pub fn set_line_offset(&mut self, offset: f64) {
        self.line = if offset.is_finite() { offset } else { 0.0 };
    }

    /// The line kept to, m off the track's.
    pub(crate) fn line_offset(&self) -> f64 {
        self.line
    }

    /// Bounds every speed the planner aims for by `ceiling` m/s from the next step on (infinity: none).
    /// The reference speed is the track's; a caller with a schedule of its own (a goal to reach in a time
    /// window, a speed limit it learns on the way) lowers it here.
    pub fn set_speed_ceiling(&mut self, ceiling: f64) {
        self.ceiling = if ceiling.is_nan() { f64::INFINITY } else { ceiling.max(0.0) };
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
    fn emit(&mut self, now_ns: u64, ego: &EgoState, best: usize, feasible_count: usize) {
        let c = &self.candidates[best];
        self.plan.write(Mode::Fd, now_ns, &self.car, ego, self.config.dt, &c.states, &c.actions);
        let stats = &mut self.plan.stats;
        stats.feasible = feasible_count > 0;
        stats.candidates = self.candidates.len();
        stats.feasible_candidates = feasible_count;
        stats.min_clearance = c.clearance;
        stats.obstacles = self.tracked.len();
        stats.target_offset = c.offset;
        stats.speed_level = c.level;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::frozen_ns;
    use crate::reference::speed_envelope;
    use crate::testutil::{car_at, ego_at};
    use lap_proto::Vec2;

    fn planner() -> (FdPlanner, Arc<Track>) {
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car));
        (
            FdPlanner::new(track.clone(), speed, car, FdConfig::default(), frozen_ns).expect("default config is valid"),
            track,
        )
    }

    #[test]
    fn a_car_moving_sideways_is_predicted_to_go_on_then_hold_its_line_on_the_road() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 30.0);
        let h = FdConfig::default().horizon;
        let t = h as f64 * FdConfig::default().dt;
        // A car 20 m ahead in the left lane, moving across the track at `lateral` m/s (left positive).
        let mut predicted_end = |lateral: f64| {
            let mut car = car_at(&track, 1, 120.0, 3.0, 25.0);
            let (sin, cos) = car.pose.yaw.sin_cos();
            car.velocity = Vec2 { x: 25.0 * cos - lateral * sin, y: 25.0 * sin + lateral * cos };
            fd.step(0, &ego, &[car], SpeedCommand::Keep);
            fd.obstacle_on_track(0, h).1
        };
        assert!((predicted_end(0.0) - 3.0).abs() < 1e-9);
        let drifting = 3.0 - 1.0 * LATERAL_FADE_S * (1.0 - (-t / LATERAL_FADE_S).exp());
        assert!((predicted_end(-1.0) - drifting).abs() < 0.02, "{} vs {drifting}", predicted_end(-1.0));
        // Never beyond the road: its body stays inside the left edge.
        let edge = track.sample(120.0).width_left - 0.5 * 1.85;
        assert!((predicted_end(10.0) - edge).abs() < 0.1, "{} vs {edge}", predicted_end(10.0));
    }

    #[test]
    fn reference_speeds_come_down_in_time_for_a_slower_target_ahead() {
        let car = VehicleParams::metagrandprix();
        let dt = 0.1;
        let shed = |speeds: &[f64], curvature: &[f64]| {
            let mut speeds = speeds.to_vec();
            brake_in_time(&mut speeds, curvature, &car, 0.92, dt);
            speeds
        };
        let mut flat = vec![40.0; 10];
        flat[9] = 20.0;
        let straight = shed(&flat, &[0.0; 10]);
        for h in 0..9 {
            let most = (0.92 * car.grip_long + car.drag_decel_at(straight[h + 1])) * dt;
            assert!((straight[h] - (straight[h + 1] + most).min(40.0)).abs() < 1e-9, "{straight:?}");
        }
        assert!(straight[0] < 40.0 && straight[9] == 20.0);
        // Cornering leaves less grip to brake with: the speeds come down sooner.
        let cornering = shed(&flat, &[0.01; 10]);
        assert!(cornering.iter().zip(&straight).take(9).all(|(c, s)| c < s), "{cornering:?} vs {straight:?}");
        // Speeds that any braking reaches are left alone.
        let reachable: Vec<f64> = (0..10).map(|h| 40.0 - 0.5 * h as f64).collect();
        assert_eq!(shed(&reachable, &[0.0; 10]), reachable);
    }

    #[test]
    fn on_the_inside_of_a_corner_the_target_is_as_much_slower_as_the_tighter_radius_asks() {
        let track = Track::builtin();
        let car = VehicleParams::metagrandprix();
        let speed = speed_envelope(&track, &car);
        let tightest = track.points().iter().max_by(|a, b| a.curvature.total_cmp(&b.curvature)).expect("points");
        let (s, kappa) = (tightest.s, tightest.curvature);
        assert!(kappa > 0.05, "a left-hand hairpin: {kappa}");
        let centre = target_speed(&track, &speed, &speed, s, 0.0, 0.0);
        let inside = 0.1 / kappa;
        let target = target_speed(&track, &speed, &speed, s, inside, 0.0);
        assert!((target - centre * 0.9f64.sqrt()).abs() < 1e-9, "{target} vs {centre}");
        // The outside of it is no faster than v*.
        assert_eq!(target_speed(&track, &speed, &speed, s, -inside, 0.0), centre);
    }

    #[test]
    fn a_speed_ceiling_and_a_line_of_the_callers_are_kept() {
        let (mut fd, track) = planner();
        let ego = ego_at(&track, 100.0, 0.0, 20.0);
        fd.set_speed_ceiling(12.0);
        fd.set_line_offset(2.0);
        let plan = fd.step(0, &ego, &[], SpeedCommand::Acc);
        assert!(plan.stats.feasible, "{:?}", plan.stats);
        assert_eq!(plan.stats.target_offset, 2.0, "the line asked for");
        let last = plan.trajectory.points.last().expect("a trajectory");
        assert!((last.v - 12.0).abs() < 0.05, "down to the ceiling: {last:?}");
        // Lifted, the free road's line and speed again.
        fd.set_speed_ceiling(f64::INFINITY);
        fd.set_line_offset(0.0);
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
        let mut fd =
            FdPlanner::new(track.clone(), planned.clone(), car, FdConfig::default(), frozen_ns).expect("valid");
        // In the long sweeper, at v*: there the shift is reachable both ways.
        let s = 2040.0;
        let ego = ego_at(&track, s, 0.0, planned.speed_at(s));
        let plan_speeds = |fd: &mut FdPlanner, cmd| -> Vec<f64> {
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
        let mut fd = FdPlanner::new(track.clone(), speed, car, careless, frozen_ns).expect("valid settings");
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
        assert!((fd.required_clearance() - (0.25 - ESCAPE_SLACK)).abs() < 1e-6, "{}", fd.required_clearance());
        assert_eq!(plan.stats.required_clearance, fd.required_clearance());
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
        let offsets: Vec<f64> = (0..9).map(|m| fd.offset(m, -3.0, 5.0)).collect();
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
            let mut fd = FdPlanner::new(track.clone(), speed, car, config, frozen_ns).expect("valid settings");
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
