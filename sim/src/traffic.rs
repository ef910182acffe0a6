//! Background traffic, in one of two models.
//!
//! - `idm-mobil` (the default): each car follows the Intelligent Driver Model (Treiber, Hennecke, Helbing
//!   2000) for its speed and the car ahead, and changes lanes by MOBIL (Kesting, Treiber, Helbing 2007),
//!   on the track's Frenet frame, with its own parameters drawn from seeded distributions. The ego is one
//!   of the cars they see: they follow it, change lanes around it, and cut in front of it. A lane change
//!   takes 2-4 s (a minimum-jerk lateral profile), so a car drifting across is seen before it is in the
//!   lane. Surprises, at seeded rates: hard braking to a drawn share of the speed at a drawn deceleration
//!   up to the grip, and aggressive drivers (low politeness, a high safe-braking limit, short headways)
//!   who cut in with small gaps.
//! - `lane-keeping`: the paper's traffic. Each car keeps a lateral offset, follows the car ahead in it and
//!   otherwise drives a fixed share of v*; it never changes lane, so passing it is the ego's job.
//!
//! Both steer by pure pursuit on their lane and accelerate through the same actuator mapping as every car.

use std::sync::Arc;

use lap_planner::control::{GapKeeping, PurePursuit, speed_accel};
use lap_planner::reference::SpeedEnvelope;
use lap_planner::vehicle::actuate;
use lap_proto::ControlCommand;
use serde::Serialize;

use crate::rng::Rng;
use crate::world::World;

/// Keeps a lane this far from the track's edge (to the car's centre), m.
const EDGE_MARGIN: f64 = 1.8;
/// Lane-keepers whose centres are this close sideways share a lane, m.
const LANE_HALF_WIDTH: f64 = 2.4;
/// Cars farther ahead than this are not followed, m.
const FOLLOW_RANGE: f64 = 120.0;
/// Two cars are in each other's way when their bodies are less than this apart sideways, m.
const LATERAL_MARGIN: f64 = 0.4;
/// MOBIL is asked this often per car, s (staggered across cars).
const MOBIL_PERIOD_S: f64 = 0.5;
/// After a lane change a car keeps its lane at least this long, s.
const LANE_CHANGE_COOLDOWN_S: f64 = 4.0;
/// The desired-speed profile is tracked this far ahead, s, with this time constant, s: a car never
/// drives faster than its profile.
const PROFILE_PREVIEW_S: f64 = 1.0;
const PROFILE_TIME_CONSTANT_S: f64 = 0.8;
/// IDM's acceleration exponent delta.
const IDM_DELTA: f64 = 4.0;

/// Which drivers the background cars have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrafficModel {
    /// IDM for speed and following, MOBIL for lane changes; they react to the ego.
    IdmMobil,
    /// The paper's traffic: a fixed lane and a fixed share of v*, following the car ahead in the lane.
    LaneKeeping,
}

/// Rates of the unexpected.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Surprises {
    /// Hard braking events per car and minute (IDM cars).
    pub hard_brakes_per_min: f64,
    /// Share of IDM drivers who are aggressive: they cut in with small gaps.
    pub aggressive_share: f64,
}

impl Surprises {
    pub const NONE: Surprises = Surprises { hard_brakes_per_min: 0.0, aggressive_share: 0.0 };
    /// `--surprises` with no rate: one hard brake per car every two minutes, one driver in five aggressive.
    pub const DEFAULT: Surprises = Surprises { hard_brakes_per_min: 0.5, aggressive_share: 0.2 };

    fn validate(&self) -> Result<(), String> {
        if !(self.hard_brakes_per_min.is_finite() && (0.0..=60.0).contains(&self.hard_brakes_per_min)) {
            return Err(format!(
                "traffic: hard brakes per car and minute must be within [0, 60], got {}",
                self.hard_brakes_per_min
            ));
        }
        if !(0.0..=1.0).contains(&self.aggressive_share) {
            return Err(format!(
                "traffic: the aggressive drivers' share must be within [0, 1], got {}",
                self.aggressive_share
            ));
        }
        Ok(())
    }
}

/// How many background cars, how they drive and where.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficConfig {
    pub count: usize,
    pub model: TrafficModel,
    /// Each car's desired speed is a share of v* drawn uniformly from this band.
    pub speed_band: (f64, f64),
    /// Lane-keepers keep an offset drawn uniformly from [-max_offset, max_offset], m.
    pub max_offset: f64,
    /// IDM cars drive in this many lanes across the track, `lane_width` apart, centred on the line.
    pub lanes: usize,
    pub lane_width: f64,
    /// Where the first car starts ahead of the ego, m; the others spread evenly over the rest of the lap.
    pub first_gap: f64,
    pub surprises: Surprises,
    pub seed: u64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            count: 0,
            model: TrafficModel::IdmMobil,
            speed_band: (0.45, 0.7),
            max_offset: 2.5,
            lanes: 3,
            lane_width: 3.0,
            first_gap: 150.0,
            surprises: Surprises::NONE,
            seed: 1,
        }
    }
}

