//! The embedded default circuit: a Macau-like street circuit built from straights and circular arcs
//! joined by short clothoids, closed exactly.
//!
//! Why a built-in track: the planners, the simulator and the tests need a circuit that is always
//! there, has the features that stress a racing planner (a long flat-out straight, a slow hairpin,
//! a fast sweeper, a chicane, a narrow twisty section) at known places, and whose geometry is exact,
//! so a test can say "the hairpin is at s = ..." and "the straight is this long".
//!
//! Construction: each arc of the table below is entered and left through a clothoid (curvature
//! linear in arc length) of the given transition length, so curvature is continuous and the steering
//! never has to jump; an arc of radius R turning by angle A with transition T has a constant-radius
//! part A R - T long and turns by exactly A. The heading closes by giving the last corner
//! (Fisherman's) whatever angle makes the total exactly +360 degrees; the position closes by solving
//! the lengths of the two straights marked "solved" (a 2 x 2 linear system: their headings do not
//! depend on their lengths). The loop therefore closes to rounding error.
//!
//! Anticlockwise, starting at the west end of the main straight heading east (+x):
//!
//! | #  | piece             | geometry                                    | width  |
//! |----|-------------------|---------------------------------------------|--------|
//! | 1  | Main straight     | straight, solved: 1570.0 m                  | 12 m   |
//! | 2  | Lisboa            | left 90 deg, R 30 m, transitions 20 m       | 12 m   |
//! | 3  | Avenida           | straight 350 m                              | 12 m   |
//! | 4  | Mandarin sweeper  | left 60 deg, R 250 m, transitions 40 m (fast) | 12 m |
//! | 5  | Boulevard         | straight 700 m                              | 12 m   |
//! | 6  | Chicane right     | right 40 deg, R 45 m, transitions 12 m      | 12 m   |
//! | 7  | Chicane left      | left 40 deg, R 45 m, transitions 12 m       | 12 m   |
//! | 8  | Hill approach     | straight 200 m                              | 12 m   |
//! | 9  | Moorish           | left 30 deg, R 45 m, transitions 12 m       | 8 m    |
//! | 10 | Hill climb        | straight 300 m                              | 8 m    |
//! | 11 | Solitude right    | right 60 deg, R 35 m, transitions 12 m      | 8 m    |
//! | 12 | Solitude left     | left 60 deg, R 35 m, transitions 12 m       | 8 m    |
//! | 13 | Maternity         | straight 200 m                              | 8 m    |
//! | 14 | Police            | right 90 deg, R 25 m, transitions 12 m      | 8 m    |
//! | 15 | Melco approach    | straight 70 m                               | 8 m    |
//! | 16 | Melco hairpin     | left 180 deg, R 12 m, transitions 10 m      | 8 m    |
//! | 17 | Descent           | straight 160 m                              | 8 m    |
//! | 18 | Donna Maria right | right 45 deg, R 30 m, transitions 12 m      | 8 m    |
//! | 19 | Donna Maria left  | left 45 deg, R 30 m, transitions 12 m       | 8 m    |
//! | 20 | Reservoir         | straight, solved: 1024.2 m                  | 12 m   |
//! | 21 | Fisherman's       | left, closing angle (90.0 deg), R 50 m, transitions 20 m | 12 m |
//!
//! Total 5431.4 m. With `VehicleParams::metagrandprix()` the envelope reaches the 61 m/s (220 km/h)
//! top speed on the main straight, the Boulevard and the Reservoir, takes the sweeper at 52 m/s
//! (189 km/h) and the hairpin at 11.5 m/s; a lap of the envelope is 133.8 s. The two legs of the
//! hairpin run 24 m apart (16 m between the edges of the 8 m road).
//!
//! Widths change over [`WIDTH_RAMP`] metres centred on the piece boundary, with a smooth (C1) blend.
//! The exact figures (length, solved lengths) are asserted by the tests of the track module.

