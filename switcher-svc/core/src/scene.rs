//! A scene snapshot as the switcher reasons about it: concise text (for the prompt and the text
//! embedding) and a fixed-length feature vector (for similarity), built from the same measurements so the
//! two never disagree.
//!
//! Cars are placed in the ego's frame: `along` ahead (positive) or behind, `across` to the left (positive)
//! or right. A car is in the ego's lane when its centre is less than `LANE_HALF_WIDTH` across; its closing
//! speed is how fast the distance between the centres shrinks (negative: opening).

use std::fmt::Write;

use lap_proto::{Obstacle, SceneSnapshot, SegmentKind};

/// Cars farther than this (centres) are not part of the scene, m.
pub const RANGE_M: f64 = 80.0;
/// Cars within this are "close" (the density feature), m.
pub const CLOSE_M: f64 = 30.0;
/// Centre offset across the ego's heading under which a car shares its lane, m.
pub const LANE_HALF_WIDTH: f64 = 2.0;
/// Cars the text names, nearest first (the features count them all).
pub const NAMED_CARS: usize = 6;
/// Length of [`Description::features`].
pub const FEATURES: usize = 13;

/// Where a car is relative to the ego.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    pub id: u64,
    /// Ahead of the ego's centre (negative: behind), m.
    pub along: f64,
    /// Left of the ego's heading (negative: right), m.
    pub across: f64,
    /// Rate at which the centres approach, m/s (negative: opening).
    pub closing: f64,
}

impl Placed {
    pub fn distance(&self) -> f64 {
        self.along.hypot(self.across)
    }

    pub fn in_lane(&self) -> bool {
        self.across.abs() < LANE_HALF_WIDTH
    }
}

/// What the switcher knows of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Description {
    pub text: String,
    /// Each in about [-1, 1]; see [`features`] for their meaning.
    pub features: [f32; FEATURES],
    /// The cars in range, nearest first.
    pub cars: Vec<Placed>,
}

/// Places `obstacle` in the frame of the scene's ego.
pub fn place(scene: &SceneSnapshot, obstacle: &Obstacle) -> Placed {
    let ego = &scene.ego;
    let (sin, cos) = ego.pose.yaw.sin_cos();
    let (dx, dy) = (obstacle.pose.x - ego.pose.x, obstacle.pose.y - ego.pose.y);
    let (rvx, rvy) = (obstacle.velocity.x - ego.speed * cos, obstacle.velocity.y - ego.speed * sin);
    let distance = dx.hypot(dy).max(1e-9);
    Placed {
        id: obstacle.id,
        along: cos * dx + sin * dy,
        across: cos * dy - sin * dx,
        closing: -(rvx * dx + rvy * dy) / distance,
    }
}

/// Describes a (validated) scene.
pub fn describe(scene: &SceneSnapshot) -> Description {
    let mut cars: Vec<Placed> =
        scene.obstacles.iter().map(|o| place(scene, o)).filter(|p| p.distance() <= RANGE_M).collect();
    cars.sort_by(|a, b| a.distance().total_cmp(&b.distance()).then(a.id.cmp(&b.id)));
    Description { text: text(scene, &cars), features: features(scene, &cars), cars }
}

fn kmh(v: f64) -> f64 {
    v * 3.6
}

fn segment(kind: SegmentKind) -> &'static str {
    match kind {
        SegmentKind::Straight => "a straight",
        SegmentKind::LeftCurve => "a left curve",
        SegmentKind::RightCurve => "a right curve",
    }
}

/// The sharpest curve ahead from its signed curvature (positive: to the left).
fn curve_ahead(curvature: f64) -> String {
    if curvature.abs() > 1e-4 {
        let side = if curvature > 0.0 { "left" } else { "right" };
        format!("sharpest curve ahead {:.0} m radius to the {side}", 1.0 / curvature.abs())
    } else {
        "no curve".into()
    }
}

