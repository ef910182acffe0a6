//! Message types: what the planner, the switcher, the simulator and the
//! external peers (CARLA bridge, highway-env) say to each other.
//!
//! Plain data with serde derives and nothing else: field names are the wire
//! names, so renaming a field is a schema change. Every struct denies
//! unknown fields so that a peer on a different schema fails loudly rather
//! than having a field silently dropped. Units are SI, angles are radians,
//! and stamps are `stamp_ns: u64` nanoseconds on the sender's clock (sim
//! time from 0, or Unix time).
//!
//! Each type implements [`Validate`]; the rules are stated on the fields and
//! the limits are the consts of [`crate::validate`].

use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::validate::{
    CONVEXITY_EPS, MAX_ACCEL, MAX_COORD, MAX_CURVATURE, MAX_FOOTPRINT_DIM, MAX_HORIZON_S, MAX_JERK, MAX_LATENCY_MS,
    MAX_LATERAL_OFFSET, MAX_OBSTACLES, MAX_POLYGON_COORD, MAX_POLYGON_VERTICES, MAX_SOLVE_US, MAX_SPEED,
    MAX_STATUS_ENTRIES, MAX_STEERING_ANGLE, MAX_STEERING_RATE, MAX_TEXT_LEN, MAX_TRACK_LENGTH, MAX_TRACK_WIDTH,
    MAX_TRAJECTORY_POINTS, MAX_YAW, MAX_YAW_RATE, MIN_POLYGON_VERTICES, Reason, Validate, ValidationError, identifier,
    in_range, length, positive, stamp, symmetric,
};

// ---------------------------------------------------------------------------
// Small enums
// ---------------------------------------------------------------------------

/// A string that names no variant of a wire enum.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown {type_name} {value:?} (expected one of {expected:?})")]
pub struct ParseEnumError {
    /// The enum that was being parsed, for example `"Mode"`.
    pub type_name: &'static str,
    /// The rejected input.
    pub value: String,
    /// The accepted spellings.
    pub expected: &'static [&'static str],
}

/// Defines a fieldless wire enum whose serde name, `as_str`, `Display` and
/// `FromStr` all come from one table, so they cannot drift apart.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident => $text:tt ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(
            Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
        )]
        pub enum $name {
            $( $(#[$vmeta])* #[serde(rename = $text)] $variant, )+
        }

        impl $name {
            /// Every variant, in declaration order.
            pub const ALL: &'static [Self] = &[$(Self::$variant),+];

            const NAMES: &'static [&'static str] = &[$($text),+];

            /// The wire spelling.
            #[must_use]
            pub const fn as_str(self) -> &'static str {
                match self {
                    $(Self::$variant => $text,)+
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl FromStr for $name {
            type Err = ParseEnumError;

            /// Parses the wire spelling (exact, case-sensitive).
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($text => Ok(Self::$variant),)+
                    _ => Err(ParseEnumError {
                        type_name: stringify!($name),
                        value: s.to_owned(),
                        expected: Self::NAMES,
                    }),
                }
            }
        }

        impl Validate for $name {
            /// Every variant is valid.
            fn validate(&self) -> Result<(), ValidationError> {
                Ok(())
            }
        }
    };
}

wire_enum! {
    /// Planner mode of the hybrid planner.
    Mode {
        /// Fast driving: point-mass model, quick solves, for open road.
        Fd => "fd",
        /// Shape-aware: full footprint collision checks, for dense traffic.
        Sa => "sa",
    }
}

wire_enum! {
    /// Speed change recommended by the mode switcher, relative to the
    /// current reference speed.
    SpeedCommand {
        /// Raise the reference speed.
        Acc => "acc",
        /// Keep the reference speed.
        Keep => "keep",
        /// Lower the reference speed.
        Dec => "dec",
    }
}

wire_enum! {
    /// Where a [`ModeDecision`] came from.
    DecisionSource {
        /// The language model answered.
        Llm => "llm",
        /// Retrieved from the decision memory (RAG) without a model call.
        Rag => "rag",
        /// A hand-written rule.
        Rule => "rule",
        /// The safe default after a timeout or an unusable answer.
        Fallback => "fallback",
        /// A uniformly random command: the baseline any policy must beat.
        Random => "random",
        /// The one command the switcher is configured to answer: a fixed choice a switch must beat.
        Fixed => "fixed",
    }
}

wire_enum! {
    /// Why a [`SceneSnapshot`] was sent to the switcher.
    Trigger {
        /// The regular decision period elapsed.
        Periodic => "periodic",
        /// An obstacle not seen before came into range.
        NewObstacle => "new_obstacle",
        /// The fast-driving mode found no feasible solution.
        FdInfeasible => "fd_infeasible",
        /// An operator asked for a decision.
        Manual => "manual",
    }
}

wire_enum! {
    /// Shape of the track segment the ego is on.
    SegmentKind {
        /// Straight (curvature near zero).
        Straight => "straight",
        /// Curving left (positive curvature).
        LeftCurve => "left_curve",
        /// Curving right (negative curvature).
        RightCurve => "right_curve",
    }
}

// ---------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------

/// A planar pose in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose2 {
    /// East / map x, in m; |x| <= [`MAX_COORD`].
    pub x: f64,
    /// North / map y, in m; |y| <= [`MAX_COORD`].
    pub y: f64,
    /// Heading from the x axis, counter-clockwise, in rad; need not be
    /// wrapped but |yaw| <= [`MAX_YAW`].
    pub yaw: f64,
}

impl Validate for Pose2 {
    fn validate(&self) -> Result<(), ValidationError> {
        symmetric("x", self.x, MAX_COORD)?;
        symmetric("y", self.y, MAX_COORD)?;
        symmetric("yaw", self.yaw, MAX_YAW)
    }
}

/// A planar vector; its frame and unit are given where it is used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vec2 {
    /// x component.
    pub x: f64,
    /// y component.
    pub y: f64,
}

impl Vec2 {
    /// The vector `(x, y)`.
    #[must_use]
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
}