use std::f64::consts::TAU;

use super::spline::GL5;
use super::{TRACK_DS, Track, TrackPoint};
use crate::math::wrap_angle;

/// Length of a width change, m.
pub(super) const WIDTH_RAMP: f64 = 30.0;

/// Geometry of a piece.
#[derive(Debug, Clone, Copy)]
pub(super) enum Geom {
    /// A straight of the given length, m.
    Straight(f64),
    /// A straight whose length is solved so that the loop closes in position.
    Solved,
    /// An arc of `radius` m turning by `angle` degrees (left positive), entered and left through
    /// clothoids of `transition` m.
    Arc { radius: f64, angle: f64, transition: f64 },
    /// An arc whose angle is solved so that the loop closes in heading.
    ClosingArc { radius: f64, transition: f64 },
}

/// One row of the piece table.
#[derive(Debug, Clone, Copy)]
pub(super) struct Piece {
    /// The corner or straight's name (read by the tests' messages).
    #[cfg_attr(not(test), allow(dead_code))]
    pub name: &'static str,
    pub geom: Geom,
    /// Total road width, m, split evenly either side of the line.
    pub width: f64,
}

const fn straight(name: &'static str, length: f64, width: f64) -> Piece {
    Piece { name, geom: Geom::Straight(length), width }
}

const fn arc(name: &'static str, radius: f64, angle: f64, transition: f64, width: f64) -> Piece {
    Piece { name, geom: Geom::Arc { radius, angle, transition }, width }
}

/// Wide sections, m.
const WIDE: f64 = 12.0;
/// The twisty hill section, m.
const NARROW: f64 = 8.0;

/// The piece table (see the module documentation).
pub(super) const PIECES: &[Piece] = &[
    Piece { name: "Main straight", geom: Geom::Solved, width: WIDE },
    arc("Lisboa", 30.0, 90.0, 20.0, WIDE),
    straight("Avenida", 350.0, WIDE),
    arc("Mandarin sweeper", 250.0, 60.0, 40.0, WIDE),
    straight("Boulevard", 700.0, WIDE),
    arc("Chicane right", 45.0, -40.0, 12.0, WIDE),
    arc("Chicane left", 45.0, 40.0, 12.0, WIDE),
    straight("Hill approach", 200.0, WIDE),
    arc("Moorish", 45.0, 30.0, 12.0, NARROW),
    straight("Hill climb", 300.0, NARROW),
    arc("Solitude right", 35.0, -60.0, 12.0, NARROW),
    arc("Solitude left", 35.0, 60.0, 12.0, NARROW),
    straight("Maternity", 200.0, NARROW),
    arc("Police", 25.0, -90.0, 12.0, NARROW),
    straight("Melco approach", 70.0, NARROW),
    arc("Melco hairpin", 12.0, 180.0, 10.0, NARROW),
    straight("Descent", 160.0, NARROW),
    arc("Donna Maria right", 30.0, -45.0, 12.0, NARROW),
    arc("Donna Maria left", 30.0, 45.0, 12.0, NARROW),
    Piece { name: "Reservoir", geom: Geom::Solved, width: WIDE },
    Piece { name: "Fisherman's", geom: Geom::ClosingArc { radius: 50.0, transition: 20.0 }, width: WIDE },
];

/// A stretch of linearly varying curvature (a straight, an arc or a clothoid).
#[derive(Debug, Clone, Copy)]
pub(super) struct Element {
    /// Index into [`PIECES`].
    pub piece: usize,
    /// Arc length, m.
    pub length: f64,
    /// Curvature at the start and the end, 1/m.
    pub k0: f64,
    pub k1: f64,
}

impl Element {
    fn curvature(&self, u: f64) -> f64 {
        if self.length > 0.0 { self.k0 + (self.k1 - self.k0) * u / self.length } else { self.k0 }
    }