fn text(scene: &SceneSnapshot, cars: &[Placed]) -> String {
    let t = &scene.track;
    let mut out = String::with_capacity(256 + 64 * cars.len().min(NAMED_CARS));
    let _ = write!(
        out,
        "ego {:.0} km/h (reference {:.0} km/h) on {}, {:.1} m {} of the line, {:.1} m room left and {:.1} m right; \
         {} within {:.0} m; mode {}, speed {}; ",
        kmh(scene.ego.speed),
        kmh(scene.reference_speed),
        segment(t.segment),
        t.d.abs(),
        if t.d >= 0.0 { "left" } else { "right" },
        t.width_left - t.d,
        t.width_right + t.d,
        curve_ahead(t.curvature_ahead),
        t.preview_m,
        scene.current_mode,
        scene.current_speed,
    );
    let close = cars.iter().filter(|c| c.distance() <= CLOSE_M).count();
    match cars.len() {
        0 => out.push_str(&format!("no car within {RANGE_M:.0} m")),
        n => {
            let _ = write!(out, "{n} cars within {RANGE_M:.0} m ({close} within {CLOSE_M:.0} m):");
            for c in cars.iter().take(NAMED_CARS) {
                let lane = if c.in_lane() {
                    "in our lane".to_string()
                } else {
                    format!("{:.1} m {}", c.across.abs(), if c.across > 0.0 { "left" } else { "right" })
                };
                let _ = write!(
                    out,
                    " car {} {:.0} m {}, {lane}, {} {:.1} m/s;",
                    c.id,
                    c.along.abs(),
                    if c.along >= 0.0 { "ahead" } else { "behind" },
                    if c.closing >= 0.0 { "closing" } else { "opening" },
                    c.closing.abs()
                );
            }
            out.pop();
        }
    }
    out
}

/// The feature vector:
/// 0 ego speed / 100 m/s; 1 ego speed / reference speed, at most 2; 2 |curvature ahead| x 50, at most 1;
/// 3 on a straight (1) or a curve (0); 4 cars within `CLOSE_M` / 6, at most 1; 5 cars in range / 10, at
/// most 1; 6 gap to the nearest car ahead in our lane / `RANGE_M` (1: none); 7 its closing speed / 30 m/s,
/// within [-1, 1] (0: none); 8 and 9 gaps to the nearest car ahead to the left and to the right / `RANGE_M`
/// (1: none); 10 gap to the nearest car behind / `RANGE_M` (1: none); 11 and 12 room to the left and to
/// the right edge / 10 m, within [0, 1].
fn features(scene: &SceneSnapshot, cars: &[Placed]) -> [f32; FEATURES] {
    let t = &scene.track;
    let gap = |keep: &dyn Fn(&Placed) -> bool| {
        cars.iter().filter(|c| keep(c)).map(Placed::distance).fold(RANGE_M, f64::min) / RANGE_M
    };
    let lead = cars.iter().filter(|c| c.along > 0.0 && c.in_lane()).min_by(|a, b| a.along.total_cmp(&b.along));
    let f = [
        scene.ego.speed / 100.0,
        (scene.ego.speed / scene.reference_speed.max(1.0)).min(2.0),
        (t.curvature_ahead.abs() * 50.0).min(1.0),
        f64::from(u8::from(t.segment == SegmentKind::Straight)),
        (cars.iter().filter(|c| c.distance() <= CLOSE_M).count() as f64 / 6.0).min(1.0),
        (cars.len() as f64 / 10.0).min(1.0),
        lead.map_or(1.0, |c| c.along / RANGE_M),
        lead.map_or(0.0, |c| (c.closing / 30.0).clamp(-1.0, 1.0)),
        gap(&|c| c.along > 0.0 && !c.in_lane() && c.across > 0.0),
        gap(&|c| c.along > 0.0 && !c.in_lane() && c.across < 0.0),
        gap(&|c| c.along <= 0.0),
        ((t.width_left - t.d) / 10.0).clamp(0.0, 1.0),
        ((t.width_right + t.d) / 10.0).clamp(0.0, 1.0),
    ];
    f.map(|v| if v.is_finite() { v as f32 } else { 0.0 })
}

#[cfg(test)]
mod tests {
    use lap_proto::{EgoState, Footprint, Mode, Pose2, SpeedCommand, TrackContext, Trigger, Vec2, validate::Validate};

    use super::*;

    fn car(id: u64, x: f64, y: f64, vx: f64) -> Obstacle {
        Obstacle {
            id,
            stamp_ns: 1,
            pose: Pose2 { x, y, yaw: 0.0 },
            velocity: Vec2 { x: vx, y: 0.0 },
            footprint: Footprint::Box { length: 4.69, width: 1.85 },
        }
    }

