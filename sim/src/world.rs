//! The world: cars on one track, stepped together at a fixed physics step.
//!
//! Each step moves every car, finds its place on the track (Frenet s, d, with the last index as a hint so
//! it stays cheap), counts its progress along it (only near the road, and never more than the distance
//! driven allows, so a short cut is no lap), detects the cars that left the track and the pairs that
//! touch (parry2d contact between oriented boxes, after a bounding-circle test), and separates touching
//! cars. Events are counted at their onset: a car scraping along a wall for a second is one off-track
//! event, not a hundred, and two cars scraping along each other are one collision.

use std::sync::Arc;

use lap_planner::dynamics::{self, CarState};
use lap_planner::track::{Frenet, Track};
use lap_planner::vehicle::VehicleParams;
use lap_proto::{ControlCommand, EgoState, Footprint, Obstacle, Pose2, Vec2};
use parry2d_f64::math::{Pose, Vector};
use parry2d_f64::shape::Cuboid;

/// Touching again, or leaving the track again, within this time is the same event (cars scraping along
/// each other or along the edge), s.
pub const SAME_EVENT_S: f64 = 0.5;

/// Most progress along the track a car makes per metre it drives. Driving on the inside of a bend
/// advances the centre line's arc faster than the car moves (by 1 / (1 - curvature * offset)), but a
/// car off the road, nearer another part of the circuit, projects onto that part: the jump is a short
/// cut and must not count as progress (nor a lap).
pub const MAX_PROGRESS_PER_METRE: f64 = 2.0;

/// The run-off area, m beyond the edge (the car's centre): a car farther out makes no progress at all,
/// so a lap driven beside the road is not a lap, while one that runs wide and comes back only loses
/// the distance it drove out there.
pub const RUN_OFF_M: f64 = 3.0;

/// Grip left to a car with a wheel off the track (grass, gravel, kerbs), as a fraction.
pub const OFF_TRACK_GRIP: f64 = 0.6;

/// One car of the world and what happened to it.
#[derive(Debug, Clone)]
pub struct Car {
    pub id: u64,
    pub params: VehicleParams,
    pub state: CarState,
    /// Its place on the track.
    pub at: Frenet,
    /// The position `at` was found for.
    projected: (f64, f64),
    /// Distance driven along the track since the start, m (unwrapped: laps add the track length).
    pub progress: f64,
    pub off_track: bool,
    pub off_track_events: u64,
    /// When it was last off the track, s (-inf: never).
    last_off_track: f64,
    pub collisions: u64,
    pub sliding: bool,
    pub max_speed: f64,
    shape: Cuboid,
    radius: f64,
}

impl Car {
    /// The physics pose as parry2d wants it.
    fn pose(&self) -> Pose {
        Pose::new(Vector::new(self.state.x, self.state.y), self.state.yaw)
    }

    /// How far the footprint reaches sideways from its centre, across the track direction, m.
    pub fn lateral_extent(&self, track_heading: f64) -> f64 {
        let rel = self.state.yaw - track_heading;
        0.5 * (self.params.length * rel.sin().abs() + self.params.width * rel.cos().abs())
    }
}

/// Everything the world counts, across all cars.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorldStats {
    pub steps: u64,
    /// Pairs of cars that came into contact.
    pub contacts: u64,
}

/// Cars on a track (cloned to branch a run: the oracle rolls out each command from the same moment).
#[derive(Debug, Clone)]
pub struct World {
    track: Arc<Track>,
    cars: Vec<Car>,
    dt: f64,
    time: f64,
    stats: WorldStats,
    /// When each pair (i < j) last touched, s (row-major n x n; -inf: never).
    last_touch: Vec<f64>,
    /// The pairs (i < j) whose contact was counted in the last step.
    new_contacts: Vec<(usize, usize)>,
}

impl World {
    /// An empty world on `track` with physics step `dt` s.
    pub fn new(track: Arc<Track>, dt: f64) -> Self {
        Self {
            track,
            cars: Vec::new(),
            dt,
            time: 0.0,
            stats: WorldStats::default(),
            last_touch: Vec::new(),
            new_contacts: Vec::new(),
        }
    }