impl TrafficConfig {
    /// Checks the settings a user can give.
    pub fn validate(&self) -> Result<(), String> {
        let (lo, hi) = self.speed_band;
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi && hi <= 1.0) {
            return Err(format!("traffic: the speed band must be within (0, 1], low to high, got {lo}..{hi}"));
        }
        if !((1..=9).contains(&self.lanes) && self.lane_width.is_finite() && self.lane_width > 0.0) {
            return Err(format!(
                "traffic: 1 to 9 lanes of a positive width, got {} of {} m",
                self.lanes, self.lane_width
            ));
        }
        if !(self.max_offset.is_finite() && self.max_offset >= 0.0) {
            return Err(format!(
                "traffic: the lane-keepers' largest offset must be a distance, got {} m",
                self.max_offset
            ));
        }
        self.surprises.validate()
    }

    /// The lane offsets, m, right to left (before the track's width clamps them).
    fn lane_offsets(&self) -> Vec<f64> {
        let mid = 0.5 * (self.lanes as f64 - 1.0);
        (0..self.lanes).map(|k| (k as f64 - mid) * self.lane_width).collect()
    }
}

/// One IDM / MOBIL driver's character.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DriverParams {
    /// Desired speed, as a share of v*.
    pub speed_share: f64,
    /// Time headway T, s.
    pub headway_s: f64,
    /// Minimum (standstill) gap s0, m.
    pub min_gap_m: f64,
    /// Maximum acceleration a, m/s^2.
    pub accel: f64,
    /// Comfortable deceleration b, m/s^2.
    pub decel: f64,
    /// MOBIL's politeness p.
    pub politeness: f64,
    /// MOBIL's safe braking limit b_safe: the most braking a change may force on the new follower, m/s^2.
    pub safe_braking: f64,
    /// MOBIL's switching threshold, m/s^2.
    pub threshold: f64,
}

impl DriverParams {
    /// A driver drawn from the distributions: uniform within each band, aggressive ones from their own.
    pub fn draw(rng: &mut Rng, speed_share: f64, aggressive: bool) -> Self {
        if aggressive {
            Self {
                speed_share,
                headway_s: rng.range(0.6, 1.0),
                min_gap_m: rng.range(1.0, 2.0),
                accel: rng.range(2.5, 3.5),
                decel: rng.range(3.5, 5.0),
                politeness: rng.range(0.0, 0.1),
                safe_braking: rng.range(6.0, 9.0),
                threshold: 0.05,
            }
        } else {
            Self {
                speed_share,
                headway_s: rng.range(1.0, 2.0),
                min_gap_m: rng.range(1.5, 3.0),
                accel: rng.range(1.5, 3.0),
                decel: rng.range(2.5, 4.0),
                politeness: rng.range(0.2, 0.6),
                safe_braking: rng.range(3.0, 4.5),
                threshold: 0.2,
            }
        }
    }

    /// How the background drivers expect the ego to react (as a follower in MOBIL's sums): a quick,
    /// attentive driver towards its full v*.
    pub const EGO: DriverParams = DriverParams {
        speed_share: 1.0,
        headway_s: 0.8,
        min_gap_m: 2.0,
        accel: 3.0,
        decel: 4.0,
        politeness: 0.0,
        safe_braking: 4.0,
        threshold: 0.2,
    };

    /// The IDM acceleration at speed `v` towards desired speed `v0`, behind `leader` = (bumper gap m,
    /// its speed), m/s^2.
    pub fn idm(&self, v: f64, v0: f64, leader: Option<(f64, f64)>) -> f64 {
        let v = v.max(0.0);
        let free = 1.0 - (v / v0.max(0.1)).powf(IDM_DELTA);
        let interaction = leader.map_or(0.0, |(gap, lead_speed)| {
            let wanted = self.min_gap_m
                + (v * self.headway_s + v * (v - lead_speed) / (2.0 * (self.accel * self.decel).sqrt())).max(0.0);
            (wanted / gap.max(0.1)).powi(2)
        });
        self.accel * (free - interaction)
    }

    /// The gap IDM keeps in steady following at speed `v` (leader at the same speed), m.
    pub fn steady_gap(&self, v: f64, v0: f64) -> f64 {
        let free = 1.0 - (v / v0).powf(IDM_DELTA);
        (self.min_gap_m + v * self.headway_s) / free.max(1e-12).sqrt()
    }
}

/// A lane change under way: from an offset to a lane, over a duration.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LaneChange {
    from_d: f64,
    to_lane: usize,
    start_s: f64,
    duration_s: f64,
}

