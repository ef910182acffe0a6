//! From a lanelet network to the planner's road: the route the ego drives, as a [`Track`].
//!
//! The route starts at the lanelet under the ego (where lanes fork under it, the branch that leads to the
//! goal) and follows successors towards the goal (the shortest chain of lanelets that reaches it, else
//! the straightest successor at each fork), far enough for the whole problem, plus some road behind the
//! ego for the cars that follow it. Where the goal lies only beyond a lane change (a lane beside the
//! ego's, the ego's own turning off), the route runs along the goal's lane instead, back to beside the
//! ego, which starts off its line and changes lanes as the planner sees fit. Its line is the centre of
//! the route's lanes; its widths reach to the outer bounds of the neighbours on either side, whichever
//! way they run, since the scenario's road boundary encloses them all (overtaking in an oncoming lane
//! is legal driving there).
//!
//! The planner's track is a closed loop (every consumer does its arithmetic modulo the length), so the
//! open route is closed here: straight on for [`EXTENSION_M`] at both ends, then out to a circle that
//! encloses everything by [`CLEARANCE_M`] and round it. The planner never gets near the closing leg (the
//! problem ends long before), and no point of the route is nearer to it than to the route.

use std::collections::{HashMap, HashSet, VecDeque};

use lap_planner::track::{Track, Waypoint};

use super::scenario::{GoalPosition, Lanelet, Point, Scenario, Shape, outline, polygon_contains};

/// Straight road added at both ends of the route, m.
pub const EXTENSION_M: f64 = 150.0;
/// Least distance from the route to the leg that closes the loop, m.
pub const CLEARANCE_M: f64 = 200.0;
/// Road kept behind the ego, m.
const BEHIND_M: f64 = 60.0;
/// Road kept beyond the distance the ego can cover in the problem's time, m.
const AHEAD_MARGIN_M: f64 = 100.0;
/// The speed limit where none is posted yet along the route: 50 km/h, the urban default, m/s (or the
/// ego's initial speed if higher).
pub const UNPOSTED_LIMIT: f64 = 50.0 / 3.6;
/// Spacing of the added points, m.
const STEP_M: f64 = 5.0;
/// A lanelet under the ego heading within this of its own heading is one it may be driving on, rad.
const FORK_MISALIGNMENT: f64 = 0.5;
/// Most neighbours walked sideways from a lane (a guard against an adjacency cycle).
const MAX_NEIGHBOURS: usize = 16;

/// A route that cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RoadError {
    #[error("the ego's initial position ({0:.2}, {1:.2}) lies on no lanelet")]
    OffRoad(f64, f64),
    #[error("lanelet {0} refers to lanelet {1}, which does not exist")]
    MissingLanelet(u64, u64),
    #[error("the route turns back on itself: it cannot be closed into the planner's loop")]
    TurnsBack,
    #[error("the route's line is degenerate: {0}")]
    Track(String),
}

/// The ego's road: the loop the planner drives, the lanelets of the route on it, the speed limit at
/// each of the track's points, and the whole network's ground.
#[derive(Debug, Clone)]
pub struct Road {
    pub track: Track,
    pub lanelets: Vec<u64>,
    /// m/s, one per track point: a lanelet's posted limit holds on along the route until the next one;
    /// before the first posted limit, the higher of [`UNPOSTED_LIMIT`] and the ego's initial speed.
    pub speed_limits: Vec<f64>,
    pub area: RoadArea,
}

/// Spacing of the points tested along a footprint's sides, m.
const FOOTPRINT_SAMPLE_M: f64 = 0.05;

/// The ground of the whole lanelet network, by the official checker's rule: its road boundary is a band
/// of triangles laid just outside the union of every lane section (a lanelet with all its neighbours
/// side by side, whichever way they run, from the leftmost bound to the rightmost: slivers between
/// neighbours whose bounds do not quite meet are road), on the route or not; a footprint is on the road
/// when all of it lies inside that union. A footprint is tested at its corners and at points at most
/// [`FOOTPRINT_SAMPLE_M`] apart along its sides.
#[derive(Debug, Clone)]
pub struct RoadArea {
    /// Each lanelet's outline (its left bound, then its right bound backwards) and its section's (the
    /// outer bounds, the same way), each with its bounding box.
    outlines: Vec<(Vec<Point>, [f64; 4])>,
}

