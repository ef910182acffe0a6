//! The dual group of SA's alternating minimisation (paper eq. dual): with the ego's pose fixed, the dual
//! variables (lambda, mu) that certify the distance between the ego's box and an obstacle's.
//!
//! For boxes the dual problem has a closed form. The distance is attained along a unit direction n from the
//! obstacle to the ego; lambda >= 0 writes n through the obstacle's face normals (D^T lambda = n, so
//! ||D^T lambda|| = 1), mu >= 0 satisfies the equality mu^T G + lambda^T D R = 0 for the ego's faces, and
//! lambda^T (D p - b) - mu^T h is then n.p minus the two boxes' supports along n: the distance itself when
//! the boxes are apart (strong duality), minus the penetration depth when they overlap. n comes from the
//! boxes' closest features (apart) or their least-overlap axis (overlapping), computed here without parry:
//! the safety check, which uses parry, stays an independent judge of the result.

use crate::safety::BoxShape;

/// A box at a pose: centre, heading, half sizes.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PlacedBox {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub half_length: f64,
    pub half_width: f64,
}

impl PlacedBox {
    pub fn new(shape: &BoxShape, (x, y, yaw): (f64, f64, f64)) -> Self {
        Self { x, y, yaw, half_length: shape.half_length, half_width: shape.half_width }
    }

    /// The unit axes along and across the box.
    fn axes(&self) -> ([f64; 2], [f64; 2]) {
        let (sin, cos) = self.yaw.sin_cos();
        ([cos, sin], [-sin, cos])
    }

    /// Corners, counter-clockwise.
    fn corners(&self) -> [[f64; 2]; 4] {
        let (e1, e2) = self.axes();
        let (a, b) = (self.half_length, self.half_width);
        let at = |s: f64, t: f64| [self.x + s * a * e1[0] + t * b * e2[0], self.y + s * a * e1[1] + t * b * e2[1]];
        [at(1.0, 1.0), at(-1.0, 1.0), at(-1.0, -1.0), at(1.0, -1.0)]
    }

    /// Half-spaces D o <= b of the box: outward face normals (+e1, +e2, -e1, -e2) and offsets.
    pub fn faces(&self) -> ([[f64; 2]; 4], [f64; 4]) {
        let (e1, e2) = self.axes();
        let d = [e1, e2, [-e1[0], -e1[1]], [-e2[0], -e2[1]]];
        let half = [self.half_length, self.half_width, self.half_length, self.half_width];
        let b = std::array::from_fn(|k| d[k][0] * self.x + d[k][1] * self.y + half[k]);
        (d, b)
    }

    /// max over the box of n.o.
    fn support(&self, n: [f64; 2]) -> f64 {
        let (e1, e2) = self.axes();
        n[0] * self.x + n[1] * self.y + self.half_length * dot(n, e1).abs() + self.half_width * dot(n, e2).abs()
    }
}

/// The dual solution for one ego-obstacle pair, and what the primal step needs from it.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Duals {
    /// On the obstacle's faces (+e1, +e2, -e1, -e2).
    pub lambda: [f64; 4],
    /// On the ego's faces in its own frame (+x, +y, -x, -y).
    pub mu: [f64; 4],
    /// The ego heading they were computed at, rad.
    pub theta: f64,
}

/// The ego's faces in its own frame: G z <= h.
pub fn ego_faces(ego: &BoxShape) -> ([[f64; 2]; 4], [f64; 4]) {
    let g = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
    (g, [ego.half_length, ego.half_width, ego.half_length, ego.half_width])
}

impl Duals {
    /// The separating direction n = D^T lambda (world frame, from the obstacle to the ego).
    pub fn normal(&self, obstacle: &PlacedBox) -> [f64; 2] {
        let (d, _) = obstacle.faces();
        let mut n = [0.0; 2];
        for (l, dk) in self.lambda.iter().zip(&d) {
            n[0] += l * dk[0];
            n[1] += l * dk[1];
        }
        n
    }

    /// The constraint's constant lambda^T b (the obstacle's support along n).
    pub fn obstacle_offset(&self, obstacle: &PlacedBox) -> f64 {
        let (_, b) = obstacle.faces();
        self.lambda.iter().zip(&b).map(|(l, b)| l * b).sum()
    }

    /// mu^T h: the ego's support along -n at the heading `theta` the duals were computed at. The primal
    /// step keeps it there: |.| is kinked where the boxes face each other squarely, and a one-sided slope
    /// in the heading lets the QP turn out of the constraint; the next dual step updates it.
    pub fn ego_offset(&self, ego: &BoxShape) -> f64 {
        let (_, h) = ego_faces(ego);
        self.mu.iter().zip(&h).map(|(m, h)| m * h).sum()
    }
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Closest point to `p` on segment a-b.
fn closest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let t = (dot([p[0] - a[0], p[1] - a[1]], ab) / dot(ab, ab).max(1e-18)).clamp(0.0, 1.0);
    [a[0] + t * ab[0], a[1] + t * ab[1]]
}