impl Validate for Vec2 {
    /// Generic check (finite, |x|, |y| <= [`MAX_COORD`]); containers apply
    /// their tighter bounds (velocities, footprint vertices) themselves.
    fn validate(&self) -> Result<(), ValidationError> {
        symmetric("x", self.x, MAX_COORD)?;
        symmetric("y", self.y, MAX_COORD)
    }
}

/// The outline of a vehicle or obstacle, in its own frame (origin at its
/// pose, x along its yaw, y to its left).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Footprint {
    /// A rectangle centred on the pose.
    Box {
        /// Extent along x (yaw), in m; in (0, [`MAX_FOOTPRINT_DIM`]].
        length: f64,
        /// Extent along y, in m; in (0, [`MAX_FOOTPRINT_DIM`]].
        width: f64,
    },
    /// A convex polygon.
    Polygon {
        /// Vertices in m, counter-clockwise, [`MIN_POLYGON_VERTICES`]..=
        /// [`MAX_POLYGON_VERTICES`] of them, each coordinate within
        /// ±[`MAX_POLYGON_COORD`]; no two consecutive vertices equal.
        vertices: Vec<Vec2>,
    },
}

impl Footprint {
    /// The outline's vertices in the vehicle frame, counter-clockwise, in m.
    /// A box gives its four corners starting front-right.
    #[must_use]
    pub fn vertices(&self) -> Vec<Vec2> {
        match self {
            Self::Box { length, width } => {
                let (hl, hw) = (0.5 * length, 0.5 * width);
                vec![Vec2::new(hl, -hw), Vec2::new(hl, hw), Vec2::new(-hl, hw), Vec2::new(-hl, -hw)]
            }
            Self::Polygon { vertices } => vertices.clone(),
        }
    }

    /// Radius of the smallest circle about the pose origin that contains
    /// the outline, in m (0 for a polygon without vertices).
    #[must_use]
    pub fn bounding_radius(&self) -> f64 {
        match self {
            Self::Box { length, width } => (0.5 * length).hypot(0.5 * width),
            Self::Polygon { vertices } => vertices.iter().map(|v| v.x.hypot(v.y)).fold(0.0, f64::max),
        }
    }
}

impl Validate for Footprint {
    fn validate(&self) -> Result<(), ValidationError> {
        match self {
            Self::Box { length, width } => {
                positive("length", *length, MAX_FOOTPRINT_DIM)?;
                positive("width", *width, MAX_FOOTPRINT_DIM)
            }
            Self::Polygon { vertices } => validate_polygon(vertices),
        }
    }
}

/// Checks a polygon footprint: vertex count, vertex bounds, no zero-length
/// edge, positive (counter-clockwise) area, no right turn beyond
/// [`CONVEXITY_EPS`], and a total turning of one full circle (which rules
/// out star polygons such as a pentagram, whose turns are all left).
fn validate_polygon(vertices: &[Vec2]) -> Result<(), ValidationError> {
    const FIELD: &str = "vertices";
    let n = vertices.len();
    length(FIELD, n, MIN_POLYGON_VERTICES, MAX_POLYGON_VERTICES)?;
    for (i, v) in vertices.iter().enumerate() {
        symmetric("x", v.x, MAX_POLYGON_COORD).map_err(|e| e.within_index(FIELD, i))?;
        symmetric("y", v.y, MAX_POLYGON_COORD).map_err(|e| e.within_index(FIELD, i))?;
    }
    // Pairs (i, i+1) around the ring; the later index of a repeated vertex
    // is reported (the last one for the wrap-around pair).
    for i in 0..n {
        let j = (i + 1) % n;
        if vertices[i] == vertices[j] {
            let at = if j == 0 { i } else { j };
            return Err(ValidationError::new("", Reason::Duplicate).within_index(FIELD, at));
        }
    }
    // Shoelace: twice the signed area, positive when counter-clockwise.
    let twice_area: f64 = (0..n)
        .map(|i| {
            let (a, b) = (vertices[i], vertices[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum();
    if twice_area.is_nan() || twice_area <= 0.0 {
        return Err(ValidationError::new(FIELD, Reason::NotConvex));
    }
    let mut turning = 0.0;
    for i in 0..n {
        let prev = vertices[(i + n - 1) % n];
        let cur = vertices[i];
        let next = vertices[(i + 1) % n];
        let (ax, ay) = (cur.x - prev.x, cur.y - prev.y);
        let (bx, by) = (next.x - cur.x, next.y - cur.y);
        let cross = ax * by - ay * bx;
        if cross.is_nan() || cross < -CONVEXITY_EPS {
            return Err(ValidationError::new("", Reason::NotConvex).within_index(FIELD, i));
        }
        // Clamped so a near-collinear reversal counts as +π, not -π.
        turning += cross.max(0.0).atan2(ax * bx + ay * by);
    }
    // A simple convex polygon turns 2π in total; a star turns 4π or more.
    if turning.is_nan() || turning > 3.0 * PI {
        return Err(ValidationError::new(FIELD, Reason::NotConvex));
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Ego and obstacles
// ---------------------------------------------------------------------------

/// The ego vehicle's measured state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoState {
    /// Measurement time, in ns on the sender's clock.
    pub stamp_ns: u64,
    /// Pose of the vehicle reference point, world frame.
    pub pose: Pose2,
    /// Speed along the heading, in m/s; may be slightly negative (rolling
    /// back); |speed| <= [`MAX_SPEED`].
    pub speed: f64,
    /// Yaw rate, in rad/s, counter-clockwise positive; |·| <= [`MAX_YAW_RATE`].
    pub yaw_rate: f64,
    /// Longitudinal acceleration, in m/s²; |·| <= [`MAX_ACCEL`].
    pub accel: f64,
    /// Front-wheel steering angle, in rad, left positive;
    /// |·| <= [`MAX_STEERING_ANGLE`].
    pub steer_angle: f64,
}

impl Validate for EgoState {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        self.pose.validate().map_err(|e| e.within("pose"))?;
        symmetric("speed", self.speed, MAX_SPEED)?;
        symmetric("yaw_rate", self.yaw_rate, MAX_YAW_RATE)?;
        symmetric("accel", self.accel, MAX_ACCEL)?;
        symmetric("steer_angle", self.steer_angle, MAX_STEERING_ANGLE)
    }
}

/// One tracked obstacle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Obstacle {
    /// Track id, stable across messages; unique within a list.
    pub id: u64,
    /// Time of the observation, in ns on the sender's clock.
    pub stamp_ns: u64,
    /// Pose of the obstacle's footprint origin, world frame.
    pub pose: Pose2,
    /// Velocity in the world frame, in m/s; each component within
    /// ±[`MAX_SPEED`].
    pub velocity: Vec2,
    /// Outline in the obstacle's frame.
    pub footprint: Footprint,
}

impl Validate for Obstacle {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        self.pose.validate().map_err(|e| e.within("pose"))?;
        symmetric("x", self.velocity.x, MAX_SPEED).map_err(|e| e.within("velocity"))?;
        symmetric("y", self.velocity.y, MAX_SPEED).map_err(|e| e.within("velocity"))?;
        self.footprint.validate().map_err(|e| e.within("footprint"))
    }
}

/// Validates a list of obstacles under the field name `field`: the cap
/// [`MAX_OBSTACLES`], each obstacle, and unique ids (the second occurrence
/// is reported as `field[i].id`).
fn validate_obstacles(field: &str, obstacles: &[Obstacle]) -> Result<(), ValidationError> {
    length(field, obstacles.len(), 0, MAX_OBSTACLES)?;
    for (i, o) in obstacles.iter().enumerate() {
        o.validate().map_err(|e| e.within_index(field, i))?;
    }
    // Sort a stack copy of the ids: O(n log n) and no allocation.
    let mut ids = [0_u64; MAX_OBSTACLES];
    let ids = &mut ids[..obstacles.len()];
    for (slot, o) in ids.iter_mut().zip(obstacles) {
        *slot = o.id;
    }
    ids.sort_unstable();
    if let Some(dup) = ids.windows(2).find(|w| w[0] == w[1]).map(|w| w[0]) {
        let second = obstacles.iter().enumerate().filter(|(_, o)| o.id == dup).nth(1).map_or(0, |(i, _)| i);
        return Err(ValidationError::new("id", Reason::Duplicate).within_index(field, second));
    }
    Ok(())
}

/// All obstacles currently tracked around the ego.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleList {
    /// Time of the list, in ns on the sender's clock.
    pub stamp_ns: u64,
    /// At most [`MAX_OBSTACLES`], ids unique.
    pub obstacles: Vec<Obstacle>,
}

impl Validate for ObstacleList {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        validate_obstacles("obstacles", &self.obstacles)
    }
}

