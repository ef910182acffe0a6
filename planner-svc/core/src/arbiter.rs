//! The arbiter: turns the mode switcher's answers into the [`Decision`] every 100 Hz tick plans under,
//! and the built-in rule switcher (the paper's rule-based baseline, and the local fallback).
//!
//! The switcher (sec. III-C) issues c = {c1: fd | sa, c2: acc | keep | dec} at 1 Hz and on obstacle
//! detection; the planner ticks at 100 Hz and never waits for it (architecture invariant 1). So the
//! planner service hands every answer that arrives to [`Arbiter::offer`], which accepts it or says why
//! not ([`Dropped`]), and asks [`Arbiter::decide`] on every tick for the decision in force:
//!
//! 1. the last accepted switcher decision while it is fresh (received within [`ArbiterConfig::hold_ns`]);
//! 2. before any switcher has answered, the [`RuleSwitcher`]'s decision (or, with
//!    [`ArbiterConfig::rule_fallback`] off, the conservative one);
//! 3. once the last answer is older than the hold time, the conservative decision: SA, with `keep`, or
//!    `dec` where the rules ask for it (a car ahead close and closing fast, a tight corner near), never
//!    `acc`. SA, because it plans with the full footprints and stays robust in traffic where FD does not
//!    (the paper's density experiment), and without a switcher nobody is judging the traffic. Not always
//!    `dec`: the reference v* is already the grip-limited envelope at 92 % of the grip, and SA's required
//!    distances already grow with the closing speed, so a blanket -v0 would cost time for the whole
//!    outage without removing a risk the local rules do not see;
//! 4. whatever the basis, SA at once when an obstacle is within [`OverrideConfig::distance_m`] or a time
//!    to collision below [`OverrideConfig::ttc_s`] (the override, reported in [`Why::hazard`]; an `acc`
//!    is then demoted to `keep`: no speeding up into a car we are about to reach);
//! 5. hysteresis: outside the override, a mode is kept for at least [`ArbiterConfig::min_dwell_ns`]
//!    before it changes (the override itself restarts the dwell on every tick it is in force, so SA
//!    outlasts a car hovering at the threshold by the dwell time). The speed command is not held.
//!
//! Pure logic: no I/O, no clock (time is `now_ns`, on the planner's clock), nothing allocated by
//! [`Arbiter::decide`], and nothing panics on any input. [`Arbiter::offer`] allocates only to report an
//! invalid decision (the [`ValidationError`] names its field), which is not on the 100 Hz path.

use lap_proto::{
    DecisionSource, EgoState, MAX_OBSTACLES, Mode, ModeDecision, Obstacle, SpeedCommand, Validate, ValidationError,
};

use crate::math::wrap_angle;
use crate::plan::{ConfigError, Decision};
use crate::track::{Frenet, STRAIGHT_CURVATURE, Track};

const NS_PER_MS: f64 = 1e6;

// ---------------------------------------------------------------------------
// Rule switcher
// ---------------------------------------------------------------------------

/// Thresholds of the [`RuleSwitcher`]. Distances are along the track between centre points (Frenet
/// `s`), lateral offsets are differences of Frenet `d`, speeds are along the track.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleConfig {
    /// Traffic range ahead: cars whose centre is at most max(`range_m`, `range_s` x ego speed) ahead
    /// count as traffic. Default 80 m and 2 s: 2 s is FD's planning horizon (20 x 0.1 s), so a car
    /// within it is one the planner is planning around now; the 80 m floor (17 car lengths) keeps a few
    /// cars in view at low speed.
    pub range_m: f64,
    pub range_s: f64,
    /// How far behind a car's centre may be and still count as traffic (a car alongside), m. Default
    /// 3 m, FD's own line: cars more than 3 m behind are left to yield.
    pub behind_m: f64,
    /// Cars within the traffic range that make it dense (-> SA). Default 2: in the paper's overtaking
    /// runs FD's success falls to 75 % with two opponents, while SA stays at 100 % up to three.
    pub dense_count: usize,
    /// Lateral band of our line, m: a car whose centre is within it of ours is in our way. Default
    /// 3 m: two 1.85 m wide cars touch at 1.85 m, so 3 m leaves about a metre between their sides (FD's
    /// keep-out box is 2.5 m across).
    pub lateral_band_m: f64,
    /// Closing speed above which a car in the band counts as closing (-> SA), m/s. Default 1 m/s: above
    /// the noise of a speed measured from two positions, below any real approach.
    pub closing_mps: f64,
    /// `dec` when a car in the band is at most `close_gap_m` ahead and closing at `fast_closing_mps` or
    /// more. Defaults 40 m and 5 m/s: a 5 m/s closing speed eats 40 m in 8 s but the switcher's next
    /// look comes only after a period (1 s) plus its latency, and -v0 (3 m/s) is what `dec` can give;
    /// 40 m at 5 m/s is also about where FD's keep-out box (6 m plus the braking distance of the closing
    /// speed) begins to bind at racing speeds.
    pub close_gap_m: f64,
    pub fast_closing_mps: f64,
    /// A corner is tight at |curvature| >= this, 1/m. Default 1/50: a 50 m radius is taken at about
    /// 25 m/s with racing grip, a big braking zone from the straights' 50+ m/s, and where tracking
    /// errors cost most.
    pub tight_curvature: f64,
    /// Track preview for the speed rules: max(`preview_m`, `preview_s` x ego speed) ahead. A tight corner
    /// within it -> `dec`; all of it straight (|curvature| below [`STRAIGHT_CURVATURE`]) and no traffic
    /// in range -> `acc`. Defaults 100 m and 3 s: braking from 58 m/s (the paper's 211 km/h peak) to a
    /// 50 m corner's speed at about 10 m/s^2 takes about 3 s.
    pub preview_m: f64,
    pub preview_s: f64,
}

impl Default for RuleConfig {
    fn default() -> Self {
        Self {
            range_m: 80.0,
            range_s: 2.0,
            behind_m: 3.0,
            dense_count: 2,
            lateral_band_m: 3.0,
            closing_mps: 1.0,
            close_gap_m: 40.0,
            fast_closing_mps: 5.0,
            tight_curvature: 1.0 / 50.0,
            preview_m: 100.0,
            preview_s: 3.0,
        }
    }
}

impl RuleConfig {
    /// Checks every field: finite, positive where a zero would make a rule meaningless, counts in range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("rules.range_m", self.range_m)?;
        non_negative("rules.range_s", self.range_s)?;
        non_negative("rules.behind_m", self.behind_m)?;
        if !(1..=MAX_OBSTACLES).contains(&self.dense_count) {
            return Err(ConfigError::Count("rules.dense_count", self.dense_count, MAX_OBSTACLES));
        }
        positive("rules.lateral_band_m", self.lateral_band_m)?;
        non_negative("rules.closing_mps", self.closing_mps)?;
        positive("rules.close_gap_m", self.close_gap_m)?;
        positive("rules.fast_closing_mps", self.fast_closing_mps)?;
        // Above any curvature on the track the rule simply never fires, which is a valid setting.
        positive("rules.tight_curvature", self.tight_curvature)?;
        positive("rules.preview_m", self.preview_m)?;
        non_negative("rules.preview_s", self.preview_s)
    }
}

/// What the [`RuleSwitcher`] decided, and which rule decided each half. The reasons are stable
/// snake_case codes: mode `dense_traffic`, `closing_in_lane` (SA), `light_traffic`, `clear_road` (FD);
/// speed `closing_fast`, `tight_corner` (dec), `clear_straight` (acc), `cruise` (keep).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RuleDecision {
    pub mode: Mode,
    pub speed: SpeedCommand,
    pub mode_reason: &'static str,
    pub speed_reason: &'static str,
}

impl RuleDecision {
    /// The command vector c = {c1, c2}.
    pub fn decision(&self) -> Decision {
        Decision { mode: self.mode, speed: self.speed }
    }
}

/// The rule-based switcher: the paper's conventional baseline and the arbiter's local fallback.
///
/// Mode: SA when `dense_count` or more cars are in the traffic range (`dense_traffic`), or a car in our
/// lateral band ahead within it is closing (`closing_in_lane`); else FD (`light_traffic` with cars in
/// range, `clear_road` without). Speed, first match: `dec` when a car in the band is close and closing
/// fast (`closing_fast`) or a tight corner is within the preview (`tight_corner`); `acc` when no car is
/// in range and the preview is straight (`clear_straight`); else `keep` (`cruise`).
#[derive(Debug, Clone)]
pub struct RuleSwitcher {
    config: RuleConfig,
    hint: Option<usize>,
}