impl LaneChange {
    /// The share of the lateral move done at `t`, s: a minimum-jerk profile.
    fn done(&self, t: f64) -> f64 {
        let x = ((t - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
    }
}

/// A hard brake under way: down to `target` m/s at `decel` m/s^2, then held there until `until` s.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HardBrake {
    target: f64,
    decel: f64,
    hold_s: f64,
    until: Option<f64>,
}

/// An IDM / MOBIL car's driver and its state.
#[derive(Debug, Clone)]
struct Idm {
    params: DriverParams,
    /// Its desired speed along the track: its share of v*, lowered ahead of corners so that it is reached
    /// at its comfortable deceleration (made once the traffic knows v*).
    profile: Option<Arc<SpeedEnvelope>>,
    lane: usize,
    change: Option<LaneChange>,
    keep_lane_until: f64,
    braking: Option<HardBrake>,
    hard_brakes_per_min: f64,
    /// When the next hard brake starts, s (infinite: never).
    next_brake_s: f64,
    rng: Rng,
}

impl Idm {
    /// The lane it is in or moving to.
    fn target_lane(&self) -> usize {
        self.change.map_or(self.lane, |c| c.to_lane)
    }

    /// Starts, ends and schedules hard brakes and ends lane changes, at time `now` and speed `v`; true
    /// when a hard brake starts.
    fn update(&mut self, now: f64, v: f64, grip: f64) -> bool {
        let mut started = false;
        if let Some(brake) = &mut self.braking {
            match brake.until {
                None if v <= brake.target + 0.2 => brake.until = Some(now + brake.hold_s),
                Some(until) if now >= until => self.braking = None,
                _ => {}
            }
        }
        if now >= self.next_brake_s {
            if self.braking.is_none() {
                let target = v * self.rng.range(0.2, 0.6);
                let decel = self.rng.range(0.5, 1.0) * grip;
                let hold_s = self.rng.range(1.0, 3.0);
                self.braking = Some(HardBrake { target, decel, hold_s, until: None });
                started = true;
            }
            self.next_brake_s = next_event(&mut self.rng, now, self.hard_brakes_per_min);
        }
        if let Some(change) = self.change
            && now >= change.start_s + change.duration_s
        {
            self.lane = change.to_lane;
            self.change = None;
            self.keep_lane_until = now + LANE_CHANGE_COOLDOWN_S;
        }
        started
    }
}

#[derive(Debug, Clone)]
enum Behaviour {
    LaneKeeping { gap: GapKeeping },
    Idm(Box<Idm>),
}

/// One background car's behaviour.
#[derive(Debug, Clone)]
pub struct TrafficDriver {
    /// The offset it starts at, m (left positive).
    pub lane_d: f64,
    /// Its desired speed as a share of v*.
    pub speed_fraction: f64,
    pursuit: PurePursuit,
    behaviour: Behaviour,
}

impl TrafficDriver {
    /// A lane-keeper at offset `lane_d` (m, left positive) and `speed_fraction` of v*.
    pub fn new(lane_d: f64, speed_fraction: f64) -> Self {
        Self {
            lane_d,
            speed_fraction,
            pursuit: PurePursuit::default(),
            behaviour: Behaviour::LaneKeeping { gap: GapKeeping::default() },
        }
    }

    /// An IDM / MOBIL driver starting in lane `lane` of `config`'s, its surprises drawn from `seed`.
    pub fn idm(config: &TrafficConfig, lane: usize, params: DriverParams, seed: u64) -> Self {
        let lane = lane.min(config.lanes - 1);
        let mut rng = Rng::new(seed);
        let per_min = config.surprises.hard_brakes_per_min;
        let next_brake_s = next_event(&mut rng, 0.0, per_min);
        Self {
            lane_d: config.lane_offsets()[lane],
            speed_fraction: params.speed_share,
            pursuit: PurePursuit::default(),
            behaviour: Behaviour::Idm(Box::new(Idm {
                params,
                profile: None,
                lane,
                change: None,
                keep_lane_until: 0.0,
                braking: None,
                hard_brakes_per_min: per_min,
                next_brake_s,
                rng,
            })),
        }
    }

    /// The driver `config`'s model gives a car at `across` (in [0, 1): right to left over the lanes, or over
    /// the lane-keepers' offsets) wanting `speed_fraction` of v*; an IDM car draws its character from `rng`.
    pub fn of_model(config: &TrafficConfig, across: f64, speed_fraction: f64, rng: &mut Rng) -> Self {
        match config.model {
            TrafficModel::LaneKeeping => {
                let (lo, hi) = (-config.max_offset, config.max_offset);
                Self::new(lo + (hi - lo) * across, speed_fraction)
            }
            TrafficModel::IdmMobil => {
                let lane = ((across * config.lanes as f64) as usize).min(config.lanes - 1);
                let aggressive = rng.unit() < config.surprises.aggressive_share;
                let params = DriverParams::draw(rng, speed_fraction, aggressive);
                Self::idm(config, lane, params, rng.next_u64())
            }
        }
    }

    /// Where the cars start (arc length) and how each drives, from the seed.
    pub fn spawn(config: &TrafficConfig, track_length: f64, ego_s: f64) -> Vec<(f64, TrafficDriver)> {
        let mut rng = Rng::new(config.seed);
        let span = (track_length - config.first_gap - 50.0).max(0.0);
        (0..config.count)
            .map(|k| {
                let s = ego_s + config.first_gap + span * k as f64 / config.count.max(1) as f64;
                let across = rng.unit();
                let share = rng.range(config.speed_band.0, config.speed_band.1);
                (s, TrafficDriver::of_model(config, across, share, &mut rng))
            })
            .collect()
    }

