//! Track geometry: a closed centre (or race) line resampled at uniform arc length, with widths, a
//! smooth Frenet frame, and a segmentation into straights and curves.
//!
//! # Why this representation
//!
//! Every consumer asks the same few questions many times per step: "where am I along the lap and how
//! far off the line" ([`Track::project`]), "where is the point `d` metres left of the line at `s`"
//! ([`Track::to_world`]), "how wide is the road here and how sharp is what comes next"
//! ([`Track::sample`], [`Track::max_curvature_ahead`]). A loop sampled at a uniform spacing of about
//! [`TRACK_DS`] = 1 m answers all of them by indexing instead of searching: the point before `s` is
//! `floor(s / ds)`, and the speed envelope of [`crate::reference`] shares the same grid.
//!
//! Input files are noisy polylines (the Macau path has 8 m spacing around a 5.3 m hairpin), so the
//! loaders fit a closed periodic cubic spline through the points by chord length, resample it at
//! arc length, take heading and curvature from the spline's derivatives (not from finite differences
//! of the noisy points) and smooth the curvature with a ~5 m moving average
//! ([`CURVATURE_SMOOTHING`]). An interpolating spline keeps the line exactly through the surveyed
//! points, so narrow corners keep their true radius (5.3 m at the Macau hairpin); the light filter
//! only damps the knot-to-knot ripple of the spline's second derivative, which would otherwise make
//! the speed envelope brake for nothing. Widths are interpolated linearly between the input points.
//!
//! A recording of a lap that runs on past its own start (the Macau path overlaps its first 59 m)
//! is trimmed before fitting, so the loop does not double back at the join (see
//! [`Track::from_waypoints`]).
//!
//! # Frenet frame
//!
//! Between two resampled points the line is the straight chord, and the left normal is the
//! normalised linear blend of the two points' normals. [`Track::to_world`] offsets along that
//! blended normal and [`Track::project`] inverts it exactly (a quadratic per chord), so
//! `project(to_world(s, d))` returns `(s, d)` to rounding error on both sides of a curve. A plain
//! perpendicular projection onto chords would jump by up to `d * ds * curvature` at every vertex on
//! the inside of a bend (0.3 m at a hairpin), which is visible noise for a controller.
//!
//! # Conventions
//!
//! Arc length `s` in metres from the first point, wrapped into `[0, length)`; lateral offset `d` in
//! metres, positive to the left of the direction of travel; heading in radians in `(-pi, pi]`,
//! anticlockwise from the world x axis; curvature in 1/m, positive when turning left.
//!
//! The built-in circuit ([`Track::builtin`]) is documented, with its piece table, in the private
//! `builtin` submodule and summarised on [`Track::builtin`].

mod builtin;
mod load;
mod segment;
mod spline;

use crate::math::wrap_angle;

pub use load::TrackError;
pub use spline::Waypoint;

/// Nominal spacing of the resampled points, m. The actual spacing [`Track::ds`] is `length / n`
/// for the integer `n` nearest to `length / TRACK_DS`, so the loop closes on a uniform grid.
pub const TRACK_DS: f64 = 1.0;

/// Curvature below which a point counts as straight, 1/m (a 400 m radius: at 200 km/h it needs
/// 7.7 m/s^2 of lateral grip, so the driver is still working, but at any lower speed it is flat out).
pub const STRAIGHT_CURVATURE: f64 = 1.0 / 400.0;

/// Shortest segment the segmentation keeps, m: shorter runs are merged into their neighbours, so a
/// clothoid tail or a zero crossing between two curves does not become a segment of its own.
pub const MIN_SEGMENT_LENGTH: f64 = 25.0;

/// A curve run shorter than [`MIN_SEGMENT_LENGTH`] is still kept as a curve when it turns the car by
/// at least this much, rad (10 degrees): a tight 90-degree street corner is short but not a kink.
pub const MIN_CORNER_ANGLE: f64 = 10.0 * std::f64::consts::PI / 180.0;