impl RuleSwitcher {
    /// A switcher with `config`; fails on thresholds that cannot work.
    pub fn new(config: RuleConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config, hint: None })
    }

    /// The settings in use.
    pub fn config(&self) -> &RuleConfig {
        &self.config
    }

    /// The rules' decision for `ego` among `obstacles` on `track`. Allocates nothing, never panics
    /// (non-finite inputs see no traffic).
    pub fn decide(&mut self, ego: &EgoState, obstacles: &[Obstacle], track: &Track) -> RuleDecision {
        let at = track.project(ego.pose.x, ego.pose.y, self.hint);
        self.hint = Some(at.index);
        let scan = Scan::new(track, &at, ego, obstacles, &self.config, None);
        judge(&self.config, &scan)
    }

    /// The same rules for a switcher that sees a scene from the ego rather than the track: each car as
    /// (distance ahead along the ego's heading, offset across it, closing speed), and the largest
    /// |curvature| within the preview. Non-finite values see no traffic.
    pub fn decide_relative(
        &self,
        ego_speed: f64,
        cars: impl IntoIterator<Item = (f64, f64, f64)>,
        curvature_ahead: f64,
    ) -> RuleDecision {
        let c = &self.config;
        let range = c.range_m.max(c.range_s * ego_speed.max(0.0));
        let mut scan = Scan {
            in_range: 0,
            closing_in_band: false,
            closing_fast: false,
            curvature_ahead: curvature_ahead.abs(),
            near: None,
            closing: None,
        };
        for (gap, lateral, closing) in cars {
            if (-c.behind_m..=range).contains(&gap) {
                scan.in_range += 1;
            }
            if gap > 0.0 && gap <= range && lateral.abs() <= c.lateral_band_m {
                scan.closing_in_band |= closing > c.closing_mps;
                scan.closing_fast |= gap <= c.close_gap_m && closing >= c.fast_closing_mps;
            }
        }
        judge(c, &scan)
    }
}

/// The rules applied to a scan.
fn judge(c: &RuleConfig, scan: &Scan) -> RuleDecision {
    let (mode, mode_reason) = if scan.in_range >= c.dense_count {
        (Mode::Sa, "dense_traffic")
    } else if scan.closing_in_band {
        (Mode::Sa, "closing_in_lane")
    } else if scan.in_range > 0 {
        (Mode::Fd, "light_traffic")
    } else {
        (Mode::Fd, "clear_road")
    };
    let (speed, speed_reason) = if scan.closing_fast {
        (SpeedCommand::Dec, "closing_fast")
    } else if scan.curvature_ahead >= c.tight_curvature {
        (SpeedCommand::Dec, "tight_corner")
    } else if scan.in_range == 0 && scan.curvature_ahead < STRAIGHT_CURVATURE {
        (SpeedCommand::Acc, "clear_straight")
    } else {
        (SpeedCommand::Keep, "cruise")
    };
    RuleDecision { mode, speed, mode_reason, speed_reason }
}

// ---------------------------------------------------------------------------
// The scene, as the rules and the override see it
// ---------------------------------------------------------------------------

/// Why the safety override forced SA.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hazard {
    /// Obstacle `id`'s centre is `distance_m` from ours, below [`OverrideConfig::distance_m`] (the
    /// nearest such obstacle).
    Near { id: u64, distance_m: f64 },
    /// We reach obstacle `id` (or it reaches us from behind) in `ttc_s`, below [`OverrideConfig::ttc_s`]
    /// (the soonest such obstacle; reported only when no obstacle is [`Hazard::Near`]).
    Closing { id: u64, ttc_s: f64 },
}

/// One pass over the obstacles: what the rules count and what the override looks for.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Scan {
    /// Cars within [-behind_m, range] along the track.
    in_range: usize,
    /// A car in the band ahead within range closing faster than `closing_mps`.
    closing_in_band: bool,
    /// A car in the band ahead within `close_gap_m` closing at `fast_closing_mps` or more.
    closing_fast: bool,
    /// |curvature| of largest magnitude within the preview, 1/m (NaN for a non-finite ego).
    curvature_ahead: f64,
    near: Option<(u64, f64)>,
    closing: Option<(u64, f64)>,
}

impl Scan {
    fn new(
        track: &Track,
        at: &Frenet,
        ego: &EgoState,
        obstacles: &[Obstacle],
        rules: &RuleConfig,
        safety: Option<&OverrideConfig>,
    ) -> Self {
        let speed = ego.speed.max(0.0);
        let range = rules.range_m.max(rules.range_s * speed);
        let preview = rules.preview_m.max(rules.preview_s * speed);
        let heading = track.sample(at.s).heading;
        let v_ego = ego.speed * wrap_angle(ego.pose.yaw - heading).cos();
        let scan_range = safety.map_or(range, |s| range.max(s.range_m).max(s.distance_m));
        let pose = (ego.pose.x, ego.pose.y, ego.pose.yaw);
        let mut scan = Self {
            in_range: 0,
            closing_in_band: false,
            closing_fast: false,
            curvature_ahead: track.max_curvature_ahead(at.s, preview).abs(),
            near: None,
            closing: None,
        };
        for o in obstacles {
            // A chord is never longer than its arc, so this drops no car within range along the track.
            let dist = (o.pose.x - ego.pose.x).hypot(o.pose.y - ego.pose.y);
            if dist.is_nan() || dist > scan_range {
                continue;
            }
            if let Some(s) = safety
                && dist < s.distance_m
                && scan.near.is_none_or(|(_, d)| dist < d)
            {
                scan.near = Some((o.id, dist));
            }
            let (f, v_obs) = track.place(at, pose, (o.pose.x, o.pose.y), (o.velocity.x, o.velocity.y));
            let gap = track.signed_gap(at.s, f.s);
            let lateral = (f.d - at.d).abs();
            if !(gap.is_finite() && lateral.is_finite()) {
                continue;
            }
            if (-rules.behind_m..=range).contains(&gap) {
                scan.in_range += 1;
            }
            if gap > 0.0 && gap <= range && lateral <= rules.lateral_band_m {
                let closing = v_ego - v_obs;
                scan.closing_in_band |= closing > rules.closing_mps;
                scan.closing_fast |= gap <= rules.close_gap_m && closing >= rules.fast_closing_mps;
            }
            if let Some(s) = safety
                && lateral <= s.lateral_band_m
            {
                // Ahead we close on it; behind it closes on us.
                let approach = if gap >= 0.0 { v_ego - v_obs } else { v_obs - v_ego };
                if approach > 0.0 {
                    let ttc = (gap.abs() - s.contact_m).max(0.0) / approach;
                    if ttc < s.ttc_s && scan.closing.is_none_or(|(_, t)| ttc < t) {
                        scan.closing = Some((o.id, ttc));
                    }
                }
            }
        }
        scan
    }

    fn hazard(&self) -> Option<Hazard> {
        match (self.near, self.closing) {
            (Some((id, distance_m)), _) => Some(Hazard::Near { id, distance_m }),
            (None, Some((id, ttc_s))) => Some(Hazard::Closing { id, ttc_s }),
            (None, None) => None,
        }
    }
}

// ---------------------------------------------------------------------------
// Arbiter
// ---------------------------------------------------------------------------

/// The safety override: SA whatever the switcher said.
#[derive(Debug, Clone, PartialEq)]
pub struct OverrideConfig {
    /// Time to collision below which SA is forced, s (0 turns this check off). Default 1 s: a car reached
    /// sooner is inside the window no switcher answer can cover (its 1 s period plus its latency), and
    /// there FD's centre-point model is at its coarsest. Farther out FD's plans need no override: the
    /// exact check judges every one of them (invariant 3). With 2 s and 10 m, LAP (rag, 10 cars, seed 1)
    /// drove 15 % of the built-in lap in SA and took 2.2 s longer (139.48 against 137.26 s), and passed
    /// five opponents in 90 % of 20 runs with a collision, against 95 % without.
    pub ttc_s: f64,
    /// Centre distance below which SA is forced whatever the speeds, m (0 turns this check off). Default
    /// 6 m, a car length and a half (4.69 m): closer than that the footprints nearly touch, FD's 6 m
    /// keep-out box around the other car's centre holds ours, which is exactly where FD's point model is
    /// coarse.
    pub distance_m: f64,
    /// Lateral band for the time to collision, m (|d_obstacle - d_ego| at most this): cars in other
    /// lanes do not collide by closing speed alone. Default 3 m, as [`RuleConfig::lateral_band_m`].
    pub lateral_band_m: f64,
    /// Centre gap along the track at which two cars touch, m: the time to collision is that of
    /// `gap - contact_m`. Default 5 m, one car length (4.69 m) rounded up.
    pub contact_m: f64,
    /// Obstacles farther than this (centre distance) are not looked at, m. Default 150 m, FD's range.
    pub range_m: f64,
}