// ---------------------------------------------------------------------------
// Switcher input and output
// ---------------------------------------------------------------------------

/// Where the ego is on the track, in Frenet terms, and what lies ahead.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackContext {
    /// Arc length along the centre line, in m; in [0, `track_length`].
    pub s: f64,
    /// Lateral offset from the centre line, in m, left positive;
    /// |d| <= [`MAX_LATERAL_OFFSET`].
    pub d: f64,
    /// Length of the centre line, in m; in (0, [`MAX_TRACK_LENGTH`]].
    pub track_length: f64,
    /// Shape of the current segment.
    pub segment: SegmentKind,
    /// Signed curvature of largest magnitude within the preview, in 1/m,
    /// left positive; |·| <= [`MAX_CURVATURE`].
    pub curvature_ahead: f64,
    /// Preview distance, in m; in [0, [`MAX_TRACK_LENGTH`]].
    pub preview_m: f64,
    /// Drivable width left of the centre line, in m; in [0, [`MAX_TRACK_WIDTH`]].
    pub width_left: f64,
    /// Drivable width right of the centre line, in m; in [0, [`MAX_TRACK_WIDTH`]].
    pub width_right: f64,
}

impl Validate for TrackContext {
    fn validate(&self) -> Result<(), ValidationError> {
        positive("track_length", self.track_length, MAX_TRACK_LENGTH)?;
        in_range("s", self.s, 0.0, self.track_length)?;
        symmetric("d", self.d, MAX_LATERAL_OFFSET)?;
        symmetric("curvature_ahead", self.curvature_ahead, MAX_CURVATURE)?;
        in_range("preview_m", self.preview_m, 0.0, MAX_TRACK_LENGTH)?;
        in_range("width_left", self.width_left, 0.0, MAX_TRACK_WIDTH)?;
        in_range("width_right", self.width_right, 0.0, MAX_TRACK_WIDTH)
    }
}

/// Everything the mode switcher needs for one decision, sent by the
/// planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSnapshot {
    /// Sequence number, increasing per vehicle; echoed as
    /// [`ModeDecision::scene_seq`].
    pub seq: u64,
    /// Snapshot time, in ns on the planner's clock.
    pub stamp_ns: u64,
    /// Vehicle id; an identifier (see [`crate::validate::is_identifier`]).
    pub vehicle: String,
    /// Why the snapshot was sent.
    pub trigger: Trigger,
    /// Ego state at `stamp_ns`.
    pub ego: EgoState,
    /// Obstacles; at most [`MAX_OBSTACLES`], ids unique.
    pub obstacles: Vec<Obstacle>,
    /// Track position and preview.
    pub track: TrackContext,
    /// Mode the planner is in.
    pub current_mode: Mode,
    /// Speed command in force.
    pub current_speed: SpeedCommand,
    /// Reference speed, in m/s; in [0, [`MAX_SPEED`]].
    pub reference_speed: f64,
}

impl Validate for SceneSnapshot {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        identifier("vehicle", &self.vehicle)?;
        self.ego.validate().map_err(|e| e.within("ego"))?;
        validate_obstacles("obstacles", &self.obstacles)?;
        self.track.validate().map_err(|e| e.within("track"))?;
        in_range("reference_speed", self.reference_speed, 0.0, MAX_SPEED)
    }
}