impl RoadArea {
    pub fn new(lanelets: &[Lanelet]) -> Self {
        let by_id: HashMap<u64, &Lanelet> = lanelets.iter().map(|l| (l.id, l)).collect();
        let outlines = lanelets
            .iter()
            .flat_map(|l| [outline(&l.left, &l.right), section(&by_id, l)])
            .map(|o| {
                let aabb = bounding_box(&o);
                (o, aabb)
            })
            .collect();
        Self { outlines }
    }

    /// Whether the rectangle `length` x `width` centred at `centre`, its length along `heading`, lies
    /// inside the network.
    pub fn holds(&self, centre: Point, heading: f64, length: f64, width: f64) -> bool {
        let (sin, cos) = heading.sin_cos();
        let (hl, hw) = (0.5 * length, 0.5 * width);
        let corner = |a: f64, b: f64| [centre[0] + cos * a - sin * b, centre[1] + sin * a + cos * b];
        let corners = [corner(hl, hw), corner(-hl, hw), corner(-hl, -hw), corner(hl, -hw)];
        let aabb = bounding_box(&corners);
        let near: Vec<&[Point]> = (self.outlines.iter())
            .filter(|(_, b)| b[0] <= aabb[2] && aabb[0] <= b[2] && b[1] <= aabb[3] && aabb[1] <= b[3])
            .map(|(o, _)| o.as_slice())
            .collect();
        (0..4).all(|k| {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            let n = (dist(a, b) / FOOTPRINT_SAMPLE_M).ceil().max(1.0) as usize;
            (0..n).all(|i| {
                let p = lerp(a, b, i as f64 / n as f64);
                near.iter().any(|o| polygon_contains(o, p))
            })
        })
    }
}

/// The outline of `lanelet`'s section: it and its neighbours side by side, from the outer left bound to
/// the outer right one.
fn section(by_id: &HashMap<u64, &Lanelet>, lanelet: &Lanelet) -> Vec<Point> {
    let forward = |(bound, same): (&[Point], bool)| -> Vec<Point> {
        if same { bound.to_vec() } else { bound.iter().rev().copied().collect() }
    };
    outline(&forward(outermost(by_id, lanelet, true)), &forward(outermost(by_id, lanelet, false)))
}

/// `[min x, min y, max x, max y]` of `points`.
fn bounding_box(points: &[Point]) -> [f64; 4] {
    points.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |b, p| {
        [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])]
    })
}

impl Road {
    /// The route for `scenario`'s planning problem.
    pub fn new(scenario: &Scenario) -> Result<Road, RoadError> {
        let network = Network::new(scenario)?;
        let initial = &scenario.problem.initial;
        let unposted = UNPOSTED_LIMIT.max(initial.velocity);
        let fastest = scenario.lanelets.iter().filter_map(|l| l.speed_limit).fold(unposted, f64::max);
        let goals = goal_lanelets(scenario, &network);
        let start = network
            .locate(initial.position, initial.orientation, &goals)
            .ok_or(RoadError::OffRoad(initial.position[0], initial.position[1]))?;
        let last_step = scenario.problem.goals.iter().map(|g| g.time.1).max().unwrap_or(initial.time_step);
        let duration = last_step.saturating_sub(initial.time_step) as f64 * scenario.dt;
        let ahead = fastest * duration + AHEAD_MARGIN_M;
        let lanelets = network.route(start, &goals, initial.position, ahead);

        let mut limit = None;
        let limits: Vec<Option<f64>> = lanelets
            .iter()
            .map(|id| {
                limit = network.get(*id).speed_limit.or(limit);
                limit
            })
            .collect();

        let (mut line, mut limit_of_point): (Vec<Waypoint>, Vec<f64>) = (Vec::new(), Vec::new());
        for (k, id) in lanelets.iter().enumerate() {
            let lanelet = network.get(*id);
            let near = &lanelets[k.saturating_sub(1)..(k + 2).min(lanelets.len())];
            let width = |p: Point, left: bool| {
                let bound = |id: &u64| if left { network.outer(*id).0 } else { network.outer(*id).1 };
                near.iter().map(|id| distance_to_polyline(p, bound(id))).fold(f64::INFINITY, f64::min)
            };
            for p in centre(lanelet) {
                if line.last().is_some_and(|w| (w.x - p[0]).hypot(w.y - p[1]) < 1e-3) {
                    continue;
                }
                line.push(Waypoint { x: p[0], y: p[1], width_left: width(p, true), width_right: width(p, false) });
                limit_of_point.push(limits[k].unwrap_or(unposted));
            }
        }
        let track = Track::from_waypoints(&scenario.id, &close(&line)?).map_err(|e| RoadError::Track(e.to_string()))?;
        let speed_limits = track
            .points()
            .iter()
            .map(|p| {
                let nearest = (0..line.len()).min_by(|&a, &b| {
                    let d = |w: &Waypoint| (w.x - p.x).hypot(w.y - p.y);
                    d(&line[a]).total_cmp(&d(&line[b]))
                });
                nearest.map_or(unposted, |k| limit_of_point[k])
            })
            .collect();
        Ok(Road { track, lanelets, speed_limits, area: RoadArea::new(&scenario.lanelets) })
    }
}

