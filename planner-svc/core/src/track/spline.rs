//! From surveyed waypoints to a uniformly resampled loop: clean-up, a closed periodic cubic spline
//! by chord length, resampling at arc length, curvature from the derivatives, light smoothing.
//!
//! Why an interpolating spline by chord length: it passes through every surveyed point (a street
//! circuit's walls are where the survey says, and smoothing the positions would cut the 5.3 m Macau
//! hairpin), it is C2 so heading and curvature come from exact derivatives rather than differences of
//! noisy points, and chord-length knots keep it from overshooting where the spacing is uneven (the
//! Macau file mixes 1 m and 8 m steps). The residual knot-to-knot ripple of the second derivative is
//! what the [`CURVATURE_SMOOTHING`] moving average removes.

use super::{CURVATURE_SMOOTHING, TRACK_DS, TrackError, TrackPoint};

/// A surveyed point of a closed line with its road widths.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// World x, m.
    pub x: f64,
    /// World y, m.
    pub y: f64,
    /// Distance from the line to the left edge, m (non-negative).
    pub width_left: f64,
    /// Distance from the line to the right edge, m (non-negative).
    pub width_right: f64,
}

/// Fewest distinct waypoints a loop needs.
pub(super) const MIN_WAYPOINTS: usize = 4;
/// Fewest resampled points a track has (so every window and stencil fits).
pub(super) const MIN_RESAMPLED: usize = 8;
/// Shortest loop accepted, m.
const MIN_LENGTH: f64 = 10.0;
/// Longest loop accepted, m: a guard against coordinates in the wrong unit exhausting memory.
const MAX_LENGTH: f64 = 1.0e6;
/// Consecutive points closer than this are duplicates, m.
const DUPLICATE_TOL: f64 = 1e-3;
/// Two passes of one recording count as the same road when this close, m.
const OVERLAP_TOL: f64 = 5.0;
/// How far back from the end (and forward from the start) an overlap is looked for, m.
const OVERLAP_SEARCH: f64 = 300.0;
/// Guard on |curvature| at cusps of pathological input, 1/m (a 0.1 m radius: not drivable anyway).
const MAX_ABS_CURVATURE: f64 = 10.0;

fn dist(a: &Waypoint, b: &Waypoint) -> f64 {
    (b.x - a.x).hypot(b.y - a.y)
}

/// Checks every waypoint is finite with non-negative widths; `what(i)` names waypoint i in errors.
pub(super) fn validate(waypoints: &[Waypoint], what: impl Fn(usize) -> String) -> Result<(), TrackError> {
    for (i, w) in waypoints.iter().enumerate() {
        for (value, field) in [(w.x, "x"), (w.y, "y"), (w.width_left, "width_left"), (w.width_right, "width_right")] {
            if !value.is_finite() {
                return Err(TrackError::Degenerate { message: format!("{}: non-finite {field} ({value})", what(i)) });
            }
        }
        for (value, field) in [(w.width_left, "width_left"), (w.width_right, "width_right")] {
            if value < 0.0 {
                return Err(TrackError::Degenerate { message: format!("{}: negative {field} ({value} m)", what(i)) });
            }
        }
    }
    Ok(())
}

/// Drops consecutive duplicates (including a closing point equal to the first) and the head of a
/// recording that ran past its own start; returns the distinct loop.
pub(super) fn clean(waypoints: &[Waypoint]) -> Vec<Waypoint> {
    let mut pts: Vec<Waypoint> = Vec::with_capacity(waypoints.len());
    for w in waypoints {
        if pts.last().is_none_or(|last| dist(last, w) >= DUPLICATE_TOL) {
            pts.push(*w);
        }
    }
    while pts.len() > 1 && pts.first().zip(pts.last()).is_some_and(|(a, b)| dist(a, b) < DUPLICATE_TOL) {
        pts.pop();
    }
    trim_overlap(&mut pts);
    pts
}