/// The mode switcher's answer to a [`SceneSnapshot`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeDecision {
    /// Sequence number of this decision, increasing per switcher.
    pub seq: u64,
    /// [`SceneSnapshot::seq`] of the scene this answers.
    pub scene_seq: u64,
    /// Decision time, in ns on the switcher's clock.
    pub stamp_ns: u64,
    /// Mode to switch to (or stay in).
    pub mode: Mode,
    /// Speed change to apply.
    pub speed: SpeedCommand,
    /// Where the decision came from.
    pub source: DecisionSource,
    /// Time from receiving the scene to sending this, in ms;
    /// in [0, [`MAX_LATENCY_MS`]].
    pub latency_ms: f64,
    /// Free-text explanation for logs; at most [`MAX_TEXT_LEN`] bytes.
    pub reasoning: String,
}

impl Validate for ModeDecision {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        in_range("latency_ms", self.latency_ms, 0.0, MAX_LATENCY_MS)?;
        length("reasoning", self.reasoning.len(), 0, MAX_TEXT_LEN)
    }
}

// ---------------------------------------------------------------------------
// Actuation
// ---------------------------------------------------------------------------

/// Normalised pedal and steering command (CARLA style).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlCommand {
    /// Command time, in ns on the sender's clock.
    pub stamp_ns: u64,
    /// Throttle, dimensionless in [0, 1].
    pub throttle: f64,
    /// Steering, dimensionless in [-1, 1], positive left.
    pub steer: f64,
    /// Brake, dimensionless in [0, 1].
    pub brake: f64,
}

impl ControlCommand {
    /// No throttle, no brake, wheels straight: the vehicle rolls freely.
    #[must_use]
    pub const fn coast(stamp_ns: u64) -> Self {
        Self { stamp_ns, throttle: 0.0, steer: 0.0, brake: 0.0 }
    }
}

impl Validate for ControlCommand {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        in_range("throttle", self.throttle, 0.0, 1.0)?;
        in_range("steer", self.steer, -1.0, 1.0)?;
        in_range("brake", self.brake, 0.0, 1.0)
    }
}

/// Ackermann drive command (as ROS `ackermann_msgs/AckermannDrive`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AckermannCommand {
    /// Command time, in ns on the sender's clock.
    pub stamp_ns: u64,
    /// Front-wheel steering angle, in rad, left positive;
    /// |·| <= [`MAX_STEERING_ANGLE`].
    pub steering_angle: f64,
    /// Steering angle velocity, in rad/s (0: as fast as possible);
    /// |·| <= [`MAX_STEERING_RATE`].
    pub steering_angle_velocity: f64,
    /// Speed, in m/s, negative in reverse; |·| <= [`MAX_SPEED`].
    pub speed: f64,
    /// Acceleration, in m/s²; |·| <= [`MAX_ACCEL`].
    pub acceleration: f64,
    /// Jerk, in m/s³; |·| <= [`MAX_JERK`].
    pub jerk: f64,
}

impl Validate for AckermannCommand {
    fn validate(&self) -> Result<(), ValidationError> {
        stamp("stamp_ns", self.stamp_ns)?;
        symmetric("steering_angle", self.steering_angle, MAX_STEERING_ANGLE)?;
        symmetric("steering_angle_velocity", self.steering_angle_velocity, MAX_STEERING_RATE)?;
        symmetric("speed", self.speed, MAX_SPEED)?;
        symmetric("acceleration", self.acceleration, MAX_ACCEL)?;
        symmetric("jerk", self.jerk, MAX_JERK)
    }
}

// ---------------------------------------------------------------------------
// Planner output
// ---------------------------------------------------------------------------

/// One sample of a planned trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryPoint {
    /// Time after the trajectory stamp, in s; in [0, [`MAX_HORIZON_S`]].
    pub t: f64,
    /// World x, in m; |x| <= [`MAX_COORD`].
    pub x: f64,
    /// World y, in m; |y| <= [`MAX_COORD`].
    pub y: f64,
    /// Heading, in rad; |yaw| <= [`MAX_YAW`].
    pub yaw: f64,
    /// Speed along the heading, in m/s; |v| <= [`MAX_SPEED`].
    pub v: f64,
}

impl Validate for TrajectoryPoint {
    fn validate(&self) -> Result<(), ValidationError> {
        in_range("t", self.t, 0.0, MAX_HORIZON_S)?;
        symmetric("x", self.x, MAX_COORD)?;
        symmetric("y", self.y, MAX_COORD)?;
        symmetric("yaw", self.yaw, MAX_YAW)?;
        symmetric("v", self.v, MAX_SPEED)
    }
}

/// A planned trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    /// Time origin of the points' `t`, in ns on the planner's clock.
    pub stamp_ns: u64,
    /// Mode that produced it.
    pub mode: Mode,
    /// 1..=[`MAX_TRAJECTORY_POINTS`] points, `t` strictly increasing.
    pub points: Vec<TrajectoryPoint>,
}

impl Validate for Trajectory {
    fn validate(&self) -> Result<(), ValidationError> {
        const FIELD: &str = "points";
        stamp("stamp_ns", self.stamp_ns)?;
        length(FIELD, self.points.len(), 1, MAX_TRAJECTORY_POINTS)?;
        let mut last_t = None;
        for (i, p) in self.points.iter().enumerate() {
            p.validate().map_err(|e| e.within_index(FIELD, i))?;
            if last_t.is_some_and(|t| p.t <= t) {
                return Err(ValidationError::new("t", Reason::NotIncreasing).within_index(FIELD, i));
            }
            last_t = Some(p.t);
        }
        Ok(())
    }
}