    /// Puts a car at arc length `s`, lateral offset `d`, heading along the track, at `speed`; returns its
    /// index.
    pub fn add_car(&mut self, params: VehicleParams, s: f64, d: f64, speed: f64) -> usize {
        let (x, y, heading) = self.track.to_world(s, d);
        let state = CarState { x, y, yaw: heading, speed, ..Default::default() };
        let at = self.track.project(x, y, None);
        let shape = Cuboid::new(Vector::new(0.5 * params.length, 0.5 * params.width));
        let radius = 0.5 * params.length.hypot(params.width);
        let id = self.cars.len() as u64;
        self.cars.push(Car {
            id,
            params,
            state,
            at,
            projected: (x, y),
            progress: 0.0,
            off_track: false,
            off_track_events: 0,
            last_off_track: f64::NEG_INFINITY,
            collisions: 0,
            sliding: false,
            max_speed: speed,
            shape,
            radius,
        });
        let n = self.cars.len();
        self.last_touch = vec![f64::NEG_INFINITY; n * n];
        n - 1
    }

    pub fn track(&self) -> &Arc<Track> {
        &self.track
    }

    pub fn cars(&self) -> &[Car] {
        &self.cars
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn stats(&self) -> WorldStats {
        self.stats
    }

    /// The pairs of cars (i < j) whose contact was counted in the last step.
    pub fn new_contacts(&self) -> &[(usize, usize)] {
        &self.new_contacts
    }

    /// Simulation time in nanoseconds, the stamp of every message the world produces.
    pub fn stamp_ns(&self) -> u64 {
        (self.time * 1e9).round() as u64
    }

    /// Advances the world by one physics step; `commands[i]` drives car `i`.
    pub fn step(&mut self, commands: &[ControlCommand]) {
        debug_assert_eq!(commands.len(), self.cars.len());
        let track = &self.track;
        for (car, cmd) in self.cars.iter_mut().zip(commands) {
            let grip = if car.off_track { OFF_TRACK_GRIP } else { 1.0 };
            car.sliding = dynamics::step(&mut car.state, &car.params, cmd, grip, self.dt);
            let at = track.project(car.state.x, car.state.y, Some(car.at.index));
            let p = track.sample(at.s);
            let (x, y) = (car.state.x, car.state.y);
            let beyond = (at.d - p.width_left).max(-p.width_right - at.d);
            let most = if beyond > RUN_OFF_M {
                0.0
            } else {
                MAX_PROGRESS_PER_METRE * (x - car.projected.0).hypot(y - car.projected.1)
            };
            car.progress += track.signed_gap(car.at.s, at.s).clamp(-most, most);
            car.projected = (x, y);
            car.at = at;
            car.max_speed = car.max_speed.max(car.state.speed);
            let reach = car.lateral_extent(p.heading);
            let off = at.d + reach > p.width_left || at.d - reach < -p.width_right;
            if off && !car.off_track && self.time - car.last_off_track > SAME_EVENT_S {
                car.off_track_events += 1;
            }
            if off {
                car.last_off_track = self.time;
            }
            car.off_track = off;
        }
        self.resolve_contacts();
        self.time += self.dt;
        self.stats.steps += 1;
    }

    /// The smallest exact distance between car `i`'s footprint and any other car's, m; cars whose centres
    /// are more than `within` m apart are not measured (infinite when none is nearer).
    pub fn clearance(&self, i: usize, within: f64) -> f64 {
        let a = &self.cars[i];
        self.cars
            .iter()
            .enumerate()
            .filter(|&(j, b)| j != i && (b.state.x - a.state.x).hypot(b.state.y - a.state.y) <= within)
            .filter_map(|(_, b)| parry2d_f64::query::distance(&a.pose(), &a.shape, &b.pose(), &b.shape).ok())
            .map(|d| d.distance)
            .fold(f64::INFINITY, f64::min)
    }

    /// Finds touching pairs, counts new contacts and pushes the cars apart; the car behind loses the
    /// speed it had over the one in front.
    fn resolve_contacts(&mut self) {
        let n = self.cars.len();
        self.new_contacts.clear();
        for i in 0..n {
            for j in i + 1..n {
                let (a, b) = (&self.cars[i], &self.cars[j]);
                let (dx, dy) = (b.state.x - a.state.x, b.state.y - a.state.y);
                let reach = a.radius + b.radius;
                let contact = if dx * dx + dy * dy > reach * reach {
                    None
                } else {
                    parry2d_f64::query::contact(&a.pose(), &a.shape, &b.pose(), &b.shape, 0.0)
                        .ok()
                        .flatten()
                        .filter(|c| c.dist < 0.0)
                };
                let Some(c) = contact else { continue };
                let last = std::mem::replace(&mut self.last_touch[i * n + j], self.time);
                if self.time - last > SAME_EVENT_S {
                    self.stats.contacts += 1;
                    self.cars[i].collisions += 1;
                    self.cars[j].collisions += 1;
                    self.new_contacts.push((i, j));
                }
                let push = 0.5 * (-c.dist) + 0.01;
                let (nx, ny) = (c.normal1.x, c.normal1.y);
                let (a_behind, a_speed, b_speed) = {
                    let (a, b) = (&self.cars[i], &self.cars[j]);
                    (a.state.yaw.cos() * dx + a.state.yaw.sin() * dy > 0.0, a.state.speed, b.state.speed)
                };
                let (ca, cb) = {
                    let (left, right) = self.cars.split_at_mut(j);
                    (&mut left[i], &mut right[0])
                };
                ca.state.x -= nx * push;
                ca.state.y -= ny * push;
                cb.state.x += nx * push;
                cb.state.y += ny * push;
                if a_behind {
                    ca.state.speed = a_speed.min(b_speed);
                } else {
                    cb.state.speed = b_speed.min(a_speed);
                }
            }
        }
    }

    /// Car `i` as the planner sees itself.
    pub fn ego_state(&self, i: usize) -> EgoState {
        let s = &self.cars[i].state;
        EgoState {
            stamp_ns: self.stamp_ns(),
            pose: Pose2 { x: s.x, y: s.y, yaw: s.yaw },
            speed: s.speed,
            yaw_rate: s.yaw_rate,
            accel: s.accel,
            steer_angle: s.wheel_angle,
        }
    }

    /// The other cars within `range` m of car `i`, as obstacles, into `out` (cleared first; reusing it
    /// keeps the step free of allocation).
    pub fn obstacles_around(&self, i: usize, range: f64, out: &mut Vec<Obstacle>) {
        out.clear();
        let me = &self.cars[i].state;
        let stamp_ns = self.stamp_ns();
        for (j, car) in self.cars.iter().enumerate() {
            let s = &car.state;
            if j == i || (s.x - me.x).hypot(s.y - me.y) > range {
                continue;
            }
            out.push(Obstacle {
                id: car.id,
                stamp_ns,
                pose: Pose2 { x: s.x, y: s.y, yaw: s.yaw },
                velocity: Vec2 { x: s.speed * s.yaw.cos(), y: s.speed * s.yaw.sin() },
                footprint: Footprint::Box { length: car.params.length, width: car.params.width },
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lap_planner::track::Waypoint;

    fn coast(n: usize) -> Vec<ControlCommand> {
        vec![ControlCommand { stamp_ns: 0, throttle: 0.0, steer: 0.0, brake: 0.0 }; n]
    }

    #[test]
    fn a_rear_end_contact_is_one_event_and_slows_the_car_behind() {
        let track = Arc::new(Track::builtin());
        let mut w = World::new(track, 0.01);
        let car = VehicleParams::metagrandprix();
        w.add_car(car.clone(), 10.0, 0.0, 30.0);
        w.add_car(car, 16.0, 0.0, 10.0);
        for _ in 0..100 {
            w.step(&coast(2));
        }
        assert_eq!(w.stats().contacts, 1);
        assert_eq!(w.cars()[0].collisions, 1);
        assert!(w.cars()[0].state.speed <= w.cars()[1].state.speed + 1e-9);
    }

    #[test]
    fn leaving_the_track_is_counted_once() {
        let track = Arc::new(Track::builtin());
        let mut w = World::new(track, 0.01);
        w.add_car(VehicleParams::metagrandprix(), 10.0, 0.0, 20.0);
        let mut cmd = coast(1);
        cmd[0].steer = 0.5;
        for _ in 0..300 {
            w.step(&cmd);
        }
        assert!(w.cars()[0].off_track);
        assert_eq!(w.cars()[0].off_track_events, 1);
    }

    #[test]
    fn obstacles_are_the_other_cars_in_range() {
        let track = Arc::new(Track::builtin());
        let mut w = World::new(track, 0.01);
        for s in [0.0, 20.0, 40.0, 1000.0] {
            w.add_car(VehicleParams::metagrandprix(), s, 0.0, 0.0);
        }
        let mut out = Vec::new();
        w.obstacles_around(0, 100.0, &mut out);
        assert_eq!(out.iter().map(|o| o.id).collect::<Vec<_>>(), vec![1, 2]);
    }

    #[test]
    fn a_short_cut_across_the_infield_is_not_progress() {
        // A paper clip: two 400 m straights 40 m apart joined by half circles, 10 m wide.
        let w = |(x, y): (f64, f64)| Waypoint { x, y, width_left: 5.0, width_right: 5.0 };
        let bend = |cx: f64, from: f64| {
            (1..12)
                .map(move |k| from + std::f64::consts::PI * k as f64 / 12.0)
                .map(move |a| (cx + 20.0 * a.cos(), 20.0 + 20.0 * a.sin()))
        };
        let clip: Vec<Waypoint> = (0..=8)
            .map(|k| (50.0 * k as f64, 0.0))
            .chain(bend(400.0, -std::f64::consts::FRAC_PI_2))
            .chain((0..=8).map(|k| (400.0 - 50.0 * k as f64, 40.0)))
            .chain(bend(0.0, std::f64::consts::FRAC_PI_2))
            .map(w)
            .collect();
        let track = Arc::new(Track::from_waypoints("clip", &clip).expect("a valid loop"));
        let from = track.project(300.0, 0.0, None);
        let to = track.project(300.0, 40.0, None);
        assert!(track.signed_gap(from.s, to.s) > 150.0, "{from:?} {to:?}");
        let mut w = World::new(track.clone(), 0.01);
        w.add_car(VehicleParams::metagrandprix(), from.s, 0.0, 15.0);
        w.cars[0].state.yaw = std::f64::consts::FRAC_PI_2;
        while w.cars[0].state.y < 40.0 {
            w.step(&coast(1));
        }
        let car = &w.cars[0];
        assert!(track.signed_gap(to.s, car.at.s).abs() < 2.0, "it got there: {:?}", car.at);
        // Of the 40 m driven, 5 m of road and the run-off at either end count.
        let near_the_road = 2.0 * (5.0 + RUN_OFF_M);
        assert!(car.progress <= MAX_PROGRESS_PER_METRE * near_the_road, "{} m", car.progress);
    }

    #[test]
    fn a_car_driving_beside_the_road_makes_no_progress() {
        let track = Arc::new(Track::builtin());
        let beside = track.sample(10.0).width_left + RUN_OFF_M + 2.0;
        let mut w = World::new(track, 0.01);
        w.add_car(VehicleParams::metagrandprix(), 10.0, beside, 20.0);
        for _ in 0..100 {
            w.step(&coast(1));
        }
        assert!(w.cars[0].at.s > 25.0, "it drove along: {:?}", w.cars[0].at);
        assert_eq!(w.cars[0].progress, 0.0);
    }
}