    /// The driver's character (IDM cars only).
    pub fn params(&self) -> Option<&DriverParams> {
        match &self.behaviour {
            Behaviour::Idm(idm) => Some(&idm.params),
            Behaviour::LaneKeeping { .. } => None,
        }
    }

    /// Its desired speed at `s` on a track whose v* is `speed`, m/s.
    pub fn desired_speed(&self, s: f64, speed: &SpeedEnvelope) -> f64 {
        match &self.behaviour {
            Behaviour::Idm(idm) => {
                idm.profile.as_ref().map_or(self.speed_fraction * speed.speed_at(s), |u| u.speed_at(s))
            }
            Behaviour::LaneKeeping { .. } => self.speed_fraction * speed.speed_at(s),
        }
    }

    /// Another future of this driver from time `now`, s: an IDM car's hidden character (all but its desired
    /// speed, which the ego sees) and its hard-brake schedule drawn again from `rng`, its lane and any lane
    /// change or brake under way kept; a lane-keeper has neither.
    fn redraw(&mut self, config: &TrafficConfig, now: f64, rng: &mut Rng, speed: &SpeedEnvelope) {
        if let Behaviour::Idm(idm) = &mut self.behaviour {
            let aggressive = rng.unit() < config.surprises.aggressive_share;
            idm.params = DriverParams::draw(rng, idm.params.speed_share, aggressive);
            idm.rng = Rng::new(rng.next_u64());
            idm.next_brake_s = next_event(&mut idm.rng, now, idm.hard_brakes_per_min);
            idm.profile = None;
        }
        self.prepare(speed);
    }

    /// Prepares the driver for a track whose v* is `speed` (an IDM car's desired-speed profile).
    fn prepare(&mut self, speed: &SpeedEnvelope) {
        if let Behaviour::Idm(idm) = &mut self.behaviour
            && idm.profile.is_none()
        {
            idm.profile = Some(Arc::new(desired_profile(speed, idm.params.speed_share, idm.params.decel)));
        }
    }
}

/// When the next event of a Poisson process of `per_min` events a minute comes after `now`, s.
fn next_event(rng: &mut Rng, now: f64, per_min: f64) -> f64 {
    if per_min <= 0.0 {
        return f64::INFINITY;
    }
    now - (1.0 - rng.unit()).ln() * 60.0 / per_min
}

/// `share` of v*, lowered before every slower stretch so that it is reached braking at `decel`.
fn desired_profile(speed: &SpeedEnvelope, share: f64, decel: f64) -> SpeedEnvelope {
    let ds = speed.ds();
    let mut u: Vec<f64> = speed.speeds().iter().map(|v| share * v).collect();
    let n = u.len();
    // Backwards twice round the loop, so the braking before the start line reaches back past its end.
    for k in (0..2 * n).rev() {
        let (i, next) = (k % n, (k + 1) % n);
        u[i] = u[i].min((u[next] * u[next] + 2.0 * decel * ds).sqrt());
    }
    SpeedEnvelope::from_speeds(u, ds).unwrap_or_else(|| speed.clone())
}

/// MOBIL's two criteria for a driver of character `p`, from the accelerations (now, after the change) of
/// the driver, its new follower and its old follower: the change is safe when neither the driver nor its
/// new follower would have to brake harder than `p.safe_braking`, and wanted when the driver's gain plus
/// `p.politeness` times the followers' gains exceeds `p.threshold`. The incentive when both hold.
pub fn mobil(
    p: &DriverParams,
    me: (f64, f64),
    new_follower: Option<(f64, f64)>,
    old_follower: Option<(f64, f64)>,
) -> Option<f64> {
    let gain = |a: Option<(f64, f64)>| a.map_or(0.0, |(now, after)| after - now);
    let safe = me.1 >= -p.safe_braking && new_follower.is_none_or(|(_, after)| after >= -p.safe_braking);
    let incentive = me.1 - me.0 + p.politeness * (gain(new_follower) + gain(old_follower));
    (safe && incentive > p.threshold).then_some(incentive)
}

/// A car as the drivers see it: where it is and, changing lanes, the lane it is going to (`span`: the
/// offsets it occupies between the two).
#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    s: f64,
    span: (f64, f64),
    v: f64,
    length: f64,
    width: f64,
}

impl Seen {
    /// Whether a body of width `width` anywhere between offsets `span` comes within [`LATERAL_MARGIN`] of
    /// this car's.
    fn in_the_way(&self, span: (f64, f64), width: f64) -> bool {
        let gap = (span.0 - self.span.1).max(self.span.0 - span.1).max(0.0);
        gap < 0.5 * (width + self.width) + LATERAL_MARGIN
    }
}

/// What the background drivers did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TrafficCounts {
    pub lane_changes: u64,
    pub hard_brakes: u64,
}