/// Length of the moving average applied to the curvature of loaded tracks, m.
pub const CURVATURE_SMOOTHING: f64 = 5.0;

/// Half-width of the hinted projection search window, in points (~60 m either side).
const HINT_WINDOW: usize = 60;

/// A hinted projection is accepted when it lands this close to the road edge (m beyond the local
/// half-width) or closer; farther off, a global search makes sure no other part of the loop is nearer.
const HINT_ACCEPT_MARGIN: f64 = 3.0;

/// One resampled point of the line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    /// Arc length from the first point, m.
    pub s: f64,
    /// World x, m.
    pub x: f64,
    /// World y, m.
    pub y: f64,
    /// Direction of travel, rad in (-pi, pi].
    pub heading: f64,
    /// Signed curvature, 1/m, positive turning left.
    pub curvature: f64,
    /// Distance from the line to the left edge, m.
    pub width_left: f64,
    /// Distance from the line to the right edge, m.
    pub width_right: f64,
}

/// Position relative to the line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frenet {
    /// Arc length of the foot point, m in [0, length).
    pub s: f64,
    /// Lateral offset, m, positive to the left of the line.
    pub d: f64,
    /// Index of the resampled point at or before `s`: pass it back as the hint of the next
    /// [`Track::project`] call.
    pub index: usize,
}

/// What a stretch of the line is (the wire's type: the switcher's scenes carry it): straight where
/// |curvature| stays below [`STRAIGHT_CURVATURE`] (after merging short pieces), else a left or right curve.
pub use lap_proto::SegmentKind;

/// A maximal stretch of one [`SegmentKind`].
///
/// Segments are sorted and contiguous: `segments[i].s_end == segments[i + 1].s_start`. The first
/// segment is the one that contains `s = 0`; when it started before the line its `s_start` is
/// negative (it begins at `s_start + length`), and the last segment then ends at
/// `segments[0].s_start + length`. So a straight through the start line is one segment, not two.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// What the stretch is.
    pub kind: SegmentKind,
    /// Arc length where it starts, m (negative only for the first segment, see above).
    pub s_start: f64,
    /// Arc length where it ends (exclusive), m.
    pub s_end: f64,
    /// The signed curvature of largest magnitude in the stretch, 1/m.
    pub max_curvature: f64,
}

impl Segment {
    /// Length of the stretch, m.
    pub fn length(&self) -> f64 {
        self.s_end - self.s_start
    }
}

/// Per-point geometry the projection reads: position and unit left normal, packed for the scan.
#[derive(Debug, Clone, Copy)]
struct Geo {
    x: f64,
    y: f64,
    nx: f64,
    ny: f64,
}

/// A closed loop resampled at uniform spacing; the last point connects to the first.
///
/// Invariants (held by every constructor): at least 8 points, point `k` at
/// `s = k * ds`, `length = n * ds`, all values finite, widths non-negative.
#[derive(Clone)]
pub struct Track {
    name: String,
    ds: f64,
    length: f64,
    points: Vec<TrackPoint>,
    geo: Vec<Geo>,
    segments: Vec<Segment>,
    /// Sparse table of arg-max |curvature| over ranges of 2^level points, for O(1) range queries.
    curv_max: Vec<Vec<u32>>,
}

impl std::fmt::Debug for Track {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Track")
            .field("name", &self.name)
            .field("length", &self.length)
            .field("ds", &self.ds)
            .field("points", &self.points.len())
            .field("segments", &self.segments.len())
            .finish()
    }
}