/// The signed distance between the ego's box and the obstacle's (negative: penetration depth) and the
/// duals that attain it.
pub fn separation(ego: &PlacedBox, obstacle: &PlacedBox) -> (f64, Duals) {
    // The least-overlap (or largest-gap) axis among both boxes' face normals, oriented obstacle -> ego.
    let (oe1, oe2) = obstacle.axes();
    let (ee1, ee2) = ego.axes();
    let flip = |a: [f64; 2]| [-a[0], -a[1]];
    let axes = [oe1, oe2, flip(oe1), flip(oe2), ee1, ee2, flip(ee1), flip(ee2)];
    let gap = |n: [f64; 2]| -ego.support(flip(n)) - obstacle.support(n);
    let (mut n, mut distance) =
        axes.iter().map(|&a| (a, gap(a))).fold(([1.0, 0.0], f64::NEG_INFINITY), |b, c| if c.1 > b.1 { c } else { b });
    if distance > 0.0 {
        // Apart: the exact distance is between a corner of one box and an edge of the other.
        let (ec, oc) = (ego.corners(), obstacle.corners());
        let mut best = (f64::INFINITY, [0.0; 2], [0.0; 2]);
        for k in 0..4 {
            for c in ec {
                let q = closest_on_segment(c, oc[k], oc[(k + 1) % 4]);
                let d = (c[0] - q[0]).hypot(c[1] - q[1]);
                if d < best.0 {
                    best = (d, c, q);
                }
            }
            for c in oc {
                let q = closest_on_segment(c, ec[k], ec[(k + 1) % 4]);
                let d = (c[0] - q[0]).hypot(c[1] - q[1]);
                if d < best.0 {
                    best = (d, q, c);
                }
            }
        }
        let (d, on_ego, on_obstacle) = best;
        if d > 1e-12 {
            n = [(on_ego[0] - on_obstacle[0]) / d, (on_ego[1] - on_obstacle[1]) / d];
            distance = d;
        }
    }
    let (k1, k2) = (dot(n, oe1), dot(n, oe2));
    let lambda = [k1.max(0.0), k2.max(0.0), (-k1).max(0.0), (-k2).max(0.0)];
    let (sin, cos) = ego.yaw.sin_cos();
    let (m1, m2) = (n[0] * cos + n[1] * sin, -n[0] * sin + n[1] * cos);
    let mu = [(-m1).max(0.0), (-m2).max(0.0), m1.max(0.0), m2.max(0.0)];
    (distance, Duals { lambda, mu, theta: ego.yaw })
}

#[cfg(test)]
mod tests {
    use super::*;
    use parry2d_f64::math::{Pose, Vector};
    use parry2d_f64::shape::Cuboid;
    use proptest::prelude::*;

    const CAR: BoxShape = BoxShape { half_length: 2.345, half_width: 0.925 };

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        /// Strong duality: the dual objective lambda^T (D p - b) - mu^T h equals parry's exact distance for
        /// boxes apart, and the duals are feasible: lambda, mu >= 0, ||D^T lambda|| = 1,
        /// mu^T G + lambda^T D R = 0.
        #[test]
        fn the_duals_attain_the_exact_distance(
            x in -12.0..12.0f64, y in -8.0..8.0f64, yaw in -3.2..3.2f64, oyaw in -3.2..3.2f64,
        ) {
            let ego = PlacedBox::new(&CAR, (x, y, yaw));
            let obstacle = PlacedBox::new(&CAR, (0.0, 0.0, oyaw));
            let (distance, duals) = separation(&ego, &obstacle);
            let cuboid = Cuboid::new(Vector::new(CAR.half_length, CAR.half_width));
            let (pe, po) = (Pose::new(Vector::new(x, y), yaw), Pose::new(Vector::new(0.0, 0.0), oyaw));
            let exact = parry2d_f64::query::distance(&pe, &cuboid, &po, &cuboid).map_or(0.0, |d| d.distance);
            if exact > 1e-6 {
                prop_assert!((distance - exact).abs() < 1e-9, "{distance} vs {exact}");
            } else {
                prop_assert!(distance <= 1e-9);
            }
            prop_assert!(duals.lambda.iter().chain(&duals.mu).all(|v| *v >= 0.0));
            let n = duals.normal(&obstacle);
            prop_assert!((n[0].hypot(n[1]) - 1.0).abs() < 1e-12);
            // mu^T G + lambda^T D R = 0, i.e. G^T mu = -R^T n.
            let (g, h) = ego_faces(&CAR);
            let (sin, cos) = yaw.sin_cos();
            let rt_n = [n[0] * cos + n[1] * sin, -n[0] * sin + n[1] * cos];
            for j in 0..2 {
                let gt_mu: f64 = (0..4).map(|k| g[k][j] * duals.mu[k]).sum();
                prop_assert!((gt_mu + rt_n[j]).abs() < 1e-12);
            }
            let mu_h: f64 = duals.mu.iter().zip(&h).map(|(m, h)| m * h).sum();
            let dual_objective = n[0] * x + n[1] * y - duals.obstacle_offset(&obstacle) - mu_h;
            prop_assert!((dual_objective - distance).abs() < 1e-9, "{dual_objective} vs {distance}");
            prop_assert!((duals.ego_offset(&CAR) - mu_h).abs() < 1e-12);
        }
    }

    #[test]
    fn overlapping_boxes_report_their_penetration() {
        let ego = PlacedBox::new(&CAR, (4.0, 0.0, 0.0));
        let obstacle = PlacedBox::new(&CAR, (0.0, 0.0, 0.0));
        let (distance, duals) = separation(&ego, &obstacle);
        assert!((distance - (4.0 - 4.69)).abs() < 1e-12, "{distance}");
        assert_eq!(duals.normal(&obstacle), [1.0, 0.0]);
    }
}
