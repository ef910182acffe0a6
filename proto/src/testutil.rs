//! Test support: one valid sample of every message, and proptest strategies
//! that generate only valid messages.

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::f64::consts::PI;

use proptest::collection::{btree_map, vec};
use proptest::prelude::*;

use crate::msg::*;
use crate::validate::*;

// ---------------------------------------------------------------------------
// Samples
// ---------------------------------------------------------------------------

/// One value of every validation reason.
pub fn reasons() -> [Reason; 9] {
    [
        Reason::NotFinite,
        Reason::OutOfRange { value: 0.0, min: 0.0, max: 0.0 },
        Reason::TooLong { len: 0, max: 0 },
        Reason::TooShort { len: 0, min: 0 },
        Reason::NotConvex,
        Reason::NotIncreasing,
        Reason::Duplicate,
        Reason::BadIdentifier,
        Reason::StampOutOfRange { stamp_ns: 0 },
    ]
}

pub fn pose() -> Pose2 {
    Pose2 { x: 12.5, y: -3.25, yaw: 0.3 }
}

pub fn ego() -> EgoState {
    EgoState { stamp_ns: 1_500_000_000, pose: pose(), speed: 17.0, yaw_rate: 0.05, accel: -0.4, steer_angle: 0.02 }
}

pub fn square() -> Vec<Vec2> {
    vec![Vec2::new(1.0, -1.0), Vec2::new(1.0, 1.0), Vec2::new(-1.0, 1.0), Vec2::new(-1.0, -1.0)]
}

pub fn obstacle(id: u64) -> Obstacle {
    Obstacle {
        id,
        stamp_ns: 1_400_000_000,
        pose: Pose2 { x: 40.0 + id as f64, y: 1.5, yaw: -0.1 },
        velocity: Vec2::new(10.0, 0.5),
        footprint: if id.is_multiple_of(2) {
            Footprint::Box { length: 4.6, width: 1.9 }
        } else {
            Footprint::Polygon { vertices: square() }
        },
    }
}

pub fn obstacles() -> ObstacleList {
    ObstacleList { stamp_ns: 1_500_000_000, obstacles: (0..5).map(obstacle).collect() }
}

pub fn track() -> TrackContext {
    TrackContext {
        s: 120.0,
        d: -0.4,
        track_length: 3500.0,
        segment: SegmentKind::LeftCurve,
        curvature_ahead: 0.02,
        preview_m: 80.0,
        width_left: 5.0,
        width_right: 4.5,
    }
}

pub fn scene() -> SceneSnapshot {
    SceneSnapshot {
        seq: 7,
        stamp_ns: 1_500_000_000,
        vehicle: "ego".into(),
        trigger: Trigger::NewObstacle,
        ego: ego(),
        obstacles: (0..5).map(obstacle).collect(),
        track: track(),
        current_mode: Mode::Fd,
        current_speed: SpeedCommand::Keep,
        reference_speed: 20.0,
    }
}

pub fn decision() -> ModeDecision {
    ModeDecision {
        seq: 3,
        scene_seq: 7,
        stamp_ns: 1_600_000_000,
        mode: Mode::Sa,
        speed: SpeedCommand::Dec,
        source: DecisionSource::Llm,
        latency_ms: 850.0,
        reasoning: "dense traffic ahead; \"slow\" down\n".into(),
    }
}

pub fn control() -> ControlCommand {
    ControlCommand { stamp_ns: 0, throttle: 0.3, steer: -0.2, brake: 0.0 }
}

pub fn ackermann() -> AckermannCommand {
    AckermannCommand {
        stamp_ns: 10,
        steering_angle: 0.1,
        steering_angle_velocity: 0.5,
        speed: 15.0,
        acceleration: 1.0,
        jerk: 0.0,
    }
}

pub fn trajectory() -> Trajectory {
    Trajectory {
        stamp_ns: 1_500_000_000,
        mode: Mode::Fd,
        points: (0..20)
            .map(|i| {
                let t = f64::from(i) * 0.1;
                TrajectoryPoint { t, x: 12.5 + 17.0 * t, y: -3.25, yaw: 0.0, v: 17.0 }
            })
            .collect(),
    }
}

pub fn status() -> PlannerStatus {
    PlannerStatus {
        stamp_ns: 1_500_000_000,
        vehicle: "ego".into(),
        mode: Mode::Fd,
        speed: SpeedCommand::Keep,
        ticks: 1000,
        deadline_misses: 2,
        last_solve_us: 850.5,
        feasible: true,
        fallbacks: 1,
        decisions_applied: 4,
        decisions_dropped: 0,
        basis: "switcher_rag".into(),
        rejected: BTreeMap::from([("malformed".to_owned(), 3), ("invalid_not_finite".to_owned(), 1)]),
    }
}