impl Track {
    /// Builds a track from a closed polyline of waypoints (the last connects to the first), in the
    /// order of travel: drops consecutive duplicates (closer than 1 mm, including a closing copy of
    /// the first point), trims a recording that runs past its own start, fits a periodic cubic spline
    /// by chord length and resamples it at [`TRACK_DS`]. The loaders all end here.
    ///
    /// The trim: when the first points lie alongside the end of the polyline (within 5 m, heading the
    /// same way, before its last point), the recording overlapped its own start, and those first
    /// points are dropped so the loop joins the later pass where the two agree. A loop that closes
    /// properly (its first point beyond its last) is untouched.
    ///
    /// Errors: [`TrackError::Degenerate`] for a non-finite value, a negative width or a loop too
    /// short to resample; [`TrackError::TooFewPoints`] when fewer than 4 distinct points remain.
    pub fn from_waypoints(name: &str, waypoints: &[Waypoint]) -> Result<Track, TrackError> {
        let (points, ds) = spline::resample_closed(waypoints)?;
        Ok(Track::from_samples(name, points, ds))
    }

    /// Assembles a track from uniformly spaced samples (point `k` at `s = k * ds`); computes the
    /// normals, the segmentation and the curvature range table.
    fn from_samples(name: &str, points: Vec<TrackPoint>, ds: f64) -> Track {
        let length = ds * points.len() as f64;
        let geo = points.iter().map(|p| Geo { x: p.x, y: p.y, nx: -p.heading.sin(), ny: p.heading.cos() }).collect();
        let segments = segment::segment(&points, ds);
        let curv_max = build_curv_table(&points);
        Track { name: name.to_string(), ds, length, points, geo, segments, curv_max }
    }

    /// The track's name (file stem for loaded tracks, "builtin" for the embedded circuit).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Length of the loop, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Spacing of the points, m: `length / n` with `n = round(length / TRACK_DS)`, so within
    /// `0.5 / n` of [`TRACK_DS`].
    pub fn ds(&self) -> f64 {
        self.ds
    }

    /// The resampled points; point `k` is at `s = k * ds()`, and the last connects to the first.
    pub fn points(&self) -> &[TrackPoint] {
        &self.points
    }

    /// The segmentation into straights and curves (see [`Segment`] for the ordering).
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Wraps an arc length into [0, length), m. A non-finite `s` gives NaN.
    pub fn wrap_s(&self, s: f64) -> f64 {
        let r = s.rem_euclid(self.length);
        // rem_euclid can round up to the modulus itself for tiny negative inputs.
        if r >= self.length { 0.0 } else { r }
    }

    /// Shortest signed arc distance from `from_s` to `to_s` on the loop, m in (-L/2, L/2]:
    /// positive when `to_s` is ahead.
    pub fn signed_gap(&self, from_s: f64, to_s: f64) -> f64 {
        let g = self.wrap_s(to_s - from_s);
        if g > 0.5 * self.length { g - self.length } else { g }
    }

    /// Index of the point at or before the wrapped `s`, and the fraction in [0, 1] to the next one.
    /// A NaN `s` gives index 0 and a NaN fraction (so NaN results, never an out-of-range index).
    fn locate(&self, s: f64) -> (usize, f64) {
        let n = self.points.len();
        let f = self.wrap_s(s) / self.ds;
        // `as` saturates (NaN -> 0), and the `min` keeps rounding at the very end in range.
        let i = (f.floor() as usize).min(n - 1);
        (i, (f - i as f64).clamp(0.0, 1.0))
    }

    fn next(&self, i: usize) -> usize {
        if i + 1 == self.points.len() { 0 } else { i + 1 }
    }

    /// Position on the chord and normalised blended left normal at fraction `t` after point `i`.
    fn frame(&self, i: usize, t: f64) -> (f64, f64, f64, f64) {
        let a = self.geo[i];
        let b = self.geo[self.next(i)];
        let x = a.x + t * (b.x - a.x);
        let y = a.y + t * (b.y - a.y);
        let nx = a.nx + t * (b.nx - a.nx);
        let ny = a.ny + t * (b.ny - a.ny);
        // Adjacent normals differ by ds * curvature (< 1 rad for any drivable line), so the blend
        // never comes near zero length; the guard only protects against pathological input.
        let norm = nx.hypot(ny).max(1e-12);
        (x, y, nx / norm, ny / norm)
    }

