//! Segmentation of a resampled line into straights and left and right curves.
//!
//! Planners switch behaviour by primitive (attack on a straight, hold the line in a curve), so they
//! need the few long pieces a driver would name, not every wiggle of the curvature. Points are
//! classified by [`STRAIGHT_CURVATURE`]; runs shorter than [`MIN_SEGMENT_LENGTH`] are then merged,
//! shortest first: a short run between two runs of the same kind fuses the three (a kink in a
//! straight, a lift in a double-apex corner); a short run between two different kinds is split
//! between them at its middle (the zero crossing of an S, a clothoid's tail). A short curve that turns
//! by [`MIN_CORNER_ANGLE`] or more is a real corner (a tight 90-degree street corner is ~20 m long)
//! and is kept.

use super::{MIN_CORNER_ANGLE, MIN_SEGMENT_LENGTH, STRAIGHT_CURVATURE, Segment, SegmentKind, TrackPoint};

fn classify(curvature: f64) -> SegmentKind {
    if curvature.abs() < STRAIGHT_CURVATURE {
        SegmentKind::Straight
    } else if curvature > 0.0 {
        SegmentKind::LeftCurve
    } else {
        SegmentKind::RightCurve
    }
}

/// A run of points `start..start + len` (indices modulo n) of one kind.
#[derive(Debug, Clone, Copy)]
struct Run {
    kind: SegmentKind,
    start: usize,
    len: usize,
    /// Heading change over the run, rad.
    turn: f64,
}

/// The segmentation of `points` (uniform spacing `ds`, closed); never empty.
pub(super) fn segment(points: &[TrackPoint], ds: f64) -> Vec<Segment> {
    let n = points.len();
    let kinds: Vec<SegmentKind> = points.iter().map(|p| classify(p.curvature)).collect();
    let Some(first) = (0..n).find(|&i| kinds[i] != kinds[(i + n - 1) % n]) else {
        return vec![whole(points, kinds.first().copied().unwrap_or(SegmentKind::Straight), ds)];
    };
    let turn =
        |start: usize, len: usize| -> f64 { (0..len).map(|j| points[(start + j) % n].curvature).sum::<f64>() * ds };
    let mut runs = Vec::new();
    let mut k = 0;
    while k < n {
        let start = (first + k) % n;
        let kind = kinds[start];
        let mut len = 1;
        while k + len < n && kinds[(first + k + len) % n] == kind {
            len += 1;
        }
        runs.push(Run { kind, start, len, turn: turn(start, len) });
        k += len;
    }
    while runs.len() > 1 {
        let short = runs
            .iter()
            .enumerate()
            .filter(|(_, r)| {
                (r.len as f64) * ds < MIN_SEGMENT_LENGTH
                    && (r.kind == SegmentKind::Straight || r.turn.abs() < MIN_CORNER_ANGLE)
            })
            .min_by_key(|(_, r)| r.len)
            .map(|(i, _)| i);
        let Some(i) = short else { break };
        let m = runs.len();
        if m == 2 {
            let other = runs[1 - i];
            return vec![whole(points, other.kind, ds)];
        }
        // Rotate so that the neighbours are at 0 and 2 and the short run at 1.
        runs.rotate_left((i + m - 1) % m);
        let (prev, mid, next) = (runs[0], runs[1], runs[2]);
        if prev.kind == next.kind {
            runs[0].len = prev.len + mid.len + next.len;
            runs[0].turn = prev.turn + mid.turn + next.turn;
            if runs[0].len >= n {
                return vec![whole(points, prev.kind, ds)];
            }
            runs.drain(1..3);
        } else {
            let half = mid.len / 2;
            let first_half = turn(mid.start, half);
            runs[0].len += half;
            runs[0].turn += first_half;
            runs[2].start = (mid.start + half) % n;
            runs[2].len += mid.len - half;
            runs[2].turn += mid.turn - first_half;
            runs.remove(1);
        }
    }
    if runs.len() == 1 {
        return vec![whole(points, runs[0].kind, ds)];
    }
    let mut segments: Vec<Segment> = runs
        .iter()
        .map(|r| {
            let max_curvature = (0..r.len).map(|j| points[(r.start + j) % n].curvature).fold(0.0, pick_larger);
            let (s_start, s_end) = if r.start + r.len > n {
                ((r.start as f64 - n as f64) * ds, (r.start + r.len - n) as f64 * ds)
            } else {
                (r.start as f64 * ds, (r.start + r.len) as f64 * ds)
            };
            Segment { kind: r.kind, s_start, s_end, max_curvature }
        })
        .collect();
    segments.sort_by(|a, b| a.s_start.total_cmp(&b.s_start));
    segments
}

/// The signed value of larger magnitude.
fn pick_larger(a: f64, b: f64) -> f64 {
    if b.abs() > a.abs() { b } else { a }
}

fn whole(points: &[TrackPoint], kind: SegmentKind, ds: f64) -> Segment {
    let max_curvature = points.iter().map(|p| p.curvature).fold(0.0, pick_larger);
    Segment { kind, s_start: 0.0, s_end: points.len() as f64 * ds, max_curvature }
}

/// The segment containing the wrapped arc length `s` (`segments` sorted as built above, non-empty).
pub(super) fn find(segments: &[Segment], s: f64) -> &Segment {
    let i = segments.partition_point(|g| g.s_end <= s);
    // Past the last segment's end is the part of the first segment before the line.
    segments.get(i).unwrap_or(&segments[0])
}