// ---------------------------------------------------------------------------
// Strategies (valid messages only)
// ---------------------------------------------------------------------------

fn sym(max: f64) -> impl Strategy<Value = f64> {
    -max..=max
}

fn stamp_ns() -> impl Strategy<Value = u64> {
    prop_oneof![Just(0), 0..=MAX_STAMP_NS, Just(MAX_STAMP_NS)]
}

pub fn arb_ident() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_-]{1,64}"
}

pub fn arb_pose() -> impl Strategy<Value = Pose2> {
    (sym(MAX_COORD), sym(MAX_COORD), sym(MAX_YAW)).prop_map(|(x, y, yaw)| Pose2 { x, y, yaw })
}

/// A regular polygon stretched, rotated and shifted: convex and CCW.
pub fn arb_polygon() -> impl Strategy<Value = Vec<Vec2>> {
    (MIN_POLYGON_VERTICES..=MAX_POLYGON_VERTICES, 0.1..=20.0_f64, 0.1..=20.0_f64, -PI..PI, -PI..PI, sym(5.0), sym(5.0))
        .prop_map(|(n, rx, ry, rot, phase, cx, cy)| {
            let (s, c) = rot.sin_cos();
            (0..n)
                .map(|k| {
                    let a = phase + 2.0 * PI * k as f64 / n as f64;
                    let (px, py) = (rx * a.cos(), ry * a.sin());
                    Vec2::new(cx + c * px - s * py, cy + s * px + c * py)
                })
                .collect()
        })
}

pub fn arb_footprint() -> impl Strategy<Value = Footprint> {
    prop_oneof![
        (1e-3..=MAX_FOOTPRINT_DIM, 1e-3..=MAX_FOOTPRINT_DIM)
            .prop_map(|(length, width)| Footprint::Box { length, width }),
        arb_polygon().prop_map(|vertices| Footprint::Polygon { vertices }),
    ]
}

pub fn arb_obstacle() -> impl Strategy<Value = Obstacle> {
    (any::<u64>(), stamp_ns(), arb_pose(), sym(MAX_SPEED), sym(MAX_SPEED), arb_footprint()).prop_map(
        |(id, stamp_ns, pose, vx, vy, footprint)| Obstacle {
            id,
            stamp_ns,
            pose,
            velocity: Vec2::new(vx, vy),
            footprint,
        },
    )
}

/// Up to `max` obstacles with unique ids.
pub fn arb_obstacle_vec(max: usize) -> impl Strategy<Value = Vec<Obstacle>> {
    (vec(arb_obstacle(), 0..=max), any::<u64>()).prop_map(|(mut v, base)| {
        for (i, o) in v.iter_mut().enumerate() {
            o.id = base.wrapping_add(i as u64);
        }
        v
    })
}

pub fn arb_ego() -> impl Strategy<Value = EgoState> {
    (stamp_ns(), arb_pose(), sym(MAX_SPEED), sym(MAX_YAW_RATE), sym(MAX_ACCEL), sym(MAX_STEERING_ANGLE)).prop_map(
        |(stamp_ns, pose, speed, yaw_rate, accel, steer_angle)| EgoState {
            stamp_ns,
            pose,
            speed,
            yaw_rate,
            accel,
            steer_angle,
        },
    )
}

pub fn arb_obstacle_list() -> impl Strategy<Value = ObstacleList> {
    (stamp_ns(), arb_obstacle_vec(12)).prop_map(|(stamp_ns, obstacles)| ObstacleList { stamp_ns, obstacles })
}

fn arb_segment() -> impl Strategy<Value = SegmentKind> {
    prop::sample::select(SegmentKind::ALL)
}

pub fn arb_track() -> impl Strategy<Value = TrackContext> {
    (
        (1e-3..=MAX_TRACK_LENGTH, 0.0..=1.0_f64),
        sym(MAX_LATERAL_OFFSET),
        arb_segment(),
        sym(MAX_CURVATURE),
        0.0..=MAX_TRACK_LENGTH,
        0.0..=MAX_TRACK_WIDTH,
        0.0..=MAX_TRACK_WIDTH,
    )
        .prop_map(|((track_length, frac), d, segment, curvature_ahead, preview_m, wl, wr)| TrackContext {
            s: (frac * track_length).min(track_length),
            d,
            track_length,
            segment,
            curvature_ahead,
            preview_m,
            width_left: wl,
            width_right: wr,
        })
}

