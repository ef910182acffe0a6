//! The safety check of every plan (ARCHITECTURE.md invariant 3): exact distances between the full
//! footprints of the ego and each obstacle along the plan's horizon, with parry2d.
//!
//! The planning modes reason with approximations (FD with centre points and a keep-out box); this check
//! does not. A plan that would bring the footprints closer than the mode's `min_distance` (or, where a car
//! is closer already, closer than now: `forecast::ESCAPE_SLACK`) is refused; when every plan is refused, the
//! braking plan that keeps them farthest apart is published and flagged.
//! Obstacles are boxes here: a polygon footprint is checked as its bounding box in its own frame, which is
//! conservative and keeps the check free of allocation.

use lap_proto::Footprint;
use parry2d_f64::math::{Pose, Vector};
use parry2d_f64::shape::Cuboid;

/// A car's footprint as the check sees it: a box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxShape {
    pub half_length: f64,
    pub half_width: f64,
}

impl BoxShape {
    /// The box of a footprint (a polygon's bounding box in its own frame).
    pub fn of(footprint: &Footprint) -> Self {
        match footprint {
            Footprint::Box { length, width } => Self { half_length: 0.5 * length, half_width: 0.5 * width },
            Footprint::Polygon { vertices } => {
                let (hx, hy) =
                    vertices.iter().fold((0.0f64, 0.0f64), |(hx, hy), v| (hx.max(v.x.abs()), hy.max(v.y.abs())));
                Self { half_length: hx, half_width: hy }
            }
        }
    }

    fn cuboid(&self) -> Cuboid {
        Cuboid::new(Vector::new(self.half_length, self.half_width))
    }

    fn radius(&self) -> f64 {
        self.half_length.hypot(self.half_width)
    }
}

/// Bounding circles farther apart than this skip the exact query, m.
const EXACT_WITHIN: f64 = 5.0;

/// Distance between two boxes at poses (x, y, yaw), m; 0 when they overlap. Exact (parry2d) when their
/// bounding circles are within [`EXACT_WITHIN`] of each other; farther out, the circles' gap, a lower bound.
pub fn box_distance(a: &BoxShape, pa: (f64, f64, f64), b: &BoxShape, pb: (f64, f64, f64)) -> f64 {
    let centres = (pb.0 - pa.0).hypot(pb.1 - pa.1);
    let reach = a.radius() + b.radius();
    if !centres.is_finite() {
        return 0.0;
    }
    if centres > reach + EXACT_WITHIN {
        return centres - reach;
    }
    let (ia, ib) = (Pose::new(Vector::new(pa.0, pa.1), pa.2), Pose::new(Vector::new(pb.0, pb.1), pb.2));
    parry2d_f64::query::distance(&ia, &a.cuboid(), &ib, &b.cuboid()).map_or(0.0, |d| d.distance)
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAR: BoxShape = BoxShape { half_length: 2.345, half_width: 0.925 };

    #[test]
    fn distances_between_boxes_are_exact() {
        // Side by side, 3 m between centres: 3 - 2 * 0.925 apart.
        assert!((box_distance(&CAR, (0.0, 0.0, 0.0), &CAR, (0.0, 3.0, 0.0)) - 1.15).abs() < 1e-9);
        // Nose to tail, 6 m between centres.
        assert!((box_distance(&CAR, (0.0, 0.0, 0.0), &CAR, (6.0, 0.0, 0.0)) - (6.0 - 4.69)).abs() < 1e-9);
        // Overlapping.
        assert_eq!(box_distance(&CAR, (0.0, 0.0, 0.0), &CAR, (1.0, 0.5, 0.3)), 0.0);
        // Rotated a quarter turn: the other car's length now lies across.
        let d = box_distance(&CAR, (0.0, 0.0, 0.0), &CAR, (0.0, 4.0, std::f64::consts::FRAC_PI_2));
        assert!((d - (4.0 - 0.925 - 2.345)).abs() < 1e-9, "{d}");
        // Far apart: a lower bound from the bounding circles, never more than the truth.
        let far = box_distance(&CAR, (0.0, 0.0, 0.0), &CAR, (100.0, 0.0, 0.0));
        assert!(far > 90.0 && far <= 100.0 - 4.69);
        assert_eq!(box_distance(&CAR, (f64::NAN, 0.0, 0.0), &CAR, (0.0, 0.0, 0.0)), 0.0);
    }

    #[test]
    fn a_polygon_is_checked_as_its_bounding_box() {
        use lap_proto::Vec2;
        let tri = Footprint::Polygon {
            vertices: vec![Vec2 { x: -1.0, y: -0.5 }, Vec2 { x: 2.0, y: 0.0 }, Vec2 { x: -1.0, y: 0.5 }],
        };
        assert_eq!(BoxShape::of(&tri), BoxShape { half_length: 2.0, half_width: 0.5 });
        assert_eq!(
            BoxShape::of(&Footprint::Box { length: 4.0, width: 2.0 }),
            BoxShape { half_length: 2.0, half_width: 1.0 }
        );
    }
}