/// The lanelets by id, checked for dangling references.
struct Network<'a> {
    by_id: HashMap<u64, &'a Lanelet>,
    /// Each lanelet's outer bounds: the left bound of its leftmost neighbour and the right bound of its
    /// rightmost, as seen in its own direction.
    outer: HashMap<u64, (&'a [Point], &'a [Point])>,
}

impl<'a> Network<'a> {
    fn new(scenario: &'a Scenario) -> Result<Self, RoadError> {
        let by_id: HashMap<u64, &Lanelet> = scenario.lanelets.iter().map(|l| (l.id, l)).collect();
        for l in &scenario.lanelets {
            let adjacent = l.adjacent_left.iter().chain(&l.adjacent_right).map(|a| a.id);
            for other in l.successors.iter().chain(&l.predecessors).copied().chain(adjacent) {
                if !by_id.contains_key(&other) {
                    return Err(RoadError::MissingLanelet(l.id, other));
                }
            }
        }
        let outer =
            scenario.lanelets.iter().map(|l| (l.id, (outermost(&by_id, l, true).0, outermost(&by_id, l, false).0)));
        let outer = outer.collect();
        Ok(Self { by_id, outer })
    }

    fn get(&self, id: u64) -> &'a Lanelet {
        self.by_id[&id]
    }

    fn outer(&self, id: u64) -> (&'a [Point], &'a [Point]) {
        self.outer[&id]
    }

    /// Whether `p` lies on lanelet `id`'s section (it or a neighbour, whichever way they run).
    fn section_contains(&self, id: u64, p: Point) -> bool {
        polygon_contains(&section(&self.by_id, self.get(id)), p)
    }

    /// The lanelet under `p` for a car heading `heading`: of those it may be driving on, the first (best
    /// aligned) that leads to one of `goals`, else the best aligned of all.
    fn locate(&self, p: Point, heading: f64, goals: &HashSet<u64>) -> Option<u64> {
        let mut ids: Vec<u64> = self.by_id.keys().copied().collect();
        ids.sort_unstable();
        let mut under: Vec<(u64, f64)> = ids
            .into_iter()
            .filter(|id| self.get(*id).contains(p))
            .map(|id| (id, misalignment(self.get(id), p, heading)))
            .collect();
        under.sort_by(|a, b| a.1.total_cmp(&b.1));
        // Where lanes fork, the ego stands on every branch: the one that leads to the goal, if any.
        let leads =
            under.iter().find(|(id, off)| *off <= FORK_MISALIGNMENT && self.path_to(*id, goals, false).is_some());
        leads.or(under.first()).map(|(id, _)| *id)
    }

    /// The route from `start`: towards `goals` along successors when they reach them, else along the
    /// lanes the goal lies on beside the ego's (lane changes: the route runs on the goal's lane and the
    /// ego starts off its line, within its road), then straight on until `ahead` m past `from`, with
    /// [`BEHIND_M`] of road before `from`.
    fn route(&self, start: u64, goals: &HashSet<u64>, from: Point, ahead: f64) -> Vec<u64> {
        let along_successors = self.path_to(start, goals, false);
        if along_successors.is_none()
            && let Some(across) = self.path_to(start, goals, true)
        {
            let across = self.extend(across, from, ahead);
            // The ego must stand on the route's road (a lane of its, or a neighbour's).
            if across.iter().any(|id| self.section_contains(*id, from)) {
                return across;
            }
        }
        self.extend(along_successors.unwrap_or_else(|| vec![start]), from, ahead)
    }

    /// `route` extended straight on until `ahead` m past `from`, and back to [`BEHIND_M`] before it.
    fn extend(&self, mut route: Vec<u64>, from: Point, ahead: f64) -> Vec<u64> {
        let start = route[0];
        let along = |route: &[u64]| {
            let before = arc_to(&centre(self.get(route[0])), from);
            route.iter().map(|&id| polyline_length(&centre(self.get(id)))).sum::<f64>() - before
        };
        while along(&route) < ahead {
            let last = self.get(*route.last().unwrap_or(&start));
            match self.straightest(last, &last.successors, true) {
                Some(next) if !route.contains(&next) => route.push(next),
                _ => break,
            }
        }
        let mut behind = arc_to(&centre(self.get(start)), from);
        while behind < BEHIND_M {
            let first = self.get(route[0]);
            match self.straightest(first, &first.predecessors, false) {
                Some(previous) if !route.contains(&previous) => {
                    behind += polyline_length(&centre(self.get(previous)));
                    route.insert(0, previous);
                }
                _ => break,
            }
        }
        route
    }

    /// The shortest chain of successors from `start` to a lanelet of `goals` (breadth first, ids in order).
    /// With `lane_changes`, a step may also go sideways to a neighbour running the same way: the chain
    /// returned is then the one after the last such step, which begins beside the lanes before it.
    fn path_to(&self, start: u64, goals: &HashSet<u64>, lane_changes: bool) -> Option<Vec<u64>> {
        // Each lanelet reached: the one it was reached from, and whether sideways.
        let mut parent: HashMap<u64, (u64, bool)> = HashMap::new();
        let mut queue = VecDeque::from([start]);
        let mut seen = HashSet::from([start]);
        while let Some(id) = queue.pop_front() {
            if goals.contains(&id) {
                let mut path = vec![id];
                while let Some(&(p, sideways)) = parent.get(path.last().unwrap_or(&start)) {
                    if sideways {
                        break;
                    }
                    path.push(p);
                }
                path.reverse();
                return Some(path);
            }
            let lanelet = self.get(id);
            let mut next: Vec<(u64, bool)> = lanelet.successors.iter().map(|n| (*n, false)).collect();
            next.sort_unstable();
            if lane_changes {
                let beside = [lanelet.adjacent_left, lanelet.adjacent_right].into_iter().flatten();
                next.extend(beside.filter(|a| a.same_direction).map(|a| (a.id, true)));
            }
            for (n, sideways) in next {
                if seen.insert(n) {
                    parent.insert(n, (id, sideways));
                    queue.push_back(n);
                }
            }
        }
        None
    }

    /// Of `candidates` (successors when `forward`, else predecessors), the one whose line continues
    /// `from`'s with the least turn.
    fn straightest(&self, from: &Lanelet, candidates: &[u64], forward: bool) -> Option<u64> {
        let turn = |id: &u64| {
            let (a, b) = if forward { (from, self.get(*id)) } else { (self.get(*id), from) };
            let (ca, cb) = (centre(a), centre(b));
            let end = heading_of(&ca[ca.len() - 2..]);
            let start = heading_of(&cb[..2]);
            lap_planner::math::wrap_angle(start - end).abs()
        };
        candidates.iter().min_by(|a, b| turn(a).total_cmp(&turn(b)).then(a.cmp(b))).copied()
    }
}