impl Default for OverrideConfig {
    fn default() -> Self {
        Self { ttc_s: 1.0, distance_m: 6.0, lateral_band_m: 3.0, contact_m: 5.0, range_m: 150.0 }
    }
}

impl OverrideConfig {
    /// Checks every field: finite and non-negative, band and range positive.
    pub fn validate(&self) -> Result<(), ConfigError> {
        non_negative("safety.ttc_s", self.ttc_s)?;
        non_negative("safety.distance_m", self.distance_m)?;
        positive("safety.lateral_band_m", self.lateral_band_m)?;
        non_negative("safety.contact_m", self.contact_m)?;
        positive("safety.range_m", self.range_m)
    }
}

/// Settings of the [`Arbiter`]; times in ns on the planner's clock.
#[derive(Debug, Clone, PartialEq)]
pub struct ArbiterConfig {
    /// Oldest decision [`Arbiter::offer`] accepts, ns: the age is |now - stamp| plus the decision's
    /// `latency_ms` (the time the switcher took from the scene to its answer), so it is the age of the
    /// scene the answer describes. Default 2 s: FD's planning horizon, and two switcher periods; an
    /// answer about a scene older than that describes traffic the planner has already planned past.
    pub max_age_ns: u64,
    /// How long an accepted decision stays in force after it was received, ns; then the conservative
    /// fallback. Default 3 s: with the switcher at 1 Hz this rides out two missed answers (a dropped one
    /// and a late one) before the fallback, and no more: a decision in force is at most `max_age_ns` +
    /// `hold_ns` (5 s) old.
    pub hold_ns: u64,
    /// Least time in a mode before switching again, ns (0 turns the hysteresis off); the safety override
    /// to SA ignores it. Default 1 s, the switcher's period: the modes change at most as often as the
    /// switcher is asked, even when the rules (evaluated every tick) flicker at a threshold.
    pub min_dwell_ns: u64,
    /// Use the [`RuleSwitcher`] until a switcher has answered; off, the conservative decision is used
    /// instead. Default on: a race starts on open road, and SA for the first second would waste it.
    pub rule_fallback: bool,
    /// The safety override.
    pub safety: OverrideConfig,
    /// The rule switcher (the fallback, and the speed half of the conservative decision).
    pub rules: RuleConfig,
}

impl Default for ArbiterConfig {
    fn default() -> Self {
        Self {
            max_age_ns: 2_000_000_000,
            hold_ns: 3_000_000_000,
            min_dwell_ns: 1_000_000_000,
            rule_fallback: true,
            safety: OverrideConfig::default(),
            rules: RuleConfig::default(),
        }
    }
}

impl ArbiterConfig {
    /// Checks every field (zero max age or hold time would drop or expire every decision).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.max_age_ns == 0 {
            return Err(ConfigError::NotPositive("arbiter.max_age_ns", 0.0));
        }
        if self.hold_ns == 0 {
            return Err(ConfigError::NotPositive("arbiter.hold_ns", 0.0));
        }
        self.safety.validate()?;
        self.rules.validate()
    }
}

/// Why [`Arbiter::offer`] dropped a decision.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Dropped {
    /// The scene it answers is older than [`ArbiterConfig::max_age_ns`] (by stamp and latency).
    #[error("stale decision: the scene it answers is {age_ns} ns old")]
    Stale { age_ns: u64 },
    /// Its `seq` is not above the last accepted one from the same source (a replay or a reordering).
    #[error("decision seq {seq} is not above the last accepted seq {last} from this source")]
    OutOfOrder { seq: u64, last: u64 },
    /// It answers a scene older than the one the last accepted decision answered.
    #[error("decision answers scene {scene_seq}, older than the last accepted scene {last}")]
    OldScene { scene_seq: u64, last: u64 },
    /// It fails [`lap_proto::Validate`].
    #[error("invalid decision: {0}")]
    Invalid(ValidationError),
}

impl Dropped {
    /// Every code, in the order of [`DroppedCounts::by_code`].
    pub const CODES: [&'static str; 4] =
        ["decision_stale", "decision_out_of_order", "decision_old_scene", "decision_invalid"];

    /// A stable code for counters and logs (an identifier, so it can key
    /// [`lap_proto::PlannerStatus::rejected`]); prefixed so it cannot collide with the codec's codes.
    pub fn code(&self) -> &'static str {
        Self::CODES[self.index()]
    }

    fn index(&self) -> usize {
        match self {
            Self::Stale { .. } => 0,
            Self::OutOfOrder { .. } => 1,
            Self::OldScene { .. } => 2,
            Self::Invalid(_) => 3,
        }
    }
}

/// Dropped decisions by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DroppedCounts {
    pub stale: u64,
    pub out_of_order: u64,
    pub old_scene: u64,
    pub invalid: u64,
}

impl DroppedCounts {
    /// All drops.
    pub fn total(&self) -> u64 {
        self.stale.saturating_add(self.out_of_order).saturating_add(self.old_scene).saturating_add(self.invalid)
    }

    /// (code, count) per reason, in the order of [`Dropped::CODES`].
    pub fn by_code(&self) -> [(&'static str, u64); 4] {
        let c = Dropped::CODES;
        [(c[0], self.stale), (c[1], self.out_of_order), (c[2], self.old_scene), (c[3], self.invalid)]
    }

    fn count(&mut self, dropped: &Dropped) {
        let slot = match dropped {
            Dropped::Stale { .. } => &mut self.stale,
            Dropped::OutOfOrder { .. } => &mut self.out_of_order,
            Dropped::OldScene { .. } => &mut self.old_scene,
            Dropped::Invalid(_) => &mut self.invalid,
        };
        *slot = slot.saturating_add(1);
    }
}

/// The arbiter's counters, for the planner's status message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ArbiterCounters {
    /// Switcher decisions accepted by [`Arbiter::offer`] (each once, however many ticks it is in force).
    pub applied: u64,
    /// Switcher decisions dropped, by reason.
    pub dropped: DroppedCounts,
    /// Episodes of the safety override: ticks on which it came into force after a tick without it.
    pub overrides: u64,
    /// Episodes of the stale fallback: ticks on which the last decision had just expired.
    pub stale_fallbacks: u64,
}

/// Where a tick's decision came from, before the override and the hysteresis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Basis {
    /// A fresh switcher decision.
    Switcher { source: DecisionSource, seq: u64, scene_seq: u64 },
    /// No switcher has answered yet: the rule switcher, and the rules that decided.
    Rules { mode: &'static str, speed: &'static str },
    /// No switcher has answered yet and the rule fallback is off: the conservative decision; `speed` is
    /// the rule behind its speed (`closing_fast` or `tight_corner` for `dec`, else `conservative_keep`).
    NoAnswer { speed: &'static str },
    /// The last accepted decision (from `source`, `seq`) has expired: the conservative decision, `speed`
    /// as in [`Basis::NoAnswer`].
    Stale { source: DecisionSource, seq: u64, speed: &'static str },
}

/// Why a tick's decision is what it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Why {
    /// Where it came from.
    pub basis: Basis,
    /// `Some` when the safety override forced SA (and demoted an `acc` to `keep`).
    pub hazard: Option<Hazard>,
    /// The basis asked for the other mode, and the dwell time kept this one.
    pub held: bool,
}

impl Basis {
    /// Every code [`Basis::code`] gives.
    pub const CODES: [&'static str; 9] = [
        "switcher_llm",
        "switcher_rag",
        "switcher_rule",
        "switcher_fallback",
        "switcher_random",
        "switcher_fixed",
        "rules",
        "no_answer",
        "stale",
    ];