/// Every background car's driver, stepped together: MOBIL weighs what a lane change does to the others.
#[derive(Debug, Clone)]
pub struct Traffic {
    drivers: Vec<TrafficDriver>,
    lanes: Vec<f64>,
    counts: TrafficCounts,
    /// Scratch: every car of the world as seen this step (the ego first).
    seen: Vec<Seen>,
}

impl Traffic {
    /// Another future of every driver from time `now`, s (see `TrafficDriver::redraw`), drawn from `seed`.
    pub fn redraw(&mut self, config: &TrafficConfig, now: f64, seed: u64, speed: &SpeedEnvelope) {
        let mut rng = Rng::new(seed);
        for driver in &mut self.drivers {
            driver.redraw(config, now, &mut rng, speed);
        }
    }

    /// The drivers of world cars 1.., on a track whose v* is `speed`.
    pub fn new(mut drivers: Vec<TrafficDriver>, config: &TrafficConfig, speed: &SpeedEnvelope) -> Self {
        for driver in &mut drivers {
            driver.prepare(speed);
        }
        let seen = vec![Seen::default(); drivers.len() + 1];
        Self { drivers, lanes: config.lane_offsets(), counts: TrafficCounts::default(), seen }
    }

    pub fn drivers(&self) -> &[TrafficDriver] {
        &self.drivers
    }

    pub fn counts(&self) -> TrafficCounts {
        self.counts
    }

    /// Each background car's command for this step into `out[1..]` (`out[0]` is the ego's), then the
    /// drivers' decisions for the next steps: hard brakes and lane changes.
    pub fn commands(&mut self, world: &World, speed: &SpeedEnvelope, out: &mut [ControlCommand]) {
        let (track, cars, now) = (world.track(), world.cars(), world.time());
        self.seen.clear();
        self.seen.extend(cars.iter().map(|c| Seen {
            s: c.at.s,
            span: (c.at.d, c.at.d),
            v: c.state.speed,
            length: c.params.length,
            width: c.params.width,
        }));
        for k in 0..self.drivers.len() {
            if let Behaviour::Idm(idm) = &self.drivers[k].behaviour
                && idm.change.is_some()
            {
                let (d, to) = (cars[k + 1].at.d, self.lane_at(world, idm.target_lane(), cars[k + 1].at.s));
                self.seen[k + 1].span = (d.min(to), d.max(to));
            }
        }
        for k in 0..self.drivers.len() {
            let me = k + 1;
            let car = &cars[me];
            if let Behaviour::Idm(idm) = &mut self.drivers[k].behaviour {
                self.counts.hard_brakes += u64::from(idm.update(now, car.state.speed, car.params.grip_long));
            }
            let (lane_d, accel) = match &self.drivers[k].behaviour {
                Behaviour::LaneKeeping { gap } => self.lane_keeping(world, me, gap, speed),
                Behaviour::Idm(idm) => self.idm_drive(world, me, idm, speed),
            };
            let s = &car.state;
            let pursuit = &self.drivers[k].pursuit;
            let steer =
                pursuit.steer_on_track(track, &car.at, (s.x, s.y, s.yaw), s.speed, lane_d, car.params.wheelbase);
            out[me] = actuate(&car.params, world.stamp_ns(), s.speed, accel, steer);
        }
        let period = (MOBIL_PERIOD_S / world.dt()).round().max(1.0) as u64;
        let step = world.stats().steps;
        for k in 0..self.drivers.len() {
            if (step + 7 * k as u64).is_multiple_of(period) {
                self.mobil(world, k + 1, speed);
            }
        }
    }

    /// The lane offset of lane `lane` at `s`, within the usable width there, m.
    fn lane_at(&self, world: &World, lane: usize, s: f64) -> f64 {
        let p = world.track().sample(s);
        let (lo, hi) = (EDGE_MARGIN - p.width_right, p.width_left - EDGE_MARGIN);
        if lo <= hi { self.lanes[lane].clamp(lo, hi) } else { 0.5 * (lo + hi) }
    }

    /// A lane-keeper's lane offset and acceleration.
    fn lane_keeping(&self, world: &World, me: usize, gap: &GapKeeping, speed: &SpeedEnvelope) -> (f64, f64) {
        let (track, cars) = (world.track(), world.cars());
        let car = &cars[me];
        let driver = &self.drivers[me - 1];
        let p = track.sample(car.at.s);
        let (lo, hi) = (EDGE_MARGIN - p.width_right, p.width_left - EDGE_MARGIN);
        let lane = if lo <= hi { driver.lane_d.clamp(lo, hi) } else { 0.5 * (lo + hi) };
        let target = driver.speed_fraction * speed.speed_at(car.at.s + car.state.speed * 0.35);
        let mut accel = speed_accel(car.state.speed, target, 0.8);
        let leader = cars
            .iter()
            .enumerate()
            .filter(|&(j, other)| j != me && (other.at.d - car.at.d).abs() < LANE_HALF_WIDTH)
            .map(|(_, other)| (track.signed_gap(car.at.s, other.at.s), other.state.speed))
            .filter(|&(g, _)| g > 0.0 && g < FOLLOW_RANGE)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((g, lead_speed)) = leader {
            accel = accel.min(gap.accel_limit(car.state.speed, g - car.params.length, lead_speed));
        }
        (lane, accel)
    }