/// The lanelets a goal lies on: named ones, or those under the centres of its shapes.
fn goal_lanelets(scenario: &Scenario, network: &Network) -> HashSet<u64> {
    let mut goals = HashSet::new();
    for goal in &scenario.problem.goals {
        match &goal.position {
            Some(GoalPosition::Lanelets(ids)) => goals.extend(ids.iter().copied()),
            Some(GoalPosition::Shapes(shapes)) => {
                for shape in shapes {
                    let c = shape_centre(shape);
                    goals.extend(scenario.lanelets.iter().filter(|l| l.contains(c)).map(|l| l.id));
                }
            }
            None => {}
        }
    }
    goals.retain(|id| network.by_id.contains_key(id));
    goals
}

fn shape_centre(shape: &Shape) -> Point {
    match shape {
        Shape::Rectangle { center, .. } | Shape::Circle { center, .. } => *center,
        Shape::Polygon { vertices } => {
            let n = vertices.len() as f64;
            [vertices.iter().map(|v| v[0]).sum::<f64>() / n, vertices.iter().map(|v| v[1]).sum::<f64>() / n]
        }
    }
}

/// The outer bound on one side (`left`) of `lanelet`, walking neighbours whichever way they run, and
/// whether it runs `lanelet`'s way.
fn outermost<'a>(by_id: &HashMap<u64, &'a Lanelet>, lanelet: &'a Lanelet, left: bool) -> (&'a [Point], bool) {
    let (mut current, mut same, mut bound) = (lanelet, true, if left { &lanelet.left } else { &lanelet.right });
    for _ in 0..MAX_NEIGHBOURS {
        // A neighbour running the other way has our left on its right.
        let next = if left == same { current.adjacent_left } else { current.adjacent_right };
        let Some(adjacent) = next else { break };
        let Some(neighbour) = by_id.get(&adjacent.id).copied() else { break };
        if std::ptr::eq(neighbour, lanelet) {
            break;
        }
        same = same == adjacent.same_direction;
        bound = if left == same { &neighbour.left } else { &neighbour.right };
        current = neighbour;
    }
    (bound, same)
}