    fn scene(obstacles: Vec<Obstacle>) -> SceneSnapshot {
        SceneSnapshot {
            seq: 1,
            stamp_ns: 1,
            vehicle: "ego".into(),
            trigger: Trigger::Periodic,
            ego: EgoState {
                stamp_ns: 1,
                pose: Pose2 { x: 0.0, y: 0.0, yaw: 0.0 },
                speed: 40.0,
                yaw_rate: 0.0,
                accel: 0.0,
                steer_angle: 0.0,
            },
            obstacles,
            track: TrackContext {
                s: 100.0,
                d: -1.0,
                track_length: 5000.0,
                segment: SegmentKind::Straight,
                curvature_ahead: 0.01,
                preview_m: 200.0,
                width_left: 6.0,
                width_right: 6.0,
            },
            current_mode: Mode::Fd,
            current_speed: SpeedCommand::Keep,
            reference_speed: 50.0,
        }
    }

    #[test]
    fn cars_are_placed_and_named_nearest_first() {
        let s = scene(vec![
            car(3, 60.0, 3.0, 35.0),
            car(1, 20.0, 0.5, 30.0),
            car(9, -10.0, -3.0, 45.0),
            car(5, 300.0, 0.0, 0.0),
        ]);
        assert_eq!(s.validate(), Ok(()));
        let d = describe(&s);
        assert_eq!(d.cars.iter().map(|c| c.id).collect::<Vec<_>>(), vec![9, 1, 3], "in range, nearest first");
        let lead = d.cars[1];
        assert!(lead.in_lane() && (lead.along - 20.0).abs() < 1e-9, "{lead:?}");
        assert!((lead.closing - 10.0 * 20.0 / 20.0f64.hypot(0.5)).abs() < 1e-9, "{lead:?}");
        assert!(d.cars[0].closing > 0.0, "the faster car behind closes in: {:?}", d.cars[0]);
        assert!(d.text.contains("car 1 20 m ahead, in our lane, closing 10.0 m/s"), "{}", d.text);
        assert!(d.text.contains("car 3 60 m ahead, 3.0 m left, closing 5.0 m/s"), "{}", d.text);
        assert!(d.text.contains("3 cars within 80 m (2 within 30 m)") && d.text.contains("144 km/h"), "{}", d.text);
        assert!(d.text.contains("100 m radius to the left within 200 m") && !d.text.contains("car 5"), "{}", d.text);
    }

    #[test]
    fn a_right_hand_curve_reads_as_one_and_weighs_as_much_as_a_left_hand_one() {
        let mut right = scene(vec![]);
        right.track.curvature_ahead = -0.01;
        let d = describe(&right);
        assert!(d.text.contains("sharpest curve ahead 100 m radius to the right within 200 m"), "{}", d.text);
        assert!((d.features[2] - 0.5).abs() < 1e-6, "{:?}", d.features);
        let mut sharp = scene(vec![]);
        sharp.track.curvature_ahead = -0.5;
        assert_eq!(describe(&sharp).features[2], 1.0, "clamped from both sides");
        let mut straight = scene(vec![]);
        straight.track.curvature_ahead = 0.0;
        assert!(describe(&straight).text.contains("no curve within 200 m"), "{}", describe(&straight).text);
    }

    #[test]
    fn features_follow_the_scene() {
        let empty = describe(&scene(vec![])).features;
        assert_eq!(empty[6], 1.0, "no lead: the full range");
        assert_eq!((empty[4], empty[5], empty[7]), (0.0, 0.0, 0.0));
        assert!((empty[1] - 0.8).abs() < 1e-6 && (empty[2] - 0.5).abs() < 1e-6 && empty[3] == 1.0);
        assert!((empty[11] - 0.7).abs() < 1e-6 && (empty[12] - 0.5).abs() < 1e-6, "{empty:?}");
        let busy = describe(&scene(vec![car(1, 20.0, 0.5, 30.0), car(2, 40.0, -4.0, 40.0)])).features;
        assert!((busy[6] - 0.25).abs() < 1e-6 && busy[7] > 0.3, "{busy:?}");
        assert!(busy[8] == 1.0 && busy[9] < 0.6, "{busy:?}");
        assert!(busy.iter().all(|f| f.is_finite() && (-1.0..=2.0).contains(f)), "{busy:?}");
    }
}