    /// An IDM car's lane offset (the pursuit's target) and acceleration.
    fn idm_drive(&self, world: &World, me: usize, idm: &Idm, speed: &SpeedEnvelope) -> (f64, f64) {
        let car = &world.cars()[me];
        let (s, v) = (car.at.s, car.state.speed);
        let target_d = self.lane_at(world, idm.target_lane(), s);
        // Changing lanes, it follows the nearest car ahead in either.
        let span = (car.at.d.min(target_d), car.at.d.max(target_d));
        let leader = self.nearest(world.track(), me, span, true);
        let v0 = self.drivers[me - 1].desired_speed(s, speed);
        let mut accel = idm.params.idm(v, v0, leader.map(|(j, g)| self.bumper_gap(me, j, g)));
        if let Some(u) = &idm.profile {
            accel = accel.min(speed_accel(v, u.speed_at(s + v * PROFILE_PREVIEW_S), PROFILE_TIME_CONSTANT_S));
        }
        if let Some(brake) = &idm.braking {
            let hard = if brake.until.is_none() { -brake.decel } else { speed_accel(v, brake.target, 0.5) };
            accel = accel.min(hard);
        }
        let lane_d = match idm.change {
            Some(change) => {
                // The pursuit aims where the profile will be when the car gets to its look-ahead point.
                let pursuit = &self.drivers[me - 1].pursuit;
                let when = world.time() + pursuit.lookahead(v) / v.max(1.0);
                change.from_d + (target_d - change.from_d) * change.done(when)
            }
            None => target_d,
        };
        (lane_d, accel)
    }

    /// The (bumper gap m, speed) of car `j`, whose centre is `centre_gap` m ahead of car `me`'s.
    fn bumper_gap(&self, me: usize, j: usize, centre_gap: f64) -> (f64, f64) {
        (centre_gap - 0.5 * (self.seen[me].length + self.seen[j].length), self.seen[j].v)
    }

    /// The nearest car ahead of (or behind) car `me` whose body comes within [`LATERAL_MARGIN`] of a body of
    /// `me`'s width anywhere between offsets `span`, and its centre gap (negative behind), within
    /// [`FOLLOW_RANGE`].
    fn nearest(
        &self,
        track: &lap_planner::track::Track,
        me: usize,
        span: (f64, f64),
        ahead: bool,
    ) -> Option<(usize, f64)> {
        let m = self.seen[me];
        self.seen
            .iter()
            .enumerate()
            .filter(|&(j, o)| j != me && o.in_the_way(span, m.width))
            .map(|(j, o)| (j, track.signed_gap(m.s, o.s)))
            .filter(|&(_, g)| if ahead { g > 0.0 && g < FOLLOW_RANGE } else { g <= 0.0 && g > -FOLLOW_RANGE })
            .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
    }

    /// The IDM acceleration of car `j` behind `leader` (None: free road), as MOBIL predicts it.
    fn accel_of(&self, j: usize, leader: Option<(usize, f64)>, speed: &SpeedEnvelope) -> f64 {
        let o = self.seen[j];
        let (params, v0) = match j.checked_sub(1).and_then(|k| self.drivers.get(k)) {
            Some(driver) => (driver.params().copied().unwrap_or(DriverParams::EGO), driver.desired_speed(o.s, speed)),
            None => (DriverParams::EGO, speed.speed_at(o.s)),
        };
        params.idm(o.v, v0, leader.map(|(l, g)| self.bumper_gap(j, l, g)))
    }