    /// The line's point at arc length `s` (wrapped), linearly interpolated between the resampled
    /// points; the heading is that of the blended normal used by [`Track::to_world`].
    pub fn sample(&self, s: f64) -> TrackPoint {
        let (i, t) = self.locate(s);
        let a = &self.points[i];
        let b = &self.points[self.next(i)];
        let (x, y, nx, ny) = self.frame(i, t);
        TrackPoint {
            s: self.wrap_s(a.s + t * self.ds),
            x,
            y,
            heading: heading_of_normal(nx, ny),
            curvature: a.curvature + t * (b.curvature - a.curvature),
            width_left: a.width_left + t * (b.width_left - a.width_left),
            width_right: a.width_right + t * (b.width_right - a.width_right),
        }
    }

    /// World pose (x m, y m, heading rad) of the point `d` metres left of the line at arc length `s`.
    /// The heading is the line's direction there (an offset line is parallel to the line).
    pub fn to_world(&self, s: f64, d: f64) -> (f64, f64, f64) {
        let (i, t) = self.locate(s);
        let (x, y, nx, ny) = self.frame(i, t);
        (x + d * nx, y + d * ny, heading_of_normal(nx, ny))
    }

    /// Places another car seen from a car at `from` (its projection) with heading `from_yaw`: its
    /// projection, searched near where it should be (the distance ahead along our heading as the hint, so
    /// the search stays local), and its speed along the track from its world velocity (vx, vy).
    pub fn place(
        &self,
        from: &Frenet,
        from_pose: (f64, f64, f64),
        other: (f64, f64),
        velocity: (f64, f64),
    ) -> (Frenet, f64) {
        let n = self.points.len();
        let (sin, cos) = from_pose.2.sin_cos();
        let ahead = cos * (other.0 - from_pose.0) + sin * (other.1 - from_pose.1);
        let guess = (from.index as f64 + ahead / self.ds).rem_euclid(n as f64) as usize;
        let at = self.project(other.0, other.1, Some(guess.min(n - 1)));
        let heading = self.sample(at.s).heading;
        (at, velocity.0 * heading.cos() + velocity.1 * heading.sin())
    }

    /// Frenet coordinates of the world point (x, y): the inverse of [`Track::to_world`].
    ///
    /// With `hint` (the `index` of the previous result for the same car) only about 60 points either
    /// side are searched, which is the fast path (well under a microsecond); the result is accepted
    /// when its nearest point is inside that window and it lies within the road plus 3 m. Otherwise
    /// (no hint, a stale hint, a car far off the road) the whole loop is searched. A non-finite
    /// input gives `d = +inf`, so any off-track check fails safe, with `s` at the hint (or 0).
    pub fn project(&self, x: f64, y: f64, hint: Option<usize>) -> Frenet {
        let n = self.points.len();
        if !(x.is_finite() && y.is_finite()) {
            let index = hint.filter(|&h| h < n).unwrap_or(0);
            return Frenet { s: self.points[index].s, d: f64::INFINITY, index };
        }
        if let Some(h) = hint.filter(|&h| h < n)
            && 2 * HINT_WINDOW + 1 < n
        {
            let (near, offset) = self.nearest_in_window(x, y, h);
            if offset + 2 < HINT_WINDOW {
                let f = self.resolve(x, y, near);
                let p = &self.points[f.index];
                if f.d.abs() <= p.width_left.max(p.width_right) + HINT_ACCEPT_MARGIN {
                    return f;
                }
            }
        }
        let near = self.nearest_global(x, y);
        self.resolve(x, y, near)
    }

    /// Nearest point to (x, y) within [`HINT_WINDOW`] of `h`, and its distance in points from `h`.
    fn nearest_in_window(&self, x: f64, y: f64, h: usize) -> (usize, usize) {
        let n = self.geo.len();
        let start = (h + n - HINT_WINDOW) % n;
        let mut best = (f64::INFINITY, h, 0);
        for k in 0..=2 * HINT_WINDOW {
            let mut i = start + k;
            if i >= n {
                i -= n;
            }
            let g = &self.geo[i];
            let d2 = (g.x - x) * (g.x - x) + (g.y - y) * (g.y - y);
            if d2 < best.0 {
                best = (d2, i, k.abs_diff(HINT_WINDOW));
            }
        }
        (best.1, best.2)
    }