    /// The basis as the planner's status reports it (`PlannerStatus::basis`).
    pub fn code(&self) -> &'static str {
        Self::CODES[match self {
            Basis::Switcher { source: DecisionSource::Llm, .. } => 0,
            Basis::Switcher { source: DecisionSource::Rag, .. } => 1,
            Basis::Switcher { source: DecisionSource::Rule, .. } => 2,
            Basis::Switcher { source: DecisionSource::Fallback, .. } => 3,
            Basis::Switcher { source: DecisionSource::Random, .. } => 4,
            Basis::Switcher { source: DecisionSource::Fixed, .. } => 5,
            Basis::Rules { .. } => 6,
            Basis::NoAnswer { .. } => 7,
            Basis::Stale { .. } => 8,
        }]
    }
}

/// A tick's decision and its reason.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    pub decision: Decision,
    pub reason: Why,
}

/// The last accepted switcher decision.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Accepted {
    decision: Decision,
    source: DecisionSource,
    seq: u64,
    scene_seq: u64,
    received_ns: u64,
}

/// Turns switcher answers into the decision each tick plans under; see the module doc.
#[derive(Debug, Clone)]
pub struct Arbiter {
    config: ArbiterConfig,
    /// Last accepted seq per source, indexed by [`source_index`].
    last_seq: [Option<u64>; DecisionSource::ALL.len()],
    accepted: Option<Accepted>,
    /// The decision of the last tick, and when its mode came into force (or the override last held it).
    current: Option<Decision>,
    mode_since_ns: u64,
    overriding: bool,
    stale: bool,
    hint: Option<usize>,
    counters: ArbiterCounters,
}

impl Arbiter {
    /// An arbiter with `config`; fails on settings that cannot work.
    pub fn new(config: ArbiterConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            last_seq: [None; DecisionSource::ALL.len()],
            accepted: None,
            current: None,
            mode_since_ns: 0,
            overriding: false,
            stale: false,
            hint: None,
            counters: ArbiterCounters::default(),
        })
    }

    /// The settings in use.
    pub fn config(&self) -> &ArbiterConfig {
        &self.config
    }

    /// The counters so far.
    pub fn counters(&self) -> &ArbiterCounters {
        &self.counters
    }

    /// Offers a switcher decision received at `now_ns` (planner clock). Accepted, it is in force from the
    /// next [`Arbiter::decide`] for [`ArbiterConfig::hold_ns`]. Checked in this order: it must validate,
    /// its `seq` must be above the last accepted one from its source, its `scene_seq` must not be below
    /// the last accepted one (any source; an equal scene is a later answer to the same scene), and the
    /// scene it answers must be at most [`ArbiterConfig::max_age_ns`] old. Its `stamp_ns` is taken to be
    /// on the planner's clock (the switcher stamps in the domain of the scenes it answers); a stamp from
    /// the future by more than the max age means another clock domain and is dropped as stale too.
    pub fn offer(&mut self, now_ns: u64, decision: &ModeDecision) -> Result<(), Dropped> {
        let checked = self.check(now_ns, decision);
        match &checked {
            Ok(()) => {
                self.last_seq[source_index(decision.source)] = Some(decision.seq);
                self.accepted = Some(Accepted {
                    decision: Decision { mode: decision.mode, speed: decision.speed },
                    source: decision.source,
                    seq: decision.seq,
                    scene_seq: decision.scene_seq,
                    received_ns: now_ns,
                });
                self.counters.applied = self.counters.applied.saturating_add(1);
            }
            Err(dropped) => self.counters.dropped.count(dropped),
        }
        checked
    }

    fn check(&self, now_ns: u64, d: &ModeDecision) -> Result<(), Dropped> {
        d.validate().map_err(Dropped::Invalid)?;
        if let Some(last) = self.last_seq[source_index(d.source)]
            && d.seq <= last
        {
            return Err(Dropped::OutOfOrder { seq: d.seq, last });
        }
        if let Some(last) = self.accepted.map(|a| a.scene_seq)
            && d.scene_seq < last
        {
            return Err(Dropped::OldScene { scene_seq: d.scene_seq, last });
        }
        // Validated: latency_ms is finite in [0, MAX_LATENCY_MS], so the cast is exact enough and in range.
        let age_ns = now_ns.abs_diff(d.stamp_ns).saturating_add((d.latency_ms * NS_PER_MS) as u64);
        if age_ns > self.config.max_age_ns {
            return Err(Dropped::Stale { age_ns });
        }
        Ok(())
    }

    /// The decision for the tick at `now_ns` (planner clock) for `ego` among `obstacles` on `track`; see
    /// the module doc for the order of the rules. Allocates nothing and never panics: non-finite inputs
    /// see no obstacles, and a clock that jumps back counts the jump as elapsed time (so nothing is held
    /// in force past its time by a backwards jump).
    pub fn decide(&mut self, now_ns: u64, ego: &EgoState, obstacles: &[Obstacle], track: &Track) -> Applied {
        let at = track.project(ego.pose.x, ego.pose.y, self.hint);
        self.hint = Some(at.index);
        let scan = Scan::new(track, &at, ego, obstacles, &self.config.rules, Some(&self.config.safety));
        let rules = judge(&self.config.rules, &scan);
        let (conservative, speed_reason) = if rules.speed == SpeedCommand::Dec {
            (Decision { mode: Mode::Sa, speed: SpeedCommand::Dec }, rules.speed_reason)
        } else {
            (Decision { mode: Mode::Sa, speed: SpeedCommand::Keep }, "conservative_keep")
        };
        let (wanted, basis) = match self.accepted {
            Some(a) if now_ns.abs_diff(a.received_ns) <= self.config.hold_ns => {
                (a.decision, Basis::Switcher { source: a.source, seq: a.seq, scene_seq: a.scene_seq })
            }
            Some(a) => (conservative, Basis::Stale { source: a.source, seq: a.seq, speed: speed_reason }),
            None if self.config.rule_fallback => {
                (rules.decision(), Basis::Rules { mode: rules.mode_reason, speed: rules.speed_reason })
            }
            None => (conservative, Basis::NoAnswer { speed: speed_reason }),
        };
        let stale = matches!(basis, Basis::Stale { .. });
        if stale && !self.stale {
            self.counters.stale_fallbacks = self.counters.stale_fallbacks.saturating_add(1);
        }
        self.stale = stale;

        let hazard = scan.hazard();
        let mut decision = wanted;
        let mut held = false;
        if hazard.is_some() {
            decision.mode = Mode::Sa;
            if decision.speed == SpeedCommand::Acc {
                decision.speed = SpeedCommand::Keep;
            }
            if !self.overriding {
                self.counters.overrides = self.counters.overrides.saturating_add(1);
            }
            self.mode_since_ns = now_ns;
        } else if let Some(current) = self.current
            && current.mode != decision.mode
            && now_ns.abs_diff(self.mode_since_ns) < self.config.min_dwell_ns
        {
            decision.mode = current.mode;
            held = true;
        }
        self.overriding = hazard.is_some();
        if self.current.is_none_or(|c| c.mode != decision.mode) {
            self.mode_since_ns = now_ns;
        }
        self.current = Some(decision);
        Applied { decision, reason: Why { basis, hazard, held } }
    }
}

fn source_index(source: DecisionSource) -> usize {
    match source {
        DecisionSource::Llm => 0,
        DecisionSource::Rag => 1,
        DecisionSource::Rule => 2,
        DecisionSource::Fallback => 3,
        DecisionSource::Random => 4,
        DecisionSource::Fixed => 5,
    }
}

fn positive(name: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 { Ok(()) } else { Err(ConfigError::NotPositive(name, v)) }
}

fn non_negative(name: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(ConfigError::Negative(name, v)) }
}

#[cfg(test)]
mod tests {
    use std::sync::LazyLock;

    use proptest::prelude::*;

    use super::*;
    use crate::track::SegmentKind;

    const S: u64 = 1_000_000_000;
    const MS: u64 = 1_000_000;
    /// A planner clock well away from 0, so "older" and "newer" both exist.
    const T0: u64 = 1_000 * S;

    static TRACK: LazyLock<Track> = LazyLock::new(Track::builtin);