/// Planner health, published periodically.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerStatus {
    /// Report time, in ns on the planner's clock.
    pub stamp_ns: u64,
    /// Vehicle id; an identifier (see [`crate::validate::is_identifier`]).
    pub vehicle: String,
    /// Mode in force.
    pub mode: Mode,
    /// Speed command in force.
    pub speed: SpeedCommand,
    /// Control ticks since start.
    pub ticks: u64,
    /// Ticks that overran their deadline.
    pub deadline_misses: u64,
    /// Duration of the last solve, in µs; in [0, [`MAX_SOLVE_US`]].
    pub last_solve_us: f64,
    /// Whether the last solve found a feasible trajectory.
    pub feasible: bool,
    /// Ticks that used the fallback trajectory.
    pub fallbacks: u64,
    /// Mode decisions applied.
    pub decisions_applied: u64,
    /// Mode decisions dropped (stale, out of order, invalid).
    pub decisions_dropped: u64,
    /// What the decision in force rests on, an identifier: `switcher_<source>` for a fresh switcher
    /// decision, `rules` (no switcher has answered yet), `no_answer` (nor the local rules), `stale` (the last
    /// switcher decision expired).
    pub basis: String,
    /// Input messages rejected, by reason code (for example
    /// [`crate::DecodeError::code`]); at most [`MAX_STATUS_ENTRIES`]
    /// entries, each key an identifier.
    pub rejected: BTreeMap<String, u64>,
}

impl Validate for PlannerStatus {
    fn validate(&self) -> Result<(), ValidationError> {
        const FIELD: &str = "rejected";
        stamp("stamp_ns", self.stamp_ns)?;
        identifier("vehicle", &self.vehicle)?;
        identifier("basis", &self.basis)?;
        in_range("last_solve_us", self.last_solve_us, 0.0, MAX_SOLVE_US)?;
        length(FIELD, self.rejected.len(), 0, MAX_STATUS_ENTRIES)?;
        for (i, key) in self.rejected.keys().enumerate() {
            // Keys are reported by position: an invalid key may be long.
            identifier("", key).map_err(|e| e.within_index(FIELD, i))?;
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::testutil as tu;
    use crate::validate::{MAX_ID_LEN, MAX_STAMP_NS};

    /// Asserts that `v` is rejected at `field` with the reason `code`.
    #[track_caller]
    fn rejects<T: Validate + fmt::Debug>(v: &T, field: &str, code: &str) {
        match v.validate() {
            Ok(()) => panic!("accepted, expected {field}: {code}: {v:?}"),
            Err(e) => assert_eq!((e.field.as_str(), e.reason.code()), (field, code), "{e}"),
        }
    }

    #[track_caller]
    fn accepts<T: Validate + fmt::Debug>(v: &T) {
        if let Err(e) = v.validate() {
            panic!("rejected: {e}: {v:?}");
        }
    }

    fn with_polygon(vertices: Vec<Vec2>) -> ObstacleList {
        let mut list = tu::obstacles();
        list.obstacles[1].footprint = Footprint::Polygon { vertices };
        list
    }

    fn v(x: f64, y: f64) -> Vec2 {
        Vec2::new(x, y)
    }

    #[test]
    fn samples_are_valid() {
        accepts(&tu::pose());
        accepts(&tu::ego());
        accepts(&tu::obstacle(1));
        accepts(&tu::obstacles());
        accepts(&tu::track());
        accepts(&tu::scene());
        accepts(&tu::decision());
        accepts(&tu::control());
        accepts(&tu::ackermann());
        accepts(&tu::trajectory());
        accepts(&tu::status());
        accepts(&Vec2::new(1.0, 2.0));
        accepts(&Mode::Sa);
    }

    #[test]
    fn every_float_must_be_finite() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut m = tu::ego();
            m.pose.x = bad;
            rejects(&m, "pose.x", "not_finite");
            let mut m = tu::ego();
            m.speed = bad;
            rejects(&m, "speed", "not_finite");
            let mut m = tu::control();
            m.brake = bad;
            rejects(&m, "brake", "not_finite");
            let mut m = tu::decision();
            m.latency_ms = bad;
            rejects(&m, "latency_ms", "not_finite");
            let mut m = tu::status();
            m.last_solve_us = bad;
            rejects(&m, "last_solve_us", "not_finite");
            let mut m = tu::scene();
            m.track.width_left = bad;
            rejects(&m, "track.width_left", "not_finite");
            let mut m = tu::obstacles();
            m.obstacles[0].footprint = Footprint::Box { length: 1.0, width: bad };
            rejects(&m, "obstacles[0].footprint.width", "not_finite");
            let mut vs = tu::square();
            vs[2].y = bad;
            rejects(&with_polygon(vs), "obstacles[1].footprint.vertices[2].y", "not_finite");
            rejects(&Vec2::new(bad, 0.0), "x", "not_finite");
        }
    }

    #[test]
    fn pose_bounds() {
        let mut p = tu::pose();
        p.x = MAX_COORD;
        p.y = -MAX_COORD;
        p.yaw = MAX_YAW;
        accepts(&p);
        p.yaw = -MAX_YAW;
        accepts(&p);
        rejects(&Pose2 { x: 1.01e7, ..p }, "x", "out_of_range");
        rejects(&Pose2 { y: -2e7, ..p }, "y", "out_of_range");
        rejects(&Pose2 { yaw: MAX_YAW + 1e-9, ..p }, "yaw", "out_of_range");
        rejects(&Pose2 { yaw: -13.0, ..p }, "yaw", "out_of_range");
        rejects(&Vec2::new(0.0, 1e8), "y", "out_of_range");
    }

    #[test]
    fn ego_bounds() {
        let e = tu::ego();
        accepts(&EgoState { speed: -0.3, ..e });
        accepts(&EgoState { speed: MAX_SPEED, ..e });
        rejects(&EgoState { speed: 150.5, ..e }, "speed", "out_of_range");
        rejects(&EgoState { speed: -151.0, ..e }, "speed", "out_of_range");
        rejects(&EgoState { yaw_rate: 10.5, ..e }, "yaw_rate", "out_of_range");
        rejects(&EgoState { accel: -101.0, ..e }, "accel", "out_of_range");
        rejects(&EgoState { steer_angle: 1.25, ..e }, "steer_angle", "out_of_range");
        let mut bad = e;
        bad.pose.yaw = 100.0;
        rejects(&bad, "pose.yaw", "out_of_range");
    }