/// A recording of a lap that ran on past its own start (the Macau path overlaps its first 59 m)
/// would, closed naively, double back on itself. The head points that lie alongside the tail, within
/// [`OVERLAP_TOL`], heading the same way and before the tail's end, are dropped: the later pass is
/// kept because the first metres of a recording are the launch, and it joins the head where the two
/// passes agree. A properly closed loop is untouched (its first point lies beyond its last).
fn trim_overlap(pts: &mut Vec<Waypoint>) {
    let n = pts.len();
    if n < 4 * MIN_WAYPOINTS {
        return;
    }
    let mut k0 = n - 1;
    let mut back = 0.0;
    while k0 > n / 2 && back < OVERLAP_SEARCH {
        back += dist(&pts[k0 - 1], &pts[k0]);
        k0 -= 1;
    }
    let tail = &pts[k0..];
    let mut drop = 0;
    let mut ahead = 0.0;
    while drop < n / 4 && ahead <= OVERLAP_SEARCH {
        let p = pts[drop];
        let q = pts[drop + 1];
        let Some((d, j, t)) = nearest_on_polyline(tail, p.x, p.y) else { break };
        let before_end = j + 2 < tail.len() || t < 1.0;
        let (ax, ay) = (tail[j + 1].x - tail[j].x, tail[j + 1].y - tail[j].y);
        let same_way = ax * (q.x - p.x) + ay * (q.y - p.y) > 0.0;
        if !(d <= OVERLAP_TOL && before_end && same_way) {
            break;
        }
        ahead += dist(&p, &q);
        drop += 1;
    }
    pts.drain(..drop);
}