    fn track() -> &'static Track {
        &TRACK
    }

    /// 200 m into the longest straight (the 1.57 km main straight).
    fn straight_s() -> f64 {
        let seg = track()
            .segments()
            .iter()
            .filter(|g| g.kind == SegmentKind::Straight)
            .max_by(|a, b| a.length().total_cmp(&b.length()))
            .expect("the builtin has straights");
        assert!(seg.length() > 1000.0, "{seg:?}");
        seg.s_start + 200.0
    }

    /// 60 m before the hairpin (|curvature| > 1/14).
    fn before_hairpin_s() -> f64 {
        let seg =
            track().segments().iter().find(|g| g.max_curvature.abs() > 1.0 / 14.0).expect("the builtin has a hairpin");
        seg.s_start - 60.0
    }

    fn ego_at(s: f64, d: f64, speed: f64) -> EgoState {
        crate::testutil::ego_at(track(), s, d, speed)
    }

    fn car_at(id: u64, s: f64, d: f64, speed: f64) -> Obstacle {
        crate::testutil::car_at(track(), id, s, d, speed)
    }

    fn answer(seq: u64, scene_seq: u64, stamp_ns: u64, mode: Mode, speed: SpeedCommand) -> ModeDecision {
        ModeDecision {
            seq,
            scene_seq,
            stamp_ns,
            mode,
            speed,
            source: DecisionSource::Llm,
            latency_ms: 0.0,
            reasoning: String::new(),
        }
    }

    fn rules(ego: &EgoState, obstacles: &[Obstacle]) -> RuleDecision {
        let mut r = RuleSwitcher::new(RuleConfig::default()).expect("defaults are valid");
        r.decide(ego, obstacles, track())
    }

    fn arbiter() -> Arbiter {
        Arbiter::new(ArbiterConfig::default()).expect("defaults are valid")
    }

    fn fd(speed: SpeedCommand) -> Decision {
        Decision { mode: Mode::Fd, speed }
    }

    fn sa(speed: SpeedCommand) -> Decision {
        Decision { mode: Mode::Sa, speed }
    }

    // ------------------------------------------------------------ rules

    #[test]
    fn rules_clear_straight_is_fd_acc() {
        let r = rules(&ego_at(straight_s(), 0.0, 40.0), &[]);
        assert_eq!(
            (r.mode, r.speed, r.mode_reason, r.speed_reason),
            (Mode::Fd, SpeedCommand::Acc, "clear_road", "clear_straight")
        );
        assert_eq!(r.decision(), fd(SpeedCommand::Acc));
    }

    #[test]
    fn rules_dense_traffic_is_sa() {
        let s = straight_s();
        // Two cars in range, both outside our band and not closing: density alone decides.
        let cars = [car_at(1, s + 40.0, 4.0, 40.0), car_at(2, s + 60.0, -4.0, 40.0)];
        let r = rules(&ego_at(s, 0.0, 40.0), &cars);
        assert_eq!((r.mode, r.mode_reason), (Mode::Sa, "dense_traffic"));
        assert_eq!((r.speed, r.speed_reason), (SpeedCommand::Keep, "cruise"));
        // A car alongside (2 m behind) counts too.
        let cars = [car_at(1, s - 2.0, 4.0, 40.0), car_at(2, s + 60.0, -4.0, 40.0)];
        assert_eq!(rules(&ego_at(s, 0.0, 40.0), &cars).mode_reason, "dense_traffic");
    }

    #[test]
    fn relative_rules_agree_with_the_track_rules_on_a_straight() {
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        let config = RuleConfig::default();
        let preview = config.preview_m.max(config.preview_s * ego.speed);
        let curvature = track().max_curvature_ahead(s, preview);
        let switcher = RuleSwitcher::new(config).expect("defaults are valid");
        let (sin, cos) = ego.pose.yaw.sin_cos();
        let scenes = [
            vec![],
            vec![car_at(1, s + 20.0, 0.5, 30.0)],
            vec![car_at(1, s + 35.0, -0.5, 38.0)],
            vec![car_at(1, s + 40.0, 4.0, 40.0), car_at(2, s + 60.0, -4.0, 40.0)],
            vec![car_at(1, s - 2.0, 4.0, 40.0)],
            vec![car_at(1, s + 70.0, 5.0, 20.0)],
        ];
        for cars in scenes {
            let relative = cars.iter().map(|o| {
                let (dx, dy) = (o.pose.x - ego.pose.x, o.pose.y - ego.pose.y);
                (cos * dx + sin * dy, cos * dy - sin * dx, ego.speed - (cos * o.velocity.x + sin * o.velocity.y))
            });
            let relative = switcher.decide_relative(ego.speed, relative, curvature);
            assert_eq!(relative, rules(&ego, &cars), "{cars:?}");
        }
    }

    #[test]
    fn rules_one_car_out_of_lane_is_light_traffic() {
        let s = straight_s();
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 50.0, 4.0, 40.0)]);
        assert_eq!(
            (r.mode, r.speed, r.mode_reason, r.speed_reason),
            (Mode::Fd, SpeedCommand::Keep, "light_traffic", "cruise")
        );
    }

    #[test]
    fn rules_closing_car_in_lane_is_sa() {
        let s = straight_s();
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 70.0, 1.0, 37.0)]);
        assert_eq!((r.mode, r.mode_reason), (Mode::Sa, "closing_in_lane"));
        assert_eq!(r.speed, SpeedCommand::Keep, "70 m away is not close");
        // The same car pulling away is light traffic.
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 70.0, 1.0, 45.0)]);
        assert_eq!((r.mode, r.mode_reason), (Mode::Fd, "light_traffic"));
    }

    #[test]
    fn rules_close_and_closing_fast_is_dec() {
        let s = straight_s();
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 30.0, 0.5, 32.0)]);
        assert_eq!((r.mode, r.speed, r.speed_reason), (Mode::Sa, SpeedCommand::Dec, "closing_fast"));
        // Close but closing slowly: keep.
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 30.0, 0.5, 38.0)]);
        assert_eq!((r.speed, r.speed_reason), (SpeedCommand::Keep, "cruise"));
        // Closing fast but far: keep.
        let r = rules(&ego_at(s, 0.0, 40.0), &[car_at(1, s + 60.0, 0.5, 32.0)]);
        assert_eq!((r.speed, r.speed_reason), (SpeedCommand::Keep, "cruise"));
    }

    #[test]
    fn rules_tight_corner_near_is_dec() {
        let r = rules(&ego_at(before_hairpin_s(), 0.0, 30.0), &[]);
        assert_eq!(
            (r.mode, r.speed, r.mode_reason, r.speed_reason),
            (Mode::Fd, SpeedCommand::Dec, "clear_road", "tight_corner")
        );
    }

    #[test]
    fn rules_ignore_cars_out_of_range() {
        let s = straight_s();
        // At 30 m/s the range is max(80, 60) = 80 m: 120 m ahead and 10 m behind are out.
        let cars = [car_at(1, s + 120.0, 0.0, 10.0), car_at(2, s - 10.0, 0.0, 50.0)];
        let r = rules(&ego_at(s, 0.0, 30.0), &cars);
        assert_eq!((r.mode, r.speed), (Mode::Fd, SpeedCommand::Acc), "{r:?}");
    }

    #[test]
    fn rules_range_grows_with_speed() {
        let s = straight_s();
        // 120 m ahead, closing at 2 m/s: outside 80 m at 30 m/s, inside 2 s x 70 m/s = 140 m at 70 m/s.
        let slow = rules(&ego_at(s, 0.0, 30.0), &[car_at(1, s + 120.0, 0.0, 28.0)]);
        assert_eq!(slow.mode_reason, "clear_road");
        let fast = rules(&ego_at(s, 0.0, 70.0), &[car_at(1, s + 120.0, 0.0, 68.0)]);
        assert_eq!((fast.mode, fast.mode_reason), (Mode::Sa, "closing_in_lane"));
    }

    #[test]
    fn rule_config_rejects_what_cannot_work() {
        assert_eq!(RuleConfig::default().validate(), Ok(()));
        let bad = |f: fn(&mut RuleConfig)| {
            let mut c = RuleConfig::default();
            f(&mut c);
            RuleSwitcher::new(c).err()
        };
        assert_eq!(bad(|c| c.dense_count = 0), Some(ConfigError::Count("rules.dense_count", 0, MAX_OBSTACLES)));
        assert!(matches!(bad(|c| c.range_m = 0.0), Some(ConfigError::NotPositive("rules.range_m", _))));
        assert!(matches!(
            bad(|c| c.lateral_band_m = f64::NAN),
            Some(ConfigError::NotPositive("rules.lateral_band_m", _))
        ));
        assert!(matches!(bad(|c| c.preview_s = -1.0), Some(ConfigError::Negative("rules.preview_s", _))));
        assert!(matches!(bad(|c| c.tight_curvature = 0.0), Some(ConfigError::NotPositive("rules.tight_curvature", _))));
    }

    // ------------------------------------------------------------ offer

    #[test]
    fn drops_invalid_decisions() {
        let mut a = arbiter();
        let mut d = answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep);
        d.latency_ms = -1.0;
        let err = a.offer(T0, &d).expect_err("negative latency is invalid");
        assert!(matches!(&err, Dropped::Invalid(e) if e.field == "latency_ms"), "{err:?}");
        assert_eq!(err.code(), "decision_invalid");
        d.latency_ms = 0.0;
        d.reasoning = "x".repeat(lap_proto::MAX_TEXT_LEN + 1);
        assert_eq!(a.offer(T0, &d).map_err(|e| e.code()), Err("decision_invalid"));
        assert_eq!(a.counters().dropped, DroppedCounts { invalid: 2, ..DroppedCounts::default() });
        assert_eq!(a.counters().applied, 0);
        // Nothing was recorded: the same seq, now valid, is accepted.
        d.reasoning.clear();
        assert_eq!(a.offer(T0, &d), Ok(()));
    }

    #[test]
    fn drops_stale_decisions() {
        let mut a = arbiter();
        let max = a.config().max_age_ns;
        // Stamped too long ago.
        let d = answer(1, 1, T0 - max - 1, Mode::Fd, SpeedCommand::Keep);
        assert_eq!(a.offer(T0, &d), Err(Dropped::Stale { age_ns: max + 1 }));
        // Just in time.
        let d = answer(2, 1, T0 - max, Mode::Fd, SpeedCommand::Keep);
        assert_eq!(a.offer(T0, &d), Ok(()));
        // Fresh stamp, but the switcher took 2.5 s over the scene.
        let mut d = answer(3, 2, T0, Mode::Fd, SpeedCommand::Keep);
        d.latency_ms = 2500.0;
        assert_eq!(a.offer(T0, &d), Err(Dropped::Stale { age_ns: 2500 * MS }));
        // A stamp from far in the future: another clock domain.
        let d = answer(4, 2, T0 + 10 * S, Mode::Fd, SpeedCommand::Keep);
        assert_eq!(a.offer(T0, &d).map_err(|e| e.code()), Err("decision_stale"));
        assert_eq!(a.counters().dropped, DroppedCounts { stale: 3, ..DroppedCounts::default() });
        assert_eq!(a.counters().applied, 1);
    }

    #[test]
    fn drops_out_of_order_decisions_per_source() {
        let mut a = arbiter();
        assert_eq!(a.offer(T0, &answer(5, 1, T0, Mode::Fd, SpeedCommand::Keep)), Ok(()));
        // A replay and an older one.
        assert_eq!(
            a.offer(T0, &answer(5, 2, T0, Mode::Sa, SpeedCommand::Keep)),
            Err(Dropped::OutOfOrder { seq: 5, last: 5 })
        );
        assert_eq!(
            a.offer(T0, &answer(4, 2, T0, Mode::Sa, SpeedCommand::Keep)),
            Err(Dropped::OutOfOrder { seq: 4, last: 5 })
        );
        // Another source has its own sequence.
        let mut rag = answer(1, 2, T0, Mode::Sa, SpeedCommand::Dec);
        rag.source = DecisionSource::Rag;
        assert_eq!(a.offer(T0, &rag), Ok(()));
        assert_eq!(a.offer(T0, &answer(6, 2, T0, Mode::Fd, SpeedCommand::Acc)), Ok(()));
        assert_eq!(a.counters().dropped, DroppedCounts { out_of_order: 2, ..DroppedCounts::default() });
        assert_eq!(a.counters().applied, 3);
        let applied = a.decide(T0, &ego_at(straight_s(), 0.0, 30.0), &[], track());
        assert_eq!(applied.reason.basis, Basis::Switcher { source: DecisionSource::Llm, seq: 6, scene_seq: 2 });
        assert_eq!(applied.decision, fd(SpeedCommand::Acc));
    }

    #[test]
    fn drops_answers_to_older_scenes() {
        let mut a = arbiter();
        assert_eq!(a.offer(T0, &answer(1, 10, T0, Mode::Sa, SpeedCommand::Keep)), Ok(()));
        // A later decision about an earlier scene (from any source).
        let mut rag = answer(1, 9, T0, Mode::Fd, SpeedCommand::Acc);
        rag.source = DecisionSource::Rag;
        assert_eq!(a.offer(T0, &rag), Err(Dropped::OldScene { scene_seq: 9, last: 10 }));
        assert_eq!(
            a.offer(T0, &answer(2, 9, T0, Mode::Fd, SpeedCommand::Acc)).map_err(|e| e.code()),
            Err("decision_old_scene")
        );
        // A second answer to the same scene is fine.
        assert_eq!(a.offer(T0, &answer(3, 10, T0, Mode::Fd, SpeedCommand::Keep)), Ok(()));
        assert_eq!(a.counters().dropped, DroppedCounts { old_scene: 2, ..DroppedCounts::default() });
        assert_eq!(a.counters().dropped.total(), 2);
    }

    #[test]
    fn drop_codes_are_stable_distinct_identifiers() {
        let codes = Dropped::CODES;
        assert_eq!(codes, ["decision_stale", "decision_out_of_order", "decision_old_scene", "decision_invalid"]);
        for (i, c) in codes.iter().enumerate() {
            assert!(lap_proto::validate::is_identifier(c), "{c}");
            assert!(!codes[..i].contains(c), "{c} repeats");
        }
        let counts = DroppedCounts { stale: 1, out_of_order: 2, old_scene: 3, invalid: 4 };
        assert_eq!(counts.by_code().map(|(_, n)| n), [1, 2, 3, 4]);
        assert_eq!(counts.by_code().map(|(c, _)| c), codes);
        assert_eq!(counts.total(), 10);
        let e = ValidationError::new("x", lap_proto::Reason::NotFinite);
        let all = [
            Dropped::Stale { age_ns: 1 },
            Dropped::OutOfOrder { seq: 1, last: 1 },
            Dropped::OldScene { scene_seq: 1, last: 2 },
            Dropped::Invalid(e),
        ];
        assert_eq!(all.each_ref().map(Dropped::code), codes);
    }

    // ------------------------------------------------------------ decide

    #[test]
    fn applies_a_fresh_decision_until_the_hold_time() {
        let mut a = arbiter();
        let ego = ego_at(straight_s(), 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Sa, SpeedCommand::Dec)).expect("fresh");
        let hold = a.config().hold_ns;
        for now in [T0, T0 + S, T0 + hold] {
            let applied = a.decide(now, &ego, &[], track());
            assert_eq!(applied.decision, sa(SpeedCommand::Dec), "at {now}");
            assert_eq!(
                applied.reason,
                Why {
                    basis: Basis::Switcher { source: DecisionSource::Llm, seq: 1, scene_seq: 1 },
                    hazard: None,
                    held: false
                }
            );
        }
        assert_eq!(a.counters().stale_fallbacks, 0);
        let late = a.decide(T0 + hold + 1, &ego, &[], track());
        assert!(matches!(late.reason.basis, Basis::Stale { seq: 1, .. }), "{late:?}");
    }

    #[test]
    fn expired_decision_falls_back_to_sa_keep() {
        let mut a = arbiter();
        let ego = ego_at(straight_s(), 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Acc)).expect("fresh");
        assert_eq!(a.decide(T0, &ego, &[], track()).decision, fd(SpeedCommand::Acc));
        let hold = a.config().hold_ns;
        for k in 1..=5 {
            let applied = a.decide(T0 + hold + k * 10 * MS, &ego, &[], track());
            assert_eq!(applied.decision, sa(SpeedCommand::Keep));
            assert_eq!(
                applied.reason.basis,
                Basis::Stale { source: DecisionSource::Llm, seq: 1, speed: "conservative_keep" }
            );
        }
        assert_eq!(a.counters().stale_fallbacks, 1, "one episode, however many ticks");
        // A new answer ends the episode (SA has dwelt long enough); the next expiry is a second one.
        let t1 = T0 + 2 * hold;
        a.offer(t1, &answer(2, 2, t1, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        assert_eq!(a.decide(t1, &ego, &[], track()).decision, fd(SpeedCommand::Keep));
        a.decide(t1 + hold + 1, &ego, &[], track());
        assert_eq!(a.counters().stale_fallbacks, 2);
        // A clock jumping back past the hold time does not keep the decision alive.
        let mut b = arbiter();
        b.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        assert!(matches!(b.decide(T0 - hold - 1, &ego, &[], track()).reason.basis, Basis::Stale { .. }));
    }

    #[test]
    fn expired_decision_decelerates_where_the_rules_do() {
        let mut a = arbiter();
        a.offer(T0, &answer(1, 1, T0, Mode::Sa, SpeedCommand::Acc)).expect("fresh");
        let t = T0 + a.config().hold_ns + 1;
        let applied = a.decide(t, &ego_at(before_hairpin_s(), 0.0, 30.0), &[], track());
        assert_eq!(applied.decision, sa(SpeedCommand::Dec));
        assert_eq!(applied.reason.basis, Basis::Stale { source: DecisionSource::Llm, seq: 1, speed: "tight_corner" });
    }

    #[test]
    fn rules_decide_until_a_switcher_answers() {
        let mut a = arbiter();
        let s = straight_s();
        let applied = a.decide(T0, &ego_at(s, 0.0, 40.0), &[], track());
        assert_eq!(applied.decision, fd(SpeedCommand::Acc));
        assert_eq!(applied.reason.basis, Basis::Rules { mode: "clear_road", speed: "clear_straight" });
        // Dense traffic a dwell later: the rules say SA.
        let cars = [car_at(1, s + 40.0, 4.0, 40.0), car_at(2, s + 60.0, -4.0, 40.0)];
        let applied = a.decide(T0 + S, &ego_at(s, 0.0, 40.0), &cars, track());
        assert_eq!(applied.decision, sa(SpeedCommand::Keep));
        assert_eq!(applied.reason.basis, Basis::Rules { mode: "dense_traffic", speed: "cruise" });
        assert_eq!(a.counters().stale_fallbacks, 0);
    }

    #[test]
    fn without_rule_fallback_it_is_conservative_until_a_switcher_answers() {
        let mut a = Arbiter::new(ArbiterConfig { rule_fallback: false, ..ArbiterConfig::default() }).expect("valid");
        let applied = a.decide(T0, &ego_at(straight_s(), 0.0, 40.0), &[], track());
        assert_eq!(applied.decision, sa(SpeedCommand::Keep));
        assert_eq!(applied.reason.basis, Basis::NoAnswer { speed: "conservative_keep" });
        let applied = a.decide(T0 + S, &ego_at(before_hairpin_s(), 0.0, 30.0), &[], track());
        assert_eq!(applied.decision, sa(SpeedCommand::Dec));
        assert_eq!(applied.reason.basis, Basis::NoAnswer { speed: "tight_corner" });
        assert_eq!(a.counters().stale_fallbacks, 0, "never answered is not stale");
    }

    #[test]
    fn a_near_car_forces_sa_whatever_the_switcher_said() {
        let mut a = arbiter();
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Acc)).expect("fresh");
        assert_eq!(a.decide(T0, &ego, &[], track()).decision, fd(SpeedCommand::Acc));
        // 4 m ahead and 3 m to the side, same speed: 5 m between centres, no closing at all.
        let car = car_at(7, s + 4.0, 3.0, 40.0);
        let applied = a.decide(T0 + 10 * MS, &ego, std::slice::from_ref(&car), track());
        assert_eq!(applied.decision, sa(SpeedCommand::Keep), "forced SA, acc demoted");
        match applied.reason.hazard {
            Some(Hazard::Near { id: 7, distance_m }) => {
                assert!((distance_m - 5.0).abs() < 0.05, "{distance_m}")
            }
            other => panic!("expected Near, got {other:?}"),
        }
        assert!(matches!(applied.reason.basis, Basis::Switcher { seq: 1, .. }), "the basis is still reported");
        assert!(!applied.reason.held);
        assert_eq!(a.counters().overrides, 1);
        // 7.2 m away: no override, and back to FD once SA has dwelt the minimum time after it.
        let far = car_at(7, s + 6.0, 4.0, 40.0);
        let applied = a.decide(T0 + 20 * MS, &ego, std::slice::from_ref(&far), track());
        assert_eq!((applied.decision.mode, applied.reason.hazard, applied.reason.held), (Mode::Sa, None, true));
        let applied = a.decide(T0 + 10 * MS + S, &ego, std::slice::from_ref(&far), track());
        assert_eq!((applied.decision, applied.reason.held), (fd(SpeedCommand::Acc), false));
        assert_eq!(a.counters().overrides, 1);
    }

    #[test]
    fn a_short_time_to_collision_forces_sa() {
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        let run = |car: Obstacle| {
            let mut a = arbiter();
            a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
            (a.decide(T0, &ego, &[car], track()), a.counters().overrides)
        };
        // 30 m ahead in our lane, closing at 30 m/s: (30 - 5) / 30 = 0.83 s.
        let (applied, overrides) = run(car_at(3, s + 30.0, 0.5, 10.0));
        assert_eq!(applied.decision, sa(SpeedCommand::Keep));
        match applied.reason.hazard {
            Some(Hazard::Closing { id: 3, ttc_s }) => assert!((ttc_s - 25.0 / 30.0).abs() < 0.02, "{ttc_s}"),
            other => panic!("expected Closing, got {other:?}"),
        }
        assert_eq!(overrides, 1);
        // Closing at 20 m/s: 1.25 s, above the threshold.
        let (applied, overrides) = run(car_at(3, s + 30.0, 0.5, 20.0));
        assert_eq!((applied.decision, applied.reason.hazard, overrides), (fd(SpeedCommand::Keep), None, 0));
        // Closing at 30 m/s but in the next lane (4.5 m across): not on a collision course.
        let (applied, _) = run(car_at(3, s + 30.0, 4.5, 10.0));
        assert_eq!((applied.decision, applied.reason.hazard), (fd(SpeedCommand::Keep), None));
        // A faster car 20 m behind in our lane, gaining 20 m/s: (20 - 5) / 20 = 0.75 s.
        let (applied, _) = run(car_at(4, s - 20.0, 0.0, 60.0));
        assert!(
            matches!(applied.reason.hazard, Some(Hazard::Closing { id: 4, ttc_s }) if (ttc_s - 0.75).abs() < 0.02),
            "{applied:?}"
        );
        // The nearest car is reported ahead of the soonest one.
        let mut a = arbiter();
        let cars = [car_at(3, s + 30.0, 0.5, 10.0), car_at(8, s + 3.0, 4.0, 40.0)];
        let applied = a.decide(T0, &ego, &cars, track());
        assert!(matches!(applied.reason.hazard, Some(Hazard::Near { id: 8, .. })), "{applied:?}");
    }

    #[test]
    fn the_override_ignores_the_dwell_time() {
        let mut a = arbiter();
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        assert_eq!(a.decide(T0, &ego, &[], track()).decision.mode, Mode::Fd);
        // 10 ms into FD's dwell, a car cuts in 5 m ahead.
        let applied = a.decide(T0 + 10 * MS, &ego, &[car_at(2, s + 5.0, 1.0, 40.0)], track());
        assert_eq!((applied.decision.mode, applied.reason.held), (Mode::Sa, false));
        assert!(applied.reason.hazard.is_some());
    }

    #[test]
    fn the_dwell_time_stops_mode_chattering() {
        let mut a = arbiter();
        let ego = ego_at(straight_s(), 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        assert_eq!(a.decide(T0, &ego, &[], track()).decision, fd(SpeedCommand::Keep));
        // SA asked for half a second into FD: held, but the speed command goes through.
        let t = T0 + 500 * MS;
        a.offer(t, &answer(2, 2, t, Mode::Sa, SpeedCommand::Dec)).expect("fresh");
        let applied = a.decide(t, &ego, &[], track());
        assert_eq!((applied.decision, applied.reason.held), (fd(SpeedCommand::Dec), true));
        let applied = a.decide(T0 + S - 1, &ego, &[], track());
        assert_eq!((applied.decision.mode, applied.reason.held), (Mode::Fd, true));
        // One dwell after FD began: SA.
        let applied = a.decide(T0 + S, &ego, &[], track());
        assert_eq!((applied.decision, applied.reason.held), (sa(SpeedCommand::Dec), false));
        // FD asked right away: held in SA until SA has dwelt a second.
        let t = T0 + S + 200 * MS;
        a.offer(t, &answer(3, 3, t, Mode::Fd, SpeedCommand::Acc)).expect("fresh");
        let applied = a.decide(t, &ego, &[], track());
        assert_eq!((applied.decision, applied.reason.held), (sa(SpeedCommand::Acc), true));
        assert_eq!(a.decide(T0 + 2 * S, &ego, &[], track()).decision, fd(SpeedCommand::Acc));
        // Without hysteresis the switch is immediate.
        let mut b = Arbiter::new(ArbiterConfig { min_dwell_ns: 0, ..ArbiterConfig::default() }).expect("valid");
        b.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        b.decide(T0, &ego, &[], track());
        b.offer(T0 + MS, &answer(2, 2, T0 + MS, Mode::Sa, SpeedCommand::Keep)).expect("fresh");
        assert_eq!(b.decide(T0 + MS, &ego, &[], track()).decision.mode, Mode::Sa);
    }

    #[test]
    fn sa_outlasts_a_long_override_by_the_dwell_time() {
        let mut a = arbiter();
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        let near = [car_at(1, s + 5.0, 0.0, 40.0)];
        // The override holds for 2 s, twice the dwell time.
        for k in 0..=200 {
            assert_eq!(a.decide(T0 + k * 10 * MS, &ego, &near, track()).decision.mode, Mode::Sa);
        }
        // It ends at T0 + 2.01 s; SA stays for a dwell after its last tick (T0 + 2 s), not after it began.
        let t_last = T0 + 2 * S;
        let applied = a.decide(t_last + 10 * MS, &ego, &[], track());
        assert_eq!((applied.decision.mode, applied.reason.hazard, applied.reason.held), (Mode::Sa, None, true));
        let applied = a.decide(t_last + S - 1, &ego, &[], track());
        assert_eq!((applied.decision.mode, applied.reason.held), (Mode::Sa, true));
        let applied = a.decide(t_last + S, &ego, &[], track());
        assert_eq!((applied.decision, applied.reason.held), (fd(SpeedCommand::Keep), false));
        assert_eq!(a.counters().overrides, 1);
    }

    #[test]
    fn overrides_count_episodes() {
        let mut a = arbiter();
        let s = straight_s();
        let ego = ego_at(s, 0.0, 40.0);
        let near = [car_at(1, s + 5.0, 0.0, 40.0)];
        for k in 0..10 {
            a.decide(T0 + k * 10 * MS, &ego, &near, track());
        }
        assert_eq!(a.counters().overrides, 1);
        a.decide(T0 + 100 * MS, &ego, &[], track());
        a.decide(T0 + 110 * MS, &ego, &near, track());
        assert_eq!(a.counters().overrides, 2);
    }

    #[test]
    fn arbiter_config_rejects_what_cannot_work() {
        assert_eq!(ArbiterConfig::default().validate(), Ok(()));
        let bad = |f: fn(&mut ArbiterConfig)| {
            let mut c = ArbiterConfig::default();
            f(&mut c);
            Arbiter::new(c).err()
        };
        assert_eq!(bad(|c| c.max_age_ns = 0), Some(ConfigError::NotPositive("arbiter.max_age_ns", 0.0)));
        assert_eq!(bad(|c| c.hold_ns = 0), Some(ConfigError::NotPositive("arbiter.hold_ns", 0.0)));
        assert!(matches!(bad(|c| c.safety.ttc_s = -1.0), Some(ConfigError::Negative("safety.ttc_s", _))));
        assert!(matches!(
            bad(|c| c.safety.distance_m = f64::INFINITY),
            Some(ConfigError::Negative("safety.distance_m", _))
        ));
        assert!(matches!(bad(|c| c.safety.range_m = 0.0), Some(ConfigError::NotPositive("safety.range_m", _))));
        assert!(matches!(bad(|c| c.rules.dense_count = MAX_OBSTACLES + 1), Some(ConfigError::Count(..))));
        assert_eq!(bad(|c| c.min_dwell_ns = 0), None, "no hysteresis is allowed");
    }

    #[test]
    fn non_finite_inputs_do_not_panic() {
        let mut a = arbiter();
        let mut ego = ego_at(straight_s(), 0.0, 40.0);
        ego.pose.x = f64::NAN;
        ego.speed = f64::INFINITY;
        let mut car = car_at(1, straight_s() + 5.0, 0.0, 40.0);
        car.velocity.x = f64::NAN;
        a.offer(T0, &answer(1, 1, T0, Mode::Fd, SpeedCommand::Keep)).expect("fresh");
        let applied = a.decide(T0, &ego, std::slice::from_ref(&car), track());
        assert_eq!((applied.decision, applied.reason.hazard), (fd(SpeedCommand::Keep), None));
        let ego = ego_at(straight_s(), 0.0, 40.0);
        car.pose.y = f64::INFINITY;
        let applied = a.decide(T0 + S, &ego, &[car], track());
        assert_eq!((applied.decision, applied.reason.hazard), (fd(SpeedCommand::Keep), None));
        let mut r = RuleSwitcher::new(RuleConfig::default()).expect("valid");
        let mut ego = ego;
        ego.pose.y = f64::NAN;
        let _ = r.decide(&ego, &[], track());
    }

    #[derive(Debug, Clone)]
    enum Op {
        Offer { seq: u64, scene_seq: u64, source: usize, stamp_back_ms: i64, latency_ms: f64, sa: bool, speed: usize },
        Tick { advance_ms: u64, cars: Vec<(f64, f64, f64)> },
    }

    fn op() -> impl Strategy<Value = Op> {
        let latency = prop_oneof![Just(0.0), 0.0..3000.0f64, Just(-1.0), Just(f64::NAN)];
        prop_oneof![
            (0..12u64, 0..12u64, 0..DecisionSource::ALL.len(), -3000..3000i64, latency, any::<bool>(), 0..3usize)
                .prop_map(|(seq, scene_seq, source, stamp_back_ms, latency_ms, sa, speed)| Op::Offer {
                    seq,
                    scene_seq,
                    source,
                    stamp_back_ms,
                    latency_ms,
                    sa,
                    speed
                }),
            (0..4000u64, prop::collection::vec((-30.0..120.0f64, -5.0..5.0f64, 0.0..70.0f64), 0..4))
                .prop_map(|(advance_ms, cars)| Op::Tick { advance_ms, cars }),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        /// Any sequence of offers and ticks: nothing panics, a decision in force never has a lower seq
        /// (per source) or scene than one applied before, every offer is counted once, and the override
        /// always means SA.
        #[test]
        fn arbitrary_sequences_never_apply_an_older_decision(ops in prop::collection::vec(op(), 1..60)) {
            let mut a = arbiter();
            let s = straight_s();
            let ego = ego_at(s, 0.0, 40.0);
            let mut now = T0;
            let mut offers = 0u64;
            let mut max_applied = [None; DecisionSource::ALL.len()];
            let mut max_scene: Option<u64> = None;
            let mut accepted: [Option<u64>; DecisionSource::ALL.len()] = [None; DecisionSource::ALL.len()];
            for op in ops {
                match op {
                    Op::Offer { seq, scene_seq, source, stamp_back_ms, latency_ms, sa, speed } => {
                        let mut d = answer(
                            seq,
                            scene_seq,
                            now.saturating_add_signed(-stamp_back_ms * MS as i64),
                            if sa { Mode::Sa } else { Mode::Fd },
                            SpeedCommand::ALL[speed],
                        );
                        d.source = DecisionSource::ALL[source];
                        d.latency_ms = latency_ms;
                        offers += 1;
                        if a.offer(now, &d).is_ok() {
                            let i = source_index(d.source);
                            prop_assert!(accepted[i].is_none_or(|last| seq > last));
                            accepted[i] = Some(seq);
                        }
                    }
                    Op::Tick { advance_ms, cars } => {
                        now += advance_ms * MS;
                        let cars: Vec<Obstacle> =
                            cars.iter().enumerate().map(|(i, &(gap, d, v))| car_at(i as u64, s + gap, d, v)).collect();
                        let applied = a.decide(now, &ego, &cars, track());
                        if applied.reason.hazard.is_some() {
                            prop_assert_eq!(applied.decision.mode, Mode::Sa);
                            prop_assert_ne!(applied.decision.speed, SpeedCommand::Acc);
                        }
                        if let Basis::Switcher { source, seq, scene_seq } = applied.reason.basis {
                            let i = source_index(source);
                            prop_assert!(max_applied[i].is_none_or(|m| seq >= m), "seq {} after {:?}", seq, max_applied[i]);
                            prop_assert!(max_scene.is_none_or(|m| scene_seq >= m), "scene {} after {:?}", scene_seq, max_scene);
                            max_applied[i] = Some(seq);
                            max_scene = Some(scene_seq);
                        }
                    }
                }
            }
            let c = a.counters();
            prop_assert_eq!(c.applied + c.dropped.total(), offers);
        }
    }
}