    #[test]
    fn stamps_are_bounded_and_zero_is_allowed() {
        let over = MAX_STAMP_NS + 1;
        accepts(&EgoState { stamp_ns: 0, ..tu::ego() });
        accepts(&EgoState { stamp_ns: MAX_STAMP_NS, ..tu::ego() });
        rejects(&EgoState { stamp_ns: over, ..tu::ego() }, "stamp_ns", "stamp_out_of_range");
        rejects(&ObstacleList { stamp_ns: u64::MAX, ..tu::obstacles() }, "stamp_ns", "stamp_out_of_range");
        let mut l = tu::obstacles();
        l.obstacles[4].stamp_ns = over;
        rejects(&l, "obstacles[4].stamp_ns", "stamp_out_of_range");
        let mut s = tu::scene();
        s.stamp_ns = over;
        rejects(&s, "stamp_ns", "stamp_out_of_range");
        let mut s = tu::scene();
        s.ego.stamp_ns = over;
        rejects(&s, "ego.stamp_ns", "stamp_out_of_range");
        let mut d = tu::decision();
        d.stamp_ns = over;
        rejects(&d, "stamp_ns", "stamp_out_of_range");
        rejects(&ControlCommand::coast(over), "stamp_ns", "stamp_out_of_range");
        let mut a = tu::ackermann();
        a.stamp_ns = over;
        rejects(&a, "stamp_ns", "stamp_out_of_range");
        let mut t = tu::trajectory();
        t.stamp_ns = over;
        rejects(&t, "stamp_ns", "stamp_out_of_range");
        let mut st = tu::status();
        st.stamp_ns = over;
        rejects(&st, "stamp_ns", "stamp_out_of_range");
    }

    #[test]
    fn obstacle_velocity_bounds() {
        let mut l = tu::obstacles();
        l.obstacles[2].velocity.x = 151.0;
        rejects(&l, "obstacles[2].velocity.x", "out_of_range");
        let mut l = tu::obstacles();
        l.obstacles[2].velocity.y = -150.1;
        rejects(&l, "obstacles[2].velocity.y", "out_of_range");
        let mut l = tu::obstacles();
        l.obstacles[3].pose.x = 2e7;
        rejects(&l, "obstacles[3].pose.x", "out_of_range");
    }

    #[test]
    fn box_dimensions() {
        let b = |length, width| Footprint::Box { length, width };
        accepts(&b(MAX_FOOTPRINT_DIM, 1e-6));
        rejects(&b(0.0, 1.0), "length", "out_of_range");
        rejects(&b(-4.0, 1.0), "length", "out_of_range");
        rejects(&b(50.1, 1.0), "length", "out_of_range");
        rejects(&b(4.0, 0.0), "width", "out_of_range");
        rejects(&b(4.0, 60.0), "width", "out_of_range");
    }

    #[test]
    fn polygon_vertex_count() {
        rejects(&with_polygon(vec![v(0.0, 0.0), v(1.0, 0.0)]), "obstacles[1].footprint.vertices", "too_short");
        rejects(&with_polygon(Vec::new()), "obstacles[1].footprint.vertices", "too_short");
        let ngon = |n: usize| {
            (0..n)
                .map(|k| {
                    let a = 2.0 * PI * k as f64 / n as f64;
                    v(a.cos(), a.sin())
                })
                .collect::<Vec<_>>()
        };
        accepts(&with_polygon(ngon(3)));
        accepts(&with_polygon(ngon(MAX_POLYGON_VERTICES)));
        rejects(&with_polygon(ngon(MAX_POLYGON_VERTICES + 1)), "obstacles[1].footprint.vertices", "too_long");
    }

    #[test]
    fn polygon_vertex_bounds() {
        let mut vs = tu::square();
        vs[2].x = -(MAX_POLYGON_COORD + 1.0);
        let mut l = with_polygon(vs);
        l.obstacles.swap(1, 3);
        rejects(&l, "obstacles[3].footprint.vertices[2].x", "out_of_range");
    }

    #[test]
    fn polygon_must_be_counter_clockwise() {
        let mut cw = tu::square();
        cw.reverse();
        rejects(&with_polygon(cw), "obstacles[1].footprint.vertices", "not_convex");
        let tri_cw = vec![v(0.0, 0.0), v(0.0, 1.0), v(1.0, 0.0)];
        rejects(&Footprint::Polygon { vertices: tri_cw }, "vertices", "not_convex");
    }

    #[test]
    fn polygon_must_be_convex() {
        // A dart: CCW, positive area, a right turn at vertex 2.
        let dart = vec![v(0.0, 0.0), v(2.0, -1.0), v(1.0, 0.0), v(2.0, 1.0)];
        rejects(&with_polygon(dart), "obstacles[1].footprint.vertices[2]", "not_convex");
        // A right turn just beyond the tolerance.
        let dent = vec![v(0.0, 0.0), v(1.0, 0.0), v(2.0, 1e-6), v(3.0, 0.0), v(1.5, 2.0)];
        rejects(&Footprint::Polygon { vertices: dent }, "vertices[2]", "not_convex");
    }

    #[test]
    fn polygon_must_have_positive_area() {
        let flat = vec![v(0.0, 0.0), v(1.0, 0.0), v(2.0, 0.0)];
        rejects(&Footprint::Polygon { vertices: flat }, "vertices", "not_convex");
    }

    #[test]
    fn polygon_must_wind_once() {
        // Pentagram: every turn is left and the area is positive, but it
        // winds twice around its centre.
        let star = (0..5)
            .map(|k| {
                let a = 2.0 * PI * (2 * k) as f64 / 5.0;
                v(a.cos(), a.sin())
            })
            .collect::<Vec<_>>();
        rejects(&Footprint::Polygon { vertices: star }, "vertices", "not_convex");
    }

    #[test]
    fn polygon_rejects_repeated_vertices() {
        let mut vs = tu::square();
        vs.insert(2, vs[1]);
        rejects(&Footprint::Polygon { vertices: vs }, "vertices[2]", "duplicate");
        let mut vs = tu::square();
        vs.push(vs[0]);
        rejects(&Footprint::Polygon { vertices: vs }, "vertices[4]", "duplicate");
    }