    /// MOBIL for car `me`: change to the neighbouring lane whose incentive is largest and above the
    /// threshold, if the change is safe for the car itself and its new follower.
    fn mobil(&mut self, world: &World, me: usize, speed: &SpeedEnvelope) {
        let (track, now) = (world.track(), world.time());
        let Behaviour::Idm(idm) = &self.drivers[me - 1].behaviour else { return };
        if idm.change.is_some() || now < idm.keep_lane_until {
            return;
        }
        let (p, lane) = (idm.params, idm.lane);
        let m = self.seen[me];
        let own = m.span;
        let leader = self.nearest(track, me, own, true);
        let follower = self.nearest(track, me, own, false);
        let a_me = self.accel_of(me, leader, speed);
        let old_follower = follower.map(|(o, g)| {
            let after = leader.map(|(l, gl)| (l, gl - g));
            (self.accel_of(o, Some((me, -g)), speed), self.accel_of(o, after, speed))
        });
        let mut best: Option<(usize, f64)> = None;
        for to in [lane.wrapping_sub(1), lane + 1] {
            if to >= self.lanes.len() {
                continue;
            }
            let d = self.lane_at(world, to, m.s);
            if (d - m.span.0).abs() < 0.5 {
                continue;
            }
            let span = (d, d);
            // No room beside a car in that lane, or one moving into it.
            let beside = self.seen.iter().enumerate().any(|(j, o)| {
                j != me
                    && o.in_the_way(span, m.width)
                    && track.signed_gap(m.s, o.s).abs() < 0.5 * (m.length + o.length) + 1.0
            });
            if beside {
                continue;
            }
            let new_leader = self.nearest(track, me, span, true);
            // The new follower: behind the new leader now, behind us after.
            let new_follower = self.nearest(track, me, span, false).map(|(n, g)| {
                let before = self.accel_of(n, new_leader.map(|(l, gl)| (l, gl - g)), speed);
                (before, self.accel_of(n, Some((me, -g)), speed))
            });
            let mine = (a_me, self.accel_of(me, new_leader, speed));
            if let Some(incentive) = mobil(&p, mine, new_follower, old_follower)
                && best.is_none_or(|(_, b)| incentive > b)
            {
                best = Some((to, incentive));
            }
        }
        if let Some((to, _)) = best
            && let Behaviour::Idm(idm) = &mut self.drivers[me - 1].behaviour
        {
            let duration_s = idm.rng.range(2.0, 4.0);
            idm.change = Some(LaneChange { from_d: m.span.0, to_lane: to, start_s: now, duration_s });
            self.counts.lane_changes += 1;
            let to_d = self.lane_at(world, to, m.s);
            self.seen[me].span = (m.span.0.min(to_d), m.span.0.max(to_d));
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use lap_planner::reference::speed_envelope;
    use lap_planner::track::Track;
    use lap_planner::vehicle::VehicleParams;

    use super::*;

    fn driver(politeness: f64) -> DriverParams {
        DriverParams {
            speed_share: 0.6,
            headway_s: 1.5,
            min_gap_m: 2.0,
            accel: 1.5,
            decel: 3.0,
            politeness,
            safe_braking: 4.0,
            threshold: 0.2,
        }
    }

    #[test]
    fn idm_keeps_its_steady_state_gap_behind_a_car_at_its_speed() {
        let p = driver(0.3);
        // s* = 2 + 20 * 1.5 = 32 m; (20 / 30)^4 = 0.1975; s_e = 32 / sqrt(0.8025) = 35.72 m.
        let gap = p.steady_gap(20.0, 30.0);
        assert!((gap - 35.722).abs() < 1e-3, "{gap}");
        assert!(p.idm(20.0, 30.0, Some((gap, 20.0))).abs() < 1e-9);
        assert!(p.idm(20.0, 30.0, Some((gap + 5.0, 20.0))) > 0.0 && p.idm(20.0, 30.0, Some((gap - 5.0, 20.0))) < 0.0);
        // Free road: a (1 - (v / v0)^4) = 1.5 * (1 - 0.1975).
        assert!((p.idm(20.0, 30.0, None) - 1.5 * (1.0 - (2.0f64 / 3.0).powi(4))).abs() < 1e-12);
        // Closing on a slower car: the dynamic term adds v dv / (2 sqrt(a b)) = 20 * 5 / (2 * 2.1213) m.
        let wanted = 2.0 + 30.0 + 20.0 * 5.0 / (2.0 * (1.5f64 * 3.0).sqrt());
        assert!((p.idm(20.0, 30.0, Some((50.0, 15.0))) - 1.5 * (0.8025 - (wanted / 50.0).powi(2))).abs() < 1e-3);
    }

    #[test]
    fn mobil_changes_lane_when_the_gain_beats_the_threshold_and_no_one_must_brake_hard() {
        // The driver gains 1.5, the new follower loses 0.8, the old one gains 1.0: 1.5 + 0.5 * 0.2 = 1.6.
        let incentive = mobil(&driver(0.5), (-1.0, 0.5), Some((0.3, -0.5)), Some((-0.6, 0.4)));
        assert!((incentive.expect("a change") - 1.6).abs() < 1e-12);
        // A polite driver does not cost the new follower 2 m/s^2 for a gain of 1.5.
        assert_eq!(mobil(&driver(1.0), (-1.0, 0.5), Some((0.0, -2.0)), None), None);
        // The new follower would brake at 4.5 m/s^2, beyond the safe limit of 4.
        assert_eq!(mobil(&driver(0.0), (-1.0, 2.0), Some((0.0, -4.5)), None), None);
        // Below the threshold (0.15 < 0.2), no change.
        assert_eq!(mobil(&driver(0.0), (0.0, 0.15), None, None), None);
    }

    /// A world on the built-in circuit's main straight with the ego at `ego` = (s, d, v) and IDM cars
    /// (s, lane, v, params) of a three-lane traffic, and the traffic of them.
    fn straight(ego: (f64, f64, f64), cars: &[(f64, usize, f64, DriverParams)]) -> (World, Traffic, SpeedEnvelope) {
        let track = Arc::new(Track::builtin());
        let speed = speed_envelope(&track, &VehicleParams::metagrandprix());
        let config = TrafficConfig::default();
        let mut world = World::new(track, 0.01);
        world.add_car(VehicleParams::metagrandprix(), ego.0, ego.1, ego.2);
        let drivers: Vec<TrafficDriver> = cars
            .iter()
            .enumerate()
            .map(|(k, &(s, lane, v, p))| {
                world.add_car(VehicleParams::metagrandprix(), s, config.lane_offsets()[lane], v);
                TrafficDriver::idm(&config, lane, p, k as u64)
            })
            .collect();
        let traffic = Traffic::new(drivers, &config, &speed);
        (world, traffic, speed)
    }

    fn run(world: &mut World, traffic: &mut Traffic, speed: &SpeedEnvelope, seconds: f64) {
        let mut commands = vec![ControlCommand::coast(0); world.cars().len()];
        for _ in 0..(seconds / world.dt()) as usize {
            let ego = &world.cars()[0];
            let keep = speed_accel(ego.state.speed, 25.0, 1.0);
            commands[0] = actuate(&ego.params, world.stamp_ns(), ego.state.speed, keep, 0.0);
            traffic.commands(world, speed, &mut commands);
            world.step(&commands);
        }
    }

    #[test]
    fn a_driver_behind_a_slow_car_moves_out_over_seconds_unless_the_lane_beside_is_taken() {
        let fast = DriverParams { speed_share: 0.9, ..driver(0.2) };
        let slow = DriverParams { speed_share: 0.3, ..driver(0.2) };
        // The ego 300 m behind in the left lane; a fast car 30 m behind a slow one in the middle lane.
        let (mut world, mut traffic, speed) =
            straight((200.0, 3.0, 25.0), &[(500.0, 1, 30.0, fast), (530.0, 1, 15.0, slow)]);
        run(&mut world, &mut traffic, &speed, 1.0);
        let d_mid_change = world.cars()[1].at.d;
        run(&mut world, &mut traffic, &speed, 5.0);
        let d = world.cars()[1].at.d;
        assert!(d.abs() > 2.5, "it changed lanes: d = {d}");
        assert!(d_mid_change.abs() < 2.5, "it took more than a second: d = {d_mid_change} after 1 s");
        assert!(traffic.counts().lane_changes >= 1, "{:?}", traffic.counts());
        assert_eq!(world.stats().contacts, 0);
        // Both lanes beside taken by cars alongside: it stays behind the slow car, without contact.
        let (mut world, mut traffic, speed) = straight(
            (200.0, 3.0, 25.0),
            &[(500.0, 1, 30.0, fast), (530.0, 1, 15.0, slow), (499.0, 0, 30.0, slow), (499.0, 2, 30.0, slow)],
        );
        run(&mut world, &mut traffic, &speed, 0.6);
        assert_eq!(traffic.counts().lane_changes, 0);
    }

    #[test]
    fn settings_that_cannot_work_are_refused_with_their_reason() {
        let refused = |c: TrafficConfig| c.validate().expect_err("refused");
        assert!(refused(TrafficConfig { lanes: 0, ..TrafficConfig::default() }).contains("lanes"));
        assert!(refused(TrafficConfig { speed_band: (0.7, 0.4), ..TrafficConfig::default() }).contains("speed band"));
        let surprises = Surprises { hard_brakes_per_min: f64::NAN, aggressive_share: 0.0 };
        assert!(refused(TrafficConfig { surprises, ..TrafficConfig::default() }).contains("hard brakes"));
        assert!(TrafficConfig::default().validate().is_ok());
    }

    #[test]
    fn a_hard_brake_slows_a_car_to_its_drawn_share_at_up_to_the_grip() {
        let config = TrafficConfig {
            surprises: Surprises { hard_brakes_per_min: 60.0, aggressive_share: 0.0 },
            ..TrafficConfig::default()
        };
        let track = Arc::new(Track::builtin());
        let car = VehicleParams::metagrandprix();
        let speed = speed_envelope(&track, &car);
        let mut world = World::new(track, 0.01);
        world.add_car(car.clone(), 0.0, 3.0, 0.0);
        world.add_car(car.clone(), 300.0, 0.0, 30.0);
        let mut traffic = Traffic::new(vec![TrafficDriver::idm(&config, 1, driver(0.3), 9)], &config, &speed);
        let mut commands = vec![ControlCommand::coast(0); 2];
        let (mut slowest, mut hardest) = (f64::INFINITY, 0.0f64);
        for _ in 0..3000 {
            traffic.commands(&world, &speed, &mut commands);
            world.step(&commands);
            slowest = slowest.min(world.cars()[1].state.speed);
            hardest = hardest.max(-world.cars()[1].state.accel);
        }
        assert!(traffic.counts().hard_brakes >= 1, "{:?}", traffic.counts());
        assert!(slowest < 0.6 * 30.0, "slowed to {slowest}");
        assert!(hardest > 0.5 * car.grip_long && hardest <= car.grip_long + 1e-6, "{hardest}");
    }
}