/// The lane's centre line: the midpoints of its bounds, both resampled to the same count by arc length.
fn centre(lanelet: &Lanelet) -> Vec<Point> {
    let n = lanelet.left.len().max(lanelet.right.len());
    let (left, right) = (resample(&lanelet.left, n), resample(&lanelet.right, n));
    left.iter().zip(&right).map(|(a, b)| [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]).collect()
}

/// `n` points evenly spaced by arc length along `line` (its ends kept).
fn resample(line: &[Point], n: usize) -> Vec<Point> {
    if line.len() == n {
        return line.to_vec();
    }
    let total = polyline_length(line);
    let mut out = Vec::with_capacity(n);
    let (mut i, mut walked) = (0, 0.0);
    for k in 0..n {
        let target = total * k as f64 / (n - 1).max(1) as f64;
        while i + 2 < line.len() && walked + dist(line[i], line[i + 1]) < target {
            walked += dist(line[i], line[i + 1]);
            i += 1;
        }
        let seg = dist(line[i], line[i + 1]);
        let t = if seg > 0.0 { ((target - walked) / seg).clamp(0.0, 1.0) } else { 0.0 };
        out.push(lerp(line[i], line[i + 1], t));
    }
    out
}

/// How far `heading` is from the lane's direction at its centre point nearest `p`, rad.
fn misalignment(lanelet: &Lanelet, p: Point, heading: f64) -> f64 {
    let c = centre(lanelet);
    let k = (0..c.len() - 1).min_by(|&a, &b| dist(c[a], p).total_cmp(&dist(c[b], p))).unwrap_or(0);
    lap_planner::math::wrap_angle(heading_of(&c[k..k + 2]) - heading).abs()
}

/// The arc length along `line` of its point nearest `p`, m.
fn arc_to(line: &[Point], p: Point) -> f64 {
    let (mut best, mut best_s, mut s) = (f64::INFINITY, 0.0, 0.0);
    for w in line.windows(2) {
        let (foot, t) = foot_on_segment(p, w[0], w[1]);
        if dist(foot, p) < best {
            (best, best_s) = (dist(foot, p), s + t * dist(w[0], w[1]));
        }
        s += dist(w[0], w[1]);
    }
    best_s
}

fn distance_to_polyline(p: Point, line: &[Point]) -> f64 {
    line.windows(2).map(|w| dist(foot_on_segment(p, w[0], w[1]).0, p)).fold(f64::INFINITY, f64::min)
}

/// The point of segment ab nearest p, and its parameter in [0, 1].
fn foot_on_segment(p: Point, a: Point, b: Point) -> (Point, f64) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (lerp(a, b, t), t)
}