    #[test]
    fn polygon_tolerates_collinear_and_rounding() {
        // A midpoint on an edge: zero cross product.
        let mut vs = tu::square();
        vs.insert(1, v(1.0, 0.0));
        accepts(&Footprint::Polygon { vertices: vs });
        // A vertex pushed inwards by far less than the tolerance.
        let vs = vec![v(0.0, 0.0), v(1.0, 0.0), v(2.0, 1e-12), v(3.0, 0.0), v(1.5, 2.0)];
        accepts(&Footprint::Polygon { vertices: vs });
    }

    #[test]
    fn box_vertices_are_a_valid_ccw_polygon() {
        let b = Footprint::Box { length: 4.0, width: 2.0 };
        let vs = b.vertices();
        assert_eq!(vs, vec![v(2.0, -1.0), v(2.0, 1.0), v(-2.0, 1.0), v(-2.0, -1.0)]);
        accepts(&Footprint::Polygon { vertices: vs });
        assert!((b.bounding_radius() - 5.0_f64.sqrt()).abs() < 1e-12);
        let p = Footprint::Polygon { vertices: vec![v(3.0, 0.0), v(0.0, 4.0), v(-1.0, 0.0)] };
        assert_eq!(p.bounding_radius(), 4.0);
        assert_eq!(p.vertices().len(), 3);
        assert_eq!(Footprint::Polygon { vertices: Vec::new() }.bounding_radius(), 0.0);
    }

    #[test]
    fn obstacle_list_cap() {
        let full = ObstacleList { stamp_ns: 0, obstacles: (0..MAX_OBSTACLES as u64).map(tu::obstacle).collect() };
        accepts(&full);
        let mut over = full;
        over.obstacles.push(tu::obstacle(MAX_OBSTACLES as u64));
        rejects(&over, "obstacles", "too_long");
        let mut s = tu::scene();
        s.obstacles = over.obstacles;
        rejects(&s, "obstacles", "too_long");
    }

    #[test]
    fn obstacle_ids_are_unique() {
        let mut l = tu::obstacles();
        l.obstacles[3].id = l.obstacles[1].id;
        rejects(&l, "obstacles[3].id", "duplicate");
        let mut s = tu::scene();
        s.obstacles[4].id = s.obstacles[0].id;
        rejects(&s, "obstacles[4].id", "duplicate");
        // Equal ids in different lists are fine.
        accepts(&tu::obstacles());
    }

    #[test]
    fn track_bounds() {
        let t = tu::track();
        accepts(&TrackContext { s: 0.0, ..t });
        accepts(&TrackContext { s: t.track_length, ..t });
        rejects(&TrackContext { s: 3500.5, ..t }, "s", "out_of_range");
        rejects(&TrackContext { s: -0.1, ..t }, "s", "out_of_range");
        rejects(&TrackContext { track_length: 0.0, s: 0.0, ..t }, "track_length", "out_of_range");
        rejects(&TrackContext { track_length: 1.1e6, ..t }, "track_length", "out_of_range");
        rejects(&TrackContext { d: 1001.0, ..t }, "d", "out_of_range");
        rejects(&TrackContext { curvature_ahead: -10.5, ..t }, "curvature_ahead", "out_of_range");
        rejects(&TrackContext { preview_m: -1.0, ..t }, "preview_m", "out_of_range");
        rejects(&TrackContext { preview_m: 2e6, ..t }, "preview_m", "out_of_range");
        rejects(&TrackContext { width_left: 101.0, ..t }, "width_left", "out_of_range");
        rejects(&TrackContext { width_right: -0.5, ..t }, "width_right", "out_of_range");
    }

    #[test]
    fn scene_fields() {
        for bad in ["", "a/b", "*", "ego car", &"x".repeat(MAX_ID_LEN + 1)] {
            let mut s = tu::scene();
            s.vehicle = bad.to_owned();
            rejects(&s, "vehicle", "bad_identifier");
        }
        let mut s = tu::scene();
        s.reference_speed = -1.0;
        rejects(&s, "reference_speed", "out_of_range");
        s.reference_speed = 151.0;
        rejects(&s, "reference_speed", "out_of_range");
        let mut s = tu::scene();
        s.track.s = 1e5;
        rejects(&s, "track.s", "out_of_range");
        let mut s = tu::scene();
        s.ego.pose.yaw = f64::NAN;
        rejects(&s, "ego.pose.yaw", "not_finite");
        let mut s = tu::scene();
        s.obstacles[1].footprint = Footprint::Polygon { vertices: vec![v(0.0, 0.0), v(0.0, 1.0), v(1.0, 0.0)] };
        rejects(&s, "obstacles[1].footprint.vertices", "not_convex");
    }

    #[test]
    fn decision_fields() {
        let d = tu::decision();
        accepts(&ModeDecision { latency_ms: 0.0, ..d.clone() });
        accepts(&ModeDecision { latency_ms: MAX_LATENCY_MS, ..d.clone() });
        rejects(&ModeDecision { latency_ms: -0.1, ..d.clone() }, "latency_ms", "out_of_range");
        rejects(&ModeDecision { latency_ms: 600_001.0, ..d.clone() }, "latency_ms", "out_of_range");
        accepts(&ModeDecision { reasoning: "a".repeat(MAX_TEXT_LEN), ..d.clone() });
        rejects(&ModeDecision { reasoning: "a".repeat(MAX_TEXT_LEN + 1), ..d.clone() }, "reasoning", "too_long");
        // The cap is in bytes, not characters.
        rejects(&ModeDecision { reasoning: "é".repeat(MAX_TEXT_LEN / 2 + 1), ..d }, "reasoning", "too_long");
    }

    #[test]
    fn control_ranges() {
        let c = tu::control();
        let coast = ControlCommand::coast(42);
        accepts(&coast);
        assert_eq!((coast.stamp_ns, coast.throttle, coast.steer, coast.brake), (42, 0.0, 0.0, 0.0));
        accepts(&ControlCommand { throttle: 1.0, steer: -1.0, brake: 1.0, ..c });
        for (m, field) in [
            (ControlCommand { throttle: -0.01, ..c }, "throttle"),
            (ControlCommand { throttle: 1.01, ..c }, "throttle"),
            (ControlCommand { steer: 1.01, ..c }, "steer"),
            (ControlCommand { steer: -1.5, ..c }, "steer"),
            (ControlCommand { brake: -0.2, ..c }, "brake"),
            (ControlCommand { brake: 2.0, ..c }, "brake"),
        ] {
            rejects(&m, field, "out_of_range");
        }
    }