    /// Nearest point to (x, y) over the whole loop.
    fn nearest_global(&self, x: f64, y: f64) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (i, g) in self.geo.iter().enumerate() {
            let d2 = (g.x - x) * (g.x - x) + (g.y - y) * (g.y - y);
            if d2 < best.0 {
                best = (d2, i);
            }
        }
        best.1
    }

    /// Exact Frenet coordinates of (x, y) on the chords around point `near`: the chord whose fan of
    /// blended normals contains the point, with the smallest |d|. Falls back to point `near` itself
    /// when no nearby fan contains it (only far beyond a curve's centre, where the frame folds).
    fn resolve(&self, x: f64, y: f64, near: usize) -> Frenet {
        let n = self.geo.len();
        // (signed d, chord, t) of the best candidate so far.
        let mut best: Option<(f64, usize, f64)> = None;
        // The two chords either side of `near`: the fans there tile the plane around the vertex.
        for k in 0..4 {
            let i = (near + n + k - 2) % n;
            for t in self.fan_params(x, y, i).into_iter().flatten() {
                let (px, py, nx, ny) = self.frame(i, t);
                let d = (x - px) * nx + (y - py) * ny;
                if best.is_none_or(|(bd, _, _)| d.abs() < bd.abs()) {
                    best = Some((d, i, t));
                }
            }
        }
        match best {
            Some((d, i, t)) => {
                let s = self.wrap_s(self.points[i].s + t * self.ds);
                // The point at or before s: t = 1 belongs to the next chord.
                let index = if t >= 1.0 { self.next(i) } else { i };
                Frenet { s, d, index }
            }
            None => {
                // Signed by side, but the full distance, so an off-track check stays conservative.
                let g = &self.geo[near];
                let side = (x - g.x) * g.nx + (y - g.y) * g.ny;
                let d = (x - g.x).hypot(y - g.y).copysign(side);
                Frenet { s: self.points[near].s, d, index: near }
            }
        }
    }

    /// Fractions t in [0, 1] along chord `i` whose blended normal passes through (x, y): the roots of
    /// cross(N0 + t dN, q - t dP) = 0 with q = p - P0. At most two (two only beyond the centre of a
    /// curve).
    fn fan_params(&self, x: f64, y: f64, i: usize) -> [Option<f64>; 2] {
        let a = self.geo[i];
        let b = self.geo[self.next(i)];
        let (qx, qy) = (x - a.x, y - a.y);
        let (dpx, dpy) = (b.x - a.x, b.y - a.y);
        let (dnx, dny) = (b.nx - a.nx, b.ny - a.ny);
        let cross = |ux: f64, uy: f64, vx: f64, vy: f64| ux * vy - uy * vx;
        let qa = -cross(dnx, dny, dpx, dpy);
        let qb = cross(dnx, dny, qx, qy) - cross(a.nx, a.ny, dpx, dpy);
        let qc = cross(a.nx, a.ny, qx, qy);
        // Tolerance on t: a point exactly on a shared boundary ray belongs to both chords.
        const EPS: f64 = 1e-9;
        let accept = |t: f64| (t.is_finite() && (-EPS..=1.0 + EPS).contains(&t)).then_some(t.clamp(0.0, 1.0));
        let scale = qb.abs().max(qc.abs()).max(1e-300);
        if qa.abs() <= 1e-12 * scale {
            // Parallel normals (a straight chord): linear.
            return [accept(-qc / qb), None];
        }
        let disc = qb * qb - 4.0 * qa * qc;
        if disc < 0.0 {
            return [None, None];
        }
        // Numerically stable roots.
        let q = -0.5 * (qb + qb.signum() * disc.sqrt());
        let r1 = q / qa;
        let r2 = if q != 0.0 { qc / q } else { f64::NAN };
        [accept(r1), accept(r2)]
    }

    /// The segment containing arc length `s` (wrapped).
    pub fn segment_at(&self, s: f64) -> &Segment {
        segment::find(&self.segments, self.wrap_s(s))
    }

    /// How far the switcher looks ahead for the sharpest curve of a scene's [`Track::context`], m.
    pub const SCENE_PREVIEW_M: f64 = 200.0;

    /// Where on the track the point (x, y) is, as a scene snapshot tells the switcher.
    pub fn context(&self, x: f64, y: f64) -> lap_proto::TrackContext {
        let at = self.project(x, y, None);
        let p = self.sample(at.s);
        let preview = Self::SCENE_PREVIEW_M;
        lap_proto::TrackContext {
            s: at.s.clamp(0.0, self.length),
            d: at.d,
            track_length: self.length,
            segment: self.segment_at(at.s).kind,
            curvature_ahead: self.max_curvature_ahead(at.s, preview),
            preview_m: preview,
            width_left: p.width_left,
            width_right: p.width_right,
        }
    }

    /// The signed curvature of largest magnitude over [s, s + preview], 1/m; `preview` in metres is
    /// clamped to [0, length] (a NaN preview counts as 0).
    pub fn max_curvature_ahead(&self, s: f64, preview: f64) -> f64 {
        let preview = if preview.is_nan() { 0.0 } else { preview.clamp(0.0, self.length) };
        let start = self.sample(s).curvature;
        let end = self.sample(s + preview).curvature;
        let mut best = if end.abs() > start.abs() { end } else { start };
        if !best.is_finite() {
            return best;
        }
        // Points strictly inside (s, s + preview): indices first..first+count, wrapping.
        let n = self.points.len();
        let s0 = self.wrap_s(s);
        let first = (s0 / self.ds).floor() as usize + 1;
        let last_excl = ((s0 + preview) / self.ds).ceil() as usize;
        let count = last_excl.saturating_sub(first).min(n);
        if count > 0 {
            let lo = first % n;
            let hi = lo + count - 1;
            let k = if hi < n {
                self.range_argmax(lo, hi)
            } else {
                let a = self.range_argmax(lo, n - 1);
                let b = self.range_argmax(0, hi - n);
                if self.points[b].curvature.abs() > self.points[a].curvature.abs() { b } else { a }
            };
            let c = self.points[k].curvature;
            if c.abs() > best.abs() {
                best = c;
            }
        }
        best
    }

    /// Index of the largest |curvature| among points lo..=hi (lo <= hi < n).
    fn range_argmax(&self, lo: usize, hi: usize) -> usize {
        let len = hi - lo + 1;
        let level = (usize::BITS - 1 - len.leading_zeros()) as usize;
        let row = &self.curv_max[level];
        let a = row[lo] as usize;
        let b = row[hi + 1 - (1 << level)] as usize;
        if self.points[b].curvature.abs() > self.points[a].curvature.abs() { b } else { a }
    }
}

/// Heading of the direction whose left normal is (nx, ny), rad in (-pi, pi].
fn heading_of_normal(nx: f64, ny: f64) -> f64 {
    wrap_angle((-nx).atan2(ny))
}

/// Sparse table for range arg-max of |curvature|: level j holds, for each start k, the index of the
/// largest |curvature| among points k..k + 2^j.
fn build_curv_table(points: &[TrackPoint]) -> Vec<Vec<u32>> {
    let n = points.len();
    let mut table: Vec<Vec<u32>> = vec![(0..n as u32).collect()];
    let mut width = 1usize;
    while 2 * width <= n {
        let Some(prev) = table.last() else { break };
        let row: Vec<u32> = (0..=n - 2 * width)
            .map(|k| {
                let a = prev[k];
                let b = prev[k + width];
                if points[b as usize].curvature.abs() > points[a as usize].curvature.abs() { b } else { a }
            })
            .collect();
        table.push(row);
        width *= 2;
    }
    table
}

#[cfg(test)]
mod tests;