fn lerp(a: Point, b: Point, t: f64) -> Point {
    [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
}

fn dist(a: Point, b: Point) -> f64 {
    (b[0] - a[0]).hypot(b[1] - a[1])
}

fn polyline_length(line: &[Point]) -> f64 {
    line.windows(2).map(|w| dist(w[0], w[1])).sum()
}

fn heading_of(two: &[Point]) -> f64 {
    (two[1][1] - two[0][1]).atan2(two[1][0] - two[0][0])
}

/// The route closed into a loop: straight extensions, then out to the enclosing circle and round it
/// the shorter way (see the module docs).
fn close(line: &[Waypoint]) -> Result<Vec<Waypoint>, RoadError> {
    if line.len() < 2 {
        return Err(RoadError::Track(format!("{} distinct centre points", line.len())));
    }
    let at = |w: &Waypoint| [w.x, w.y];
    let (first, last) = (line[0], line[line.len() - 1]);
    let h0 = heading_of(&[at(&line[0]), at(&line[1])]);
    let h1 = heading_of(&[at(&line[line.len() - 2]), at(&last)]);
    let with = |p: Point, w: &Waypoint| Waypoint { x: p[0], y: p[1], ..*w };
    let ray = |from: Point, heading: f64, length: f64| {
        let steps = (length / STEP_M).ceil().max(1.0) as usize;
        (1..=steps).map(move |k| {
            let d = length * k as f64 / steps as f64;
            [from[0] + d * heading.cos(), from[1] + d * heading.sin()]
        })
    };
    let back: Vec<Point> = ray(at(&first), h0 + std::f64::consts::PI, EXTENSION_M).collect();
    let on: Vec<Point> = ray(at(&last), h1, EXTENSION_M).collect();
    let route: Vec<Point> = back.iter().rev().copied().chain(line.iter().map(at)).chain(on.iter().copied()).collect();

    let n = route.len() as f64;
    let m = [route.iter().map(|p| p[0]).sum::<f64>() / n, route.iter().map(|p| p[1]).sum::<f64>() / n];
    let radius = route.iter().map(|&p| dist(p, m)).fold(0.0, f64::max) + CLEARANCE_M;
    // From an end along its heading to the circle: |p + t u - m| = radius for t > 0.
    let to_circle = |p: Point, heading: f64| {
        let (u, q) = ([heading.cos(), heading.sin()], [p[0] - m[0], p[1] - m[1]]);
        let b = u[0] * q[0] + u[1] * q[1];
        let c = q[0] * q[0] + q[1] * q[1] - radius * radius;
        -b + (b * b - c).max(0.0).sqrt()
    };
    let (end, start) = (route[route.len() - 1], route[0]);
    let out: Vec<Point> = ray(end, h1, to_circle(end, h1)).collect();
    let inward: Vec<Point> =
        ray(start, h0 + std::f64::consts::PI, to_circle(start, h0 + std::f64::consts::PI)).collect();
    let (a, b) = (out[out.len() - 1], inward[inward.len() - 1]);
    let (from, to) = ((a[1] - m[1]).atan2(a[0] - m[0]), (b[1] - m[1]).atan2(b[0] - m[0]));
    let sweep = lap_planner::math::wrap_angle(to - from);
    let steps = (sweep.abs() * radius / STEP_M).ceil().max(1.0) as usize;
    let arc = (1..steps).map(|k| {
        let angle = from + sweep * k as f64 / steps as f64;
        [m[0] + radius * angle.cos(), m[1] + radius * angle.sin()]
    });
    let closing: Vec<Point> = out.iter().copied().chain(arc).chain(inward.iter().rev().copied()).collect();
    let nearest = closing.iter().flat_map(|&c| line.iter().map(move |w| dist(c, at(w)))).fold(f64::INFINITY, f64::min);
    if nearest < 0.5 * CLEARANCE_M {
        return Err(RoadError::TurnsBack);
    }
    let mut loop_points: Vec<Waypoint> = back.iter().rev().map(|&p| with(p, &first)).collect();
    loop_points.extend_from_slice(line);
    loop_points.extend(on.iter().map(|&p| with(p, &last)));
    loop_points.extend(closing.iter().map(|&p| with(p, &last)));
    Ok(loop_points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commonroad::scenario::{Adjacent, GoalState, InitialState, PlanningProblem};

    fn lane(id: u64, y_right: f64, x: (f64, f64), successors: Vec<u64>) -> Lanelet {
        let xs = [x.0, 0.5 * (x.0 + x.1), x.1];
        Lanelet {
            id,
            left: xs.iter().map(|&x| [x, y_right + 3.0]).collect(),
            right: xs.iter().map(|&x| [x, y_right]).collect(),
            successors,
            predecessors: vec![],
            adjacent_left: None,
            adjacent_right: None,
            speed_limit: None,
        }
    }

    fn scenario(lanelets: Vec<Lanelet>) -> Scenario {
        Scenario {
            id: "T".into(),
            version: "2020a".into(),
            dt: 0.1,
            lanelets,
            obstacles: vec![],
            problem: PlanningProblem {
                id: 1,
                initial: InitialState {
                    time_step: 0,
                    position: [80.0, 1.5],
                    orientation: 0.0,
                    velocity: 10.0,
                    yaw_rate: 0.0,
                },
                goals: vec![GoalState { time: (0, 50), position: None, orientation: None, velocity: None }],
            },
        }
    }

    #[test]
    fn the_route_follows_successors_and_reaches_across_an_oncoming_lane() {
        let mut ego = lane(1, 0.0, (0.0, 200.0), vec![2]);
        // The oncoming lane to the left: its bounds run the other way.
        let mut oncoming = lane(3, 3.0, (200.0, 0.0), vec![]);
        std::mem::swap(&mut oncoming.left, &mut oncoming.right);
        oncoming.left.iter_mut().for_each(|p| p[1] = 3.0);
        oncoming.right.iter_mut().for_each(|p| p[1] = 6.0);
        ego.adjacent_left = Some(Adjacent { id: 3, same_direction: false });
        oncoming.adjacent_left = Some(Adjacent { id: 1, same_direction: false });
        let next = lane(2, 0.0, (200.0, 400.0), vec![]);
        let s = scenario(vec![ego, next, oncoming]);
        let road = Road::new(&s).expect("a route");
        assert_eq!(road.lanelets, vec![1, 2]);
        let at = road.track.project(80.0, 1.5, None);
        let p = road.track.sample(at.s);
        assert!(at.d.abs() < 1e-6, "{at:?}");
        assert!((p.width_left - 4.5).abs() < 1e-6 && (p.width_right - 1.5).abs() < 1e-6, "{p:?}");
        // The closing leg stays far away.
        assert!(road.track.length() > 2.0 * (400.0 + 2.0 * EXTENSION_M));
    }

    #[test]
    fn where_lanes_fork_under_the_ego_the_route_takes_the_branch_to_the_goal() {
        // Lanes 1 and 2 both begin under the ego (two branches of one fork, the same way); only 2 leads
        // to lane 3, where the goal is. The lower id, 1, comes first when heading alone decides.
        let s = scenario(vec![
            lane(1, 0.0, (0.0, 200.0), vec![]),
            lane(2, 0.0, (0.0, 200.0), vec![3]),
            lane(3, 0.0, (200.0, 400.0), vec![]),
        ]);
        assert_eq!(Road::new(&s).expect("a route").lanelets, vec![1]);
        let mut to_goal = s.clone();
        to_goal.problem.goals[0].position = Some(GoalPosition::Lanelets(vec![3]));
        assert_eq!(Road::new(&to_goal).expect("a route").lanelets, vec![2, 3]);
    }

    #[test]
    fn a_goal_beside_the_ego_s_lane_is_reached_along_its_own_lane() {
        // Three lanes the same way (y 0-3, 3-6, 6-9); the ego's, the lowest, ends at x 200 in an exit
        // (lane 4, no neighbours); the goal is on lane 6, which follows the top lane.
        let mut lanes = vec![
            lane(1, 0.0, (0.0, 200.0), vec![4]),
            lane(2, 3.0, (0.0, 200.0), vec![5]),
            lane(3, 6.0, (0.0, 200.0), vec![6]),
            lane(4, -3.0, (200.0, 400.0), vec![]),
            lane(5, 3.0, (200.0, 400.0), vec![]),
            lane(6, 6.0, (200.0, 400.0), vec![]),
        ];
        let beside = |id| Some(Adjacent { id, same_direction: true });
        (lanes[0].adjacent_left, lanes[1].adjacent_right, lanes[1].adjacent_left) = (beside(2), beside(1), beside(3));
        lanes[2].adjacent_right = beside(2);
        (lanes[4].adjacent_left, lanes[5].adjacent_right) = (beside(6), beside(5));
        for next in &mut lanes[3..] {
            next.predecessors = vec![next.id - 3];
        }
        let mut s = scenario(lanes);
        s.problem.goals[0].position = Some(GoalPosition::Lanelets(vec![6]));
        let road = Road::new(&s).expect("a route");
        assert_eq!(road.lanelets, vec![3, 6]);
        // The ego starts two lanes right of the route's line, on its road.
        let at = road.track.project(80.0, 1.5, None);
        let p = road.track.sample(at.s);
        assert!((at.d + 6.0).abs() < 1e-6 && (p.width_right - 7.5).abs() < 1e-6, "{at:?} {p:?}");
        // Along successors alone, the exit: where the goal cannot be reached that way, the old route.
        s.problem.goals[0].position = Some(GoalPosition::Lanelets(vec![4]));
        assert_eq!(Road::new(&s).expect("a route").lanelets, vec![1, 4]);
    }

    #[test]
    fn a_footprint_is_on_the_road_while_all_of_it_lies_on_some_lanelet() {
        // Two lanes side by side (y 0 to 3 and 3 to 6), and a successor of the lower one from x 200.
        let area = RoadArea::new(&[
            lane(1, 0.0, (0.0, 200.0), vec![]),
            lane(2, 3.0, (0.0, 200.0), vec![]),
            lane(3, 0.0, (200.0, 400.0), vec![]),
        ]);
        let holds = |x: f64, y: f64, heading: f64| area.holds([x, y], heading, 4.5, 1.6);
        assert!(holds(50.0, 1.5, 0.0));
        // Across the two lanes' shared bound, and across the seam between a lane and its successor.
        assert!(holds(50.0, 3.0, 0.3));
        assert!(holds(200.0, 1.5, 0.0));
        // A corner 5 cm over the right edge; the front 1 cm past the start of the road.
        assert!(!holds(50.0, 0.75, 0.0));
        assert!(!holds(2.24, 1.5, 0.0));
        // Past the upper lane's end (it has no successor) the ground is only the lower one's successor.
        assert!(!holds(200.0, 4.5, 0.0));
        // Neighbours whose bounds leave a 2 cm sliver between them: the sliver is road.
        let mut right = lane(1, 0.0, (0.0, 200.0), vec![]);
        let mut left = lane(2, 3.02, (0.0, 200.0), vec![]);
        right.adjacent_left = Some(Adjacent { id: 2, same_direction: true });
        left.adjacent_right = Some(Adjacent { id: 1, same_direction: true });
        let parted = RoadArea::new(&[right.clone(), left.clone()]);
        assert!(parted.holds([50.0, 3.0], 0.0, 4.5, 1.6));
        // The same with the upper lane running the other way (its bounds backwards, its left at the top).
        let mut oncoming = lane(2, 3.02, (200.0, 0.0), vec![]);
        std::mem::swap(&mut oncoming.left, &mut oncoming.right);
        oncoming.adjacent_left = Some(Adjacent { id: 1, same_direction: false });
        right.adjacent_left = Some(Adjacent { id: 2, same_direction: false });
        let area = RoadArea::new(&[right.clone(), oncoming]);
        assert!(area.holds([50.0, 3.0], 0.0, 4.5, 1.6) && area.holds([150.0, 4.0], 0.1, 4.5, 1.6));
        right.adjacent_left = None;
        left.adjacent_right = None;
        assert!(!RoadArea::new(&[right, left]).holds([50.0, 3.0], 0.0, 4.5, 1.6));
        // Turned across the road, a 4.5 m car fits in its 6 m but not a whole one's length from the edge.
        assert!(holds(50.0, 3.0, std::f64::consts::FRAC_PI_2));
        assert!(!holds(50.0, 1.5, std::f64::consts::FRAC_PI_2));
    }

    #[test]
    fn an_ego_off_the_lanelets_is_refused() {
        let mut s = scenario(vec![lane(1, 0.0, (0.0, 200.0), vec![])]);
        s.problem.initial.position = [80.0, 10.0];
        assert_eq!(Road::new(&s).err(), Some(RoadError::OffRoad(80.0, 10.0)));
        let s = scenario(vec![lane(1, 0.0, (0.0, 200.0), vec![9])]);
        assert_eq!(Road::new(&s).err(), Some(RoadError::MissingLanelet(1, 9)));
    }
}