    /// Heading change after `u` metres, rad.
    fn turn(&self, u: f64) -> f64 {
        if self.length > 0.0 { self.k0 * u + (self.k1 - self.k0) * u * u / (2.0 * self.length) } else { 0.0 }
    }

    /// Pose after `u` metres from the start pose (x, y, heading).
    fn advance(&self, (x, y, th): (f64, f64, f64), u: f64) -> (f64, f64, f64) {
        let end_th = th + self.turn(u);
        if self.k0 == self.k1 {
            let k = self.k0;
            if k.abs() < 1e-12 {
                return (x + u * th.cos(), y + u * th.sin(), end_th);
            }
            return (x + (end_th.sin() - th.sin()) / k, y - (end_th.cos() - th.cos()) / k, end_th);
        }
        // A clothoid: composite 5-point Gauss-Legendre on sub-intervals of at most 2 m (the heading
        // is quadratic in u, so this is exact to rounding for any transition used here).
        let m = (u / 2.0).ceil().max(1.0) as usize;
        let h = u / m as f64;
        let (mut dx, mut dy) = (0.0, 0.0);
        for j in 0..m {
            for &(node, w) in &GL5 {
                let v = (j as f64 + node) * h;
                let a = th + self.turn(v);
                dx += w * h * a.cos();
                dy += w * h * a.sin();
            }
        }
        (x + dx, y + dy, end_th)
    }
}

/// The elements of an arc turning by `angle` rad with `radius` and `transition` m.
fn arc_elements(piece: usize, radius: f64, angle: f64, transition: f64, out: &mut Vec<Element>) {
    let k = angle.signum() / radius;
    let body = (angle.abs() * radius - transition).max(0.0);
    out.push(Element { piece, length: transition, k0: 0.0, k1: k });
    out.push(Element { piece, length: body, k0: k, k1: k });
    out.push(Element { piece, length: transition, k0: k, k1: 0.0 });
}

/// The closed layout: elements with solved lengths, and the start arc length of every piece.
#[derive(Debug, Clone)]
#[cfg_attr(not(test), allow(dead_code))]
pub(super) struct Layout {
    pub elements: Vec<Element>,
    /// Solved straight lengths, m, in table order.
    pub solved: Vec<f64>,
    /// Solved closing angle, rad.
    pub closing_angle: f64,
}

impl Layout {
    /// Solves the table: the closing angle first (headings do not depend on straight lengths), then
    /// the two solved straights from the end position with both at zero length.
    pub(super) fn solve() -> Layout {
        let fixed_turn: f64 = PIECES
            .iter()
            .map(|p| match p.geom {
                Geom::Arc { angle, .. } => angle.to_radians(),
                _ => 0.0,
            })
            .sum();
        let closing_angle = TAU - fixed_turn;
        let build = |solved: &[f64]| {
            let mut elements = Vec::new();
            let mut next_solved = solved.iter();
            for (i, p) in PIECES.iter().enumerate() {
                match p.geom {
                    Geom::Straight(length) => elements.push(Element { piece: i, length, k0: 0.0, k1: 0.0 }),
                    Geom::Solved => {
                        let length = next_solved.next().copied().unwrap_or(0.0);
                        elements.push(Element { piece: i, length, k0: 0.0, k1: 0.0 });
                    }
                    Geom::Arc { radius, angle, transition } => {
                        arc_elements(i, radius, angle.to_radians(), transition, &mut elements)
                    }
                    Geom::ClosingArc { radius, transition } => {
                        arc_elements(i, radius, closing_angle, transition, &mut elements)
                    }
                }
            }
            elements
        };
        // End position with both solved straights at zero length, and their headings.
        let trial = build(&[0.0, 0.0]);
        let mut pose = (0.0, 0.0, 0.0);
        let mut dirs = Vec::new();
        for e in &trial {
            if matches!(PIECES[e.piece].geom, Geom::Solved) {
                dirs.push(pose.2);
            }
            pose = e.advance(pose, e.length);
        }
        let (ua, ub) = match dirs.as_slice() {
            [a, b] => ((a.cos(), a.sin()), (b.cos(), b.sin())),
            _ => ((1.0, 0.0), (0.0, 1.0)),
        };
        // pose + A ua + B ub = 0 by Cramer's rule.
        let det = ua.0 * ub.1 - ua.1 * ub.0;
        let a = (-pose.0 * ub.1 + pose.1 * ub.0) / det;
        let b = (-ua.0 * pose.1 + ua.1 * pose.0) / det;
        let solved = vec![a, b];
        Layout { elements: build(&solved), solved, closing_angle }
    }