/// Distance, segment index and fraction of the point on the open polyline `line` nearest to (x, y).
fn nearest_on_polyline(line: &[Waypoint], x: f64, y: f64) -> Option<(f64, usize, f64)> {
    let mut best: Option<(f64, usize, f64)> = None;
    for (j, w) in line.windows(2).enumerate() {
        let (a, b) = (&w[0], &w[1]);
        let (ex, ey) = (b.x - a.x, b.y - a.y);
        let len2 = ex * ex + ey * ey;
        let t = if len2 > 0.0 { (((x - a.x) * ex + (y - a.y) * ey) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let d = (x - a.x - t * ex).hypot(y - a.y - t * ey);
        if best.is_none_or(|(bd, _, _)| d < bd) {
            best = Some((d, j, t));
        }
    }
    best
}

/// One coordinate of a periodic cubic spline: values and second derivatives at the knots.
struct Coord {
    v: Vec<f64>,
    m: Vec<f64>,
}

impl Coord {
    /// Fits the periodic spline through `v` with knot gaps `h` (h[i] from knot i to i + 1, wrapping).
    fn fit(v: Vec<f64>, h: &[f64]) -> Coord {
        let n = v.len();
        let mut sub = vec![0.0; n];
        let mut diag = vec![0.0; n];
        let mut sup = vec![0.0; n];
        let mut rhs = vec![0.0; n];
        for i in 0..n {
            let ip = (i + n - 1) % n;
            let inx = (i + 1) % n;
            sub[i] = h[ip];
            diag[i] = 2.0 * (h[ip] + h[i]);
            sup[i] = h[i];
            rhs[i] = 6.0 * ((v[inx] - v[i]) / h[i] - (v[i] - v[ip]) / h[ip]);
        }
        let m = solve_cyclic(&sub, &diag, &sup, &rhs);
        Coord { v, m }
    }

    /// Value, first and second derivative on interval i at u in [0, h].
    fn eval(&self, i: usize, h: f64, u: f64) -> (f64, f64, f64) {
        let j = (i + 1) % self.v.len();
        let (m0, m1) = (self.m[i], self.m[j]);
        let (y0, y1) = (self.v[i], self.v[j]);
        let w = h - u;
        let c0 = y0 / h - m0 * h / 6.0;
        let c1 = y1 / h - m1 * h / 6.0;
        let val = m0 * w * w * w / (6.0 * h) + m1 * u * u * u / (6.0 * h) + c0 * w + c1 * u;
        let d1 = -m0 * w * w / (2.0 * h) + m1 * u * u / (2.0 * h) - c0 + c1;
        let d2 = (m0 * w + m1 * u) / h;
        (val, d1, d2)
    }
}

/// Solves the cyclic tridiagonal system sub[i] x[i-1] + diag[i] x[i] + sup[i] x[i+1] = rhs[i]
/// (indices modulo n, n >= 3, diagonally dominant) by Sherman-Morrison on the Thomas algorithm.
fn solve_cyclic(sub: &[f64], diag: &[f64], sup: &[f64], rhs: &[f64]) -> Vec<f64> {
    let n = diag.len();
    let alpha = sup[n - 1]; // row n-1, column 0
    let beta = sub[0]; // row 0, column n-1
    let gamma = -diag[0];
    let mut bb = diag.to_vec();
    bb[0] = diag[0] - gamma;
    bb[n - 1] = diag[n - 1] - alpha * beta / gamma;
    let x = solve_tridiagonal(sub, &bb, sup, rhs);
    let mut u = vec![0.0; n];
    u[0] = gamma;
    u[n - 1] = alpha;
    let z = solve_tridiagonal(sub, &bb, sup, &u);
    let fact = (x[0] + beta * x[n - 1] / gamma) / (1.0 + z[0] + beta * z[n - 1] / gamma);
    x.iter().zip(&z).map(|(xi, zi)| xi - fact * zi).collect()
}

/// Thomas algorithm; sub[0] and sup[n-1] are ignored.
fn solve_tridiagonal(sub: &[f64], diag: &[f64], sup: &[f64], rhs: &[f64]) -> Vec<f64> {
    let n = diag.len();
    let mut c = vec![0.0; n];
    let mut d = vec![0.0; n];
    c[0] = sup[0] / diag[0];
    d[0] = rhs[0] / diag[0];
    for i in 1..n {
        let den = diag[i] - sub[i] * c[i - 1];
        c[i] = sup[i] / den;
        d[i] = (rhs[i] - sub[i] * d[i - 1]) / den;
    }
    let mut x = vec![0.0; n];
    x[n - 1] = d[n - 1];
    for i in (0..n - 1).rev() {
        x[i] = d[i] - c[i] * x[i + 1];
    }
    x
}

/// Five-point Gauss-Legendre nodes and weights on [0, 1].
pub(super) const GL5: [(f64, f64); 5] = [
    (0.5, 0.284_444_444_444_444_44),
    (0.5 - 0.5 * 0.538_469_310_105_683_1, 0.239_314_335_249_683_23),
    (0.5 + 0.5 * 0.538_469_310_105_683_1, 0.239_314_335_249_683_23),
    (0.5 - 0.5 * 0.906_179_845_938_664, 0.118_463_442_528_094_54),
    (0.5 + 0.5 * 0.906_179_845_938_664, 0.118_463_442_528_094_54),
];

/// The closed spline through a cleaned loop, parametrised by cumulative chord length.
struct Spline {
    x: Coord,
    y: Coord,
    h: Vec<f64>,
}

impl Spline {
    fn speed(&self, i: usize, u: f64) -> f64 {
        let (_, dx, _) = self.x.eval(i, self.h[i], u);
        let (_, dy, _) = self.y.eval(i, self.h[i], u);
        dx.hypot(dy)
    }

    /// Arc length along interval i from 0 to u.
    fn arc(&self, i: usize, u: f64) -> f64 {
        GL5.iter().map(|&(node, w)| w * self.speed(i, node * u)).sum::<f64>() * u
    }

    /// The parameter u in [0, h_i] at arc length `a` into interval i of arc length `len`: Newton on
    /// the arc length, safeguarded by bisection.
    fn param_at(&self, i: usize, a: f64, len: f64) -> f64 {
        let h = self.h[i];
        if len <= 0.0 {
            return 0.0;
        }
        let (mut lo, mut hi) = (0.0, h);
        let mut u = (h * a / len).clamp(0.0, h);
        for _ in 0..40 {
            let f = self.arc(i, u) - a;
            if f.abs() <= 1e-11 * (1.0 + len) {
                break;
            }
            if f > 0.0 {
                hi = u;
            } else {
                lo = u;
            }
            let v = self.speed(i, u);
            let next = u - f / v;
            u = if v > 1e-9 && next > lo && next < hi { next } else { 0.5 * (lo + hi) };
        }
        u
    }
}

/// Cleans, fits and resamples a closed loop of waypoints: the points (point k at s = k * ds) and ds.
pub(super) fn resample_closed(waypoints: &[Waypoint]) -> Result<(Vec<TrackPoint>, f64), TrackError> {
    validate(waypoints, |i| format!("waypoint {i}"))?;
    let pts = clean(waypoints);
    if pts.len() < MIN_WAYPOINTS {
        return Err(TrackError::TooFewPoints { found: pts.len(), min: MIN_WAYPOINTS });
    }
    let n = pts.len();
    let h: Vec<f64> = (0..n).map(|i| dist(&pts[i], &pts[(i + 1) % n])).collect();
    let spline = Spline {
        x: Coord::fit(pts.iter().map(|p| p.x).collect(), &h),
        y: Coord::fit(pts.iter().map(|p| p.y).collect(), &h),
        h,
    };
    let lens: Vec<f64> = (0..n).map(|i| spline.arc(i, spline.h[i])).collect();
    let length: f64 = lens.iter().sum();
    if !length.is_finite() || length > MAX_LENGTH {
        return Err(TrackError::Degenerate { message: format!("loop length {length} m is beyond {MAX_LENGTH} m") });
    }
    if length < MIN_LENGTH {
        return Err(TrackError::Degenerate { message: format!("loop length {length:.3} m is below {MIN_LENGTH} m") });
    }
    let count = ((length / TRACK_DS).round() as usize).max(MIN_RESAMPLED);
    let ds = length / count as f64;
    let mut out = Vec::with_capacity(count);
    let mut i = 0;
    let mut start = 0.0;
    for k in 0..count {
        let s = k as f64 * ds;
        while i + 1 < n && start + lens[i] <= s {
            start += lens[i];
            i += 1;
        }
        let hi = spline.h[i];
        let u = spline.param_at(i, s - start, lens[i]);
        let (x, dx, ddx) = spline.x.eval(i, hi, u);
        let (y, dy, ddy) = spline.y.eval(i, hi, u);
        let speed = dx.hypot(dy);
        let curvature = if speed > 1e-9 { (dx * ddy - dy * ddx) / (speed * speed * speed) } else { 0.0 };
        let f = (u / hi).clamp(0.0, 1.0);
        let (a, b) = (&pts[i], &pts[(i + 1) % n]);
        out.push(TrackPoint {
            s,
            x,
            y,
            heading: dy.atan2(dx),
            curvature: curvature.clamp(-MAX_ABS_CURVATURE, MAX_ABS_CURVATURE),
            width_left: a.width_left + f * (b.width_left - a.width_left),
            width_right: a.width_right + f * (b.width_right - a.width_right),
        });
    }
    smooth_curvature(&mut out, ds, CURVATURE_SMOOTHING);
    let finite =
        |p: &TrackPoint| [p.x, p.y, p.heading, p.curvature, p.width_left, p.width_right].iter().all(|v| v.is_finite());
    if !out.iter().all(finite) {
        return Err(TrackError::Degenerate {
            message: "the fitted line is not finite (coordinates too large?)".into(),
        });
    }
    Ok((out, ds))
}

/// Circular moving average of the curvature over about `window` metres.
fn smooth_curvature(points: &mut [TrackPoint], ds: f64, window: f64) {
    let n = points.len();
    let half = ((0.5 * window / ds).round() as usize).min((n - 1) / 2);
    if half == 0 {
        return;
    }
    let raw: Vec<f64> = points.iter().map(|p| p.curvature).collect();
    let width = (2 * half + 1) as f64;
    let mut sum: f64 = (0..=2 * half).map(|j| raw[(j + n - half) % n]).sum();
    for (k, p) in points.iter_mut().enumerate() {
        p.curvature = sum / width;
        sum += raw[(k + half + 1) % n] - raw[(k + n - half) % n];
    }
}
