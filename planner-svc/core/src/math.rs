//! The one place where the linear-algebra and geometry types are named.

pub use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x2, Vector2, Vector3};

/// A 2-D vector in metres (world or vehicle frame, as the field says).
pub type Vec2 = Vector2<f64>;

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = a % two_pi;
    if r <= -std::f64::consts::PI {
        r += two_pi;
    } else if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// Linear interpolation of `y` over sorted knots `xs`, clamped at both ends.
pub fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    debug_assert_eq!(xs.len(), ys.len());
    match xs.iter().position(|&k| k >= x) {
        None => ys.last().copied().unwrap_or(0.0),
        Some(0) => ys.first().copied().unwrap_or(0.0),
        Some(i) => {
            let t = (x - xs[i - 1]) / (xs[i] - xs[i - 1]);
            ys[i - 1] + t * (ys[i] - ys[i - 1])
        }
    }
}

/// Linear interpolation over sorted knots `(x, y)`, clamped at both ends; no allocation.
pub fn interp_knots(knots: &[(f64, f64)], x: f64) -> f64 {
    match knots.iter().position(|&(k, _)| k >= x) {
        None => knots.last().map_or(0.0, |&(_, y)| y),
        Some(0) => knots[0].1,
        Some(i) => {
            let ((x0, y0), (x1, y1)) = (knots[i - 1], knots[i]);
            y0 + (x - x0) / (x1 - x0) * (y1 - y0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI && w <= std::f64::consts::PI);
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }

    #[test]
    fn interp_clamps_and_interpolates() {
        let xs = [0.0, 10.0, 20.0];
        let ys = [1.0, 3.0, 2.0];
        assert_eq!(interp(&xs, &ys, -5.0), 1.0);
        assert_eq!(interp(&xs, &ys, 5.0), 2.0);
        assert_eq!(interp(&xs, &ys, 15.0), 2.5);
        assert_eq!(interp(&xs, &ys, 99.0), 2.0);
        let knots = [(0.0, 1.0), (10.0, 3.0), (20.0, 2.0)];
        for x in [-5.0, 5.0, 15.0, 99.0] {
            assert_eq!(interp_knots(&knots, x), interp(&xs, &ys, x));
        }
    }
}