    #[test]
    fn ackermann_ranges() {
        let a = tu::ackermann();
        accepts(&AckermannCommand { steering_angle: -MAX_STEERING_ANGLE, speed: -MAX_SPEED, ..a });
        for (m, field) in [
            (AckermannCommand { steering_angle: 1.21, ..a }, "steering_angle"),
            (AckermannCommand { steering_angle_velocity: -10.5, ..a }, "steering_angle_velocity"),
            (AckermannCommand { speed: 150.1, ..a }, "speed"),
            (AckermannCommand { acceleration: 100.5, ..a }, "acceleration"),
            (AckermannCommand { jerk: -1e4, ..a }, "jerk"),
        ] {
            rejects(&m, field, "out_of_range");
        }
    }

    #[test]
    fn trajectory_length() {
        let mut t = tu::trajectory();
        t.points.clear();
        rejects(&t, "points", "too_short");
        let point = |i: usize| TrajectoryPoint { t: i as f64 * 0.05, x: 0.0, y: 0.0, yaw: 0.0, v: 1.0 };
        t.points = (0..MAX_TRAJECTORY_POINTS).map(point).collect();
        accepts(&t);
        t.points.push(point(MAX_TRAJECTORY_POINTS));
        rejects(&t, "points", "too_long");
    }

    #[test]
    fn trajectory_times() {
        let mut t = tu::trajectory();
        t.points[3].t = t.points[2].t;
        rejects(&t, "points[3].t", "not_increasing");
        let mut t = tu::trajectory();
        t.points[5].t = 0.01;
        rejects(&t, "points[5].t", "not_increasing");
        let mut t = tu::trajectory();
        t.points[0].t = -0.1;
        rejects(&t, "points[0].t", "out_of_range");
        let mut t = tu::trajectory();
        let last = t.points.len() - 1;
        t.points[last].t = MAX_HORIZON_S;
        accepts(&t);
        t.points[last].t = MAX_HORIZON_S + 0.01;
        rejects(&t, &format!("points[{last}].t"), "out_of_range");
        // A single point at t = 0 is a valid (stop) trajectory.
        t.points.truncate(1);
        accepts(&t);
    }

    #[test]
    fn trajectory_point_bounds() {
        let p = tu::trajectory().points[0];
        rejects(&TrajectoryPoint { x: 1e8, ..p }, "x", "out_of_range");
        rejects(&TrajectoryPoint { y: -1e8, ..p }, "y", "out_of_range");
        rejects(&TrajectoryPoint { yaw: 13.0, ..p }, "yaw", "out_of_range");
        rejects(&TrajectoryPoint { v: 200.0, ..p }, "v", "out_of_range");
        let mut t = tu::trajectory();
        t.points[7].v = f64::NAN;
        rejects(&t, "points[7].v", "not_finite");
    }

    #[test]
    fn status_fields() {
        let mut s = tu::status();
        s.vehicle = "lap/ego".into();
        rejects(&s, "vehicle", "bad_identifier");
        let mut s = tu::status();
        s.last_solve_us = -1.0;
        rejects(&s, "last_solve_us", "out_of_range");
        s.last_solve_us = MAX_SOLVE_US * 2.0;
        rejects(&s, "last_solve_us", "out_of_range");
        let mut s = tu::status();
        s.rejected = (0..MAX_STATUS_ENTRIES).map(|i| (format!("r{i}"), 1)).collect();
        accepts(&s);
        s.rejected.insert("zzz".into(), 1);
        rejects(&s, "rejected", "too_long");
        for bad in ["", "has space", "a.b", &"k".repeat(MAX_ID_LEN + 1)] {
            let mut s = tu::status();
            s.rejected.insert(bad.to_owned(), 1);
            let index = s.rejected.keys().position(|k| k == bad).unwrap();
            rejects(&s, &format!("rejected[{index}]"), "bad_identifier");
        }
    }

    #[test]
    fn enum_strings_round_trip() {
        fn check<T>(all: &[T])
        where
            T: Copy + PartialEq + fmt::Debug + fmt::Display + FromStr<Err = ParseEnumError>,
            T: Serialize,
        {
            for &x in all {
                let s = x.to_string();
                assert_eq!(s.parse::<T>(), Ok(x));
                assert_eq!(serde_json::to_string(&x).unwrap(), format!("\"{s}\""));
            }
        }
        check(Mode::ALL);
        check(SpeedCommand::ALL);
        check(DecisionSource::ALL);
        check(Trigger::ALL);
        check(SegmentKind::ALL);
        assert_eq!(Mode::Fd.as_str(), "fd");
        assert_eq!(Mode::Sa.as_str(), "sa");
        assert_eq!(SpeedCommand::Acc.as_str(), "acc");
        assert_eq!(SpeedCommand::Keep.as_str(), "keep");
        assert_eq!(SpeedCommand::Dec.as_str(), "dec");
        assert_eq!(Trigger::FdInfeasible.as_str(), "fd_infeasible");
        assert_eq!(SegmentKind::RightCurve.as_str(), "right_curve");
    }

    #[test]
    fn enum_parse_errors() {
        let e = "FD".parse::<Mode>().unwrap_err();
        assert_eq!(e.type_name, "Mode");
        assert_eq!(e.value, "FD");
        assert_eq!(e.expected, &["fd", "sa"]);
        assert_eq!(e.to_string(), "unknown Mode \"FD\" (expected one of [\"fd\", \"sa\"])");
        assert!("accelerate".parse::<SpeedCommand>().is_err());
        assert!("".parse::<SpeedCommand>().is_err());
        assert!(serde_json::from_str::<Mode>("\"fast\"").is_err());
    }
}