pub fn arb_scene() -> impl Strategy<Value = SceneSnapshot> {
    (
        (any::<u64>(), stamp_ns(), arb_ident()),
        prop::sample::select(Trigger::ALL),
        arb_ego(),
        arb_obstacle_vec(6),
        arb_track(),
        prop::sample::select(Mode::ALL),
        prop::sample::select(SpeedCommand::ALL),
        0.0..=MAX_SPEED,
    )
        .prop_map(
            |(
                (seq, stamp_ns, vehicle),
                trigger,
                ego,
                obstacles,
                track,
                current_mode,
                current_speed,
                reference_speed,
            )| SceneSnapshot {
                seq,
                stamp_ns,
                vehicle,
                trigger,
                ego,
                obstacles,
                track,
                current_mode,
                current_speed,
                reference_speed,
            },
        )
}

pub fn arb_decision() -> impl Strategy<Value = ModeDecision> {
    (
        (any::<u64>(), any::<u64>(), stamp_ns()),
        prop::sample::select(Mode::ALL),
        prop::sample::select(SpeedCommand::ALL),
        prop::sample::select(DecisionSource::ALL),
        0.0..=MAX_LATENCY_MS,
        ".{0,200}",
    )
        .prop_map(|((seq, scene_seq, stamp_ns), mode, speed, source, latency_ms, reasoning)| ModeDecision {
            seq,
            scene_seq,
            stamp_ns,
            mode,
            speed,
            source,
            latency_ms,
            reasoning,
        })
}

pub fn arb_control() -> impl Strategy<Value = ControlCommand> {
    (stamp_ns(), 0.0..=1.0_f64, sym(1.0), 0.0..=1.0_f64).prop_map(|(stamp_ns, throttle, steer, brake)| ControlCommand {
        stamp_ns,
        throttle,
        steer,
        brake,
    })
}

pub fn arb_ackermann() -> impl Strategy<Value = AckermannCommand> {
    (stamp_ns(), sym(MAX_STEERING_ANGLE), sym(MAX_STEERING_RATE), sym(MAX_SPEED), sym(MAX_ACCEL), sym(MAX_JERK))
        .prop_map(|(stamp_ns, steering_angle, steering_angle_velocity, speed, acceleration, jerk)| AckermannCommand {
            stamp_ns,
            steering_angle,
            steering_angle_velocity,
            speed,
            acceleration,
            jerk,
        })
}

pub fn arb_trajectory() -> impl Strategy<Value = Trajectory> {
    let point = (sym(MAX_COORD), sym(MAX_COORD), sym(MAX_YAW), sym(MAX_SPEED));
    (stamp_ns(), prop::sample::select(Mode::ALL), vec((0.0..=MAX_HORIZON_S, point), 1..=48)).prop_map(
        |(stamp_ns, mode, mut raw)| {
            raw.sort_by(|a, b| a.0.total_cmp(&b.0));
            raw.dedup_by(|a, b| a.0 == b.0);
            Trajectory {
                stamp_ns,
                mode,
                points: raw.into_iter().map(|(t, (x, y, yaw, v))| TrajectoryPoint { t, x, y, yaw, v }).collect(),
            }
        },
    )
}

pub fn arb_status() -> impl Strategy<Value = PlannerStatus> {
    (
        (stamp_ns(), arb_ident()),
        prop::sample::select(Mode::ALL),
        prop::sample::select(SpeedCommand::ALL),
        (any::<u64>(), any::<u64>(), 0.0..=MAX_SOLVE_US, any::<bool>()),
        (any::<u64>(), any::<u64>(), any::<u64>(), arb_ident()),
        btree_map(arb_ident(), any::<u64>(), 0..=MAX_STATUS_ENTRIES),
    )
        .prop_map(
            |(
                (stamp_ns, vehicle),
                mode,
                speed,
                (ticks, deadline_misses, last_solve_us, feasible),
                (fallbacks, decisions_applied, decisions_dropped, basis),
                rejected,
            )| PlannerStatus {
                stamp_ns,
                vehicle,
                mode,
                speed,
                ticks,
                deadline_misses,
                last_solve_us,
                feasible,
                fallbacks,
                decisions_applied,
                decisions_dropped,
                basis,
                rejected,
            },
        )
}