    pub(super) fn length(&self) -> f64 {
        self.elements.iter().map(|e| e.length).sum()
    }

    /// Start arc length of every piece, m, and the loop length last.
    pub(super) fn piece_starts(&self) -> Vec<f64> {
        let mut starts = vec![0.0; PIECES.len() + 1];
        let mut s = 0.0;
        for e in &self.elements {
            s += e.length;
            starts[e.piece + 1] = s;
        }
        starts
    }

    /// Total road width at arc length `s` in [0, length], m.
    fn width_at(&self, s: f64, starts: &[f64]) -> f64 {
        let mut w = PIECES.first().map_or(WIDE, |p| p.width);
        for i in 1..PIECES.len() {
            let delta = PIECES[i].width - PIECES[i - 1].width;
            if delta != 0.0 {
                w += delta * smoothstep((s - starts[i]) / WIDTH_RAMP + 0.5);
            }
        }
        w
    }

    /// Samples the loop at `count` uniform steps: (x, y, heading, curvature, width) per point, and
    /// the end pose reached at s = length (for the closure test).
    pub(super) fn sample(&self, count: usize) -> (Vec<TrackPoint>, f64, (f64, f64, f64)) {
        let length = self.length();
        let ds = length / count as f64;
        let starts = self.piece_starts();
        let mut out = Vec::with_capacity(count);
        let mut pose = (0.0, 0.0, 0.0);
        let mut e_start = 0.0;
        let mut idx = 0;
        for k in 0..count {
            let s = k as f64 * ds;
            while idx + 1 < self.elements.len() && e_start + self.elements[idx].length <= s {
                pose = self.elements[idx].advance(pose, self.elements[idx].length);
                e_start += self.elements[idx].length;
                idx += 1;
            }
            let e = &self.elements[idx];
            let u = s - e_start;
            let (x, y, th) = e.advance(pose, u);
            let half = 0.5 * self.width_at(s, &starts);
            out.push(TrackPoint {
                s,
                x,
                y,
                heading: wrap_angle(th),
                curvature: e.curvature(u),
                width_left: half,
                width_right: half,
            });
        }
        for e in &self.elements[idx..] {
            pose = e.advance(pose, e.length);
        }
        (out, ds, pose)
    }
}

/// C1 blend from 0 (x <= 0) to 1 (x >= 1).
fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl Track {
    /// The embedded default circuit, named "builtin": a Macau-like anticlockwise street circuit of
    /// 5.43 km with a 1.57 km main straight, a second 1.02 km straight, the 12 m Melco hairpin, a
    /// 250 m fast sweeper, a chicane and an 8 m wide twisty hill section (12 m elsewhere). Built from
    /// straights and clothoid-entered arcs and closed exactly; the piece table is in the source of
    /// `track/builtin.rs`. Curvature is the exact piecewise-linear one of the pieces (no smoothing).
    pub fn builtin() -> Track {
        let layout = Layout::solve();
        let count = ((layout.length() / TRACK_DS).round() as usize).max(super::spline::MIN_RESAMPLED);
        let (points, ds, _) = layout.sample(count);
        Track::from_samples("builtin", points, ds)
    }
}
