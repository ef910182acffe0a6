//! Whose fault a contact of the ego was, by Responsibility-Sensitive Safety (Shalev-Shwartz, Shammah,
//! Shashua 2017, "On a Formal Model of Safe and Scalable Self-driving Cars").
//!
//! Every step, for each car near the ego, the judge computes RSS's longitudinal and lateral safe
//! distances on the track's Frenet frame (speeds along and across the track) and whether each actual
//! distance keeps its own. The pair is dangerous while neither does. At the step it becomes dangerous
//! (the danger threshold) the one that broke its distance last is to blame:
//! - the longitudinal distance broke: the car behind is to blame (it closed on the car ahead);
//! - the lateral distance broke: each car that was moving towards the other faster than `lat_speed` is
//!   to blame (it moved into the other); if neither was, both are.
//!
//! After the threshold, once the response time has passed, the ego must respond properly to the distance
//! that broke while the pair stays dangerous: brake at least `brake_min` while it is behind and closing in
//! (longitudinal), or not move towards the other faster than `lat_speed` (lateral). A contact of the ego is its fault when it was to blame at the threshold
//! or did not respond properly since; a car that rear-ends the ego or cuts in below the safe distance is
//! at fault instead.

use serde::Serialize;

use crate::world::World;

/// Cars farther than this along the track are not judged, m.
const RANGE_M: f64 = 200.0;

/// RSS's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RssParams {
    /// Response time rho, s.
    pub response_s: f64,
    /// The most a car accelerates during the response time, m/s^2.
    pub accel_max: f64,
    /// The least braking the car behind must manage, m/s^2.
    pub brake_min: f64,
    /// The most the car ahead may brake, m/s^2 (the grip).
    pub brake_max: f64,
    /// Lateral acceleration during the response time, and the least lateral braking after it, m/s^2.
    pub lat_accel_max: f64,
    pub lat_brake_min: f64,
    /// Lateral margin mu, m.
    pub lat_margin: f64,
    /// A car moves laterally towards the other when its lateral speed towards it exceeds this, m/s.
    pub lat_speed: f64,
}

impl RssParams {
    /// The settings for cars that can brake at `grip` m/s^2.
    pub fn for_grip(grip: f64) -> Self {
        Self {
            response_s: 0.5,
            accel_max: 3.0,
            brake_min: 4.0,
            brake_max: grip,
            lat_accel_max: 1.0,
            lat_brake_min: 2.0,
            lat_margin: 0.3,
            lat_speed: 0.3,
        }
    }

    /// The longitudinal safe distance of a car behind at `v_rear` from one ahead at `v_front`, m.
    pub fn longitudinal(&self, v_rear: f64, v_front: f64) -> f64 {
        let (rho, v_r, v_f) = (self.response_s, v_rear.max(0.0), v_front.max(0.0));
        let after = v_r + rho * self.accel_max;
        (v_r * rho + 0.5 * self.accel_max * rho * rho + after * after / (2.0 * self.brake_min)
            - v_f * v_f / (2.0 * self.brake_max))
            .max(0.0)
    }

    /// The lateral safe distance of two cars moving towards each other at `u1`, `u2` m/s (negative:
    /// away), m.
    pub fn lateral(&self, u1: f64, u2: f64) -> f64 {
        let rho = self.response_s;
        // How far a car closes in: towards the other at the most for rho, then braking sideways.
        let reach = |u: f64| {
            let after = u + rho * self.lat_accel_max;
            0.5 * (2.0 * u + rho * self.lat_accel_max) * rho + after * after.abs() / (2.0 * self.lat_brake_min)
        };
        self.lat_margin + (reach(u1) + reach(u2)).max(0.0)
    }
}

/// One contact of the ego, judged.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ContactRecord {
    /// Simulation time, s.
    pub t_s: f64,
    /// The other car's id.
    pub other: u64,
    pub ego_at_fault: bool,
    /// Why, in words.
    pub reason: &'static str,
}

/// What the judge knows of one pair (the ego and car j).
#[derive(Debug, Clone, Copy, Default)]
struct Pair {
    seen: bool,
    lon_safe: bool,
    lat_safe: bool,
    dangerous_since: Option<f64>,
    /// Which distance broke at the threshold: the one whose proper response is owed.
    longitudinal: bool,
    /// Why the ego is to blame, if it is.
    blame: Option<&'static str>,
}

/// The ego's contacts, judged as they happen.
#[derive(Debug, Clone)]
pub struct Judge {
    params: RssParams,
    pairs: Vec<Pair>,
    contacts: Vec<ContactRecord>,
}

impl Judge {
    pub fn new(params: RssParams) -> Self {
        Self { params, pairs: Vec::new(), contacts: Vec::new() }
    }

    /// The contacts so far.
    pub fn contacts(&self) -> &[ContactRecord] {
        &self.contacts
    }

    /// The ego's contacts that were its fault.
    pub fn at_fault(&self) -> u64 {
        self.contacts.iter().filter(|c| c.ego_at_fault).count() as u64
    }

    /// Looks at `world` after a step: updates every pair, then judges the ego's new contacts.
    pub fn observe(&mut self, world: &World) {
        let (track, cars, now) = (world.track(), world.cars(), world.time());
        if self.pairs.len() < cars.len() {
            self.pairs.resize(cars.len(), Pair::default());
        }
        let p = self.params;
        let ego = &cars[0];
        let heading = |s: f64| track.sample(s).heading;
        let ego_rel = ego.state.yaw - heading(ego.at.s);
        let (ego_lon_v, ego_lat_v) = (ego.state.speed * ego_rel.cos(), ego.state.speed * ego_rel.sin());
        for (j, other) in cars.iter().enumerate().skip(1) {
            let gap = track.signed_gap(ego.at.s, other.at.s);
            let pair = &mut self.pairs[j];
            if gap.abs() > RANGE_M {
                *pair = Pair::default();
                continue;
            }
            let rel = other.state.yaw - heading(other.at.s);
            let (lon_v, lat_v) = (other.state.speed * rel.cos(), other.state.speed * rel.sin());
            let ego_behind = gap > 0.0;
            let lon_dist = gap.abs() - 0.5 * (ego.params.length + other.params.length);
            let (v_rear, v_front) = if ego_behind { (ego_lon_v, lon_v) } else { (lon_v, ego_lon_v) };
            let lon_safe = lon_dist >= p.longitudinal(v_rear, v_front);
            let ego_left = ego.at.d > other.at.d;
            let lat_dist = (ego.at.d - other.at.d).abs()
                - ego.lateral_extent(heading(ego.at.s))
                - other.lateral_extent(heading(other.at.s));
            // Lateral speeds towards each other.
            let (ego_towards, other_towards) = if ego_left { (-ego_lat_v, lat_v) } else { (ego_lat_v, -lat_v) };
            let lat_safe = lat_dist >= p.lateral(ego_towards, other_towards);
            let dangerous = !lon_safe && !lat_safe;
            match (pair.dangerous_since, dangerous) {
                (None, true) => {
                    // The danger threshold: who broke the distance that broke last. Both at once (or a
                    // pair first seen in danger): the longitudinal rule where the bodies overlap sideways
                    // (one lane), the lateral one elsewhere.
                    let (lon_broke, lat_broke) = (!pair.seen || pair.lon_safe, !pair.seen || pair.lat_safe);
                    let longitudinal = lon_broke && (!lat_broke || lat_dist < 0.0);
                    let moved = |u: f64| u > p.lat_speed;
                    pair.blame = if longitudinal {
                        ego_behind.then_some("closed on the car ahead")
                    } else {
                        (moved(ego_towards) || !moved(other_towards)).then_some("moved sideways into the other car")
                    };
                    pair.dangerous_since = Some(now);
                    pair.longitudinal = longitudinal;
                }
                (Some(since), true) if pair.blame.is_none() && now - since >= p.response_s => {
                    let closing = ego_behind && ego_lon_v > lon_v;
                    if pair.longitudinal && closing && ego.state.accel > -p.brake_min {
                        pair.blame = Some("did not brake for the car ahead once the distance was broken");
                    } else if !pair.longitudinal && ego_towards > p.lat_speed {
                        pair.blame = Some("kept moving towards the other car once the distance was broken");
                    }
                }
                (Some(_), false) => {
                    pair.dangerous_since = None;
                    pair.blame = None;
                }
                _ => {}
            }
            (pair.seen, pair.lon_safe, pair.lat_safe) = (true, lon_safe, lat_safe);
        }
        for &(a, b) in world.new_contacts() {
            let other = match (a, b) {
                (0, j) | (j, 0) => j,
                _ => continue,
            };
            let pair = self.pairs.get(other).copied().unwrap_or_default();
            let (ego_at_fault, reason) = match pair.blame {
                Some(why) => (true, why),
                None => (false, "the other car broke the safe distance"),
            };
            self.contacts.push(ContactRecord { t_s: now, other: cars[other].id, ego_at_fault, reason });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safe_distances_match_the_papers_formulas_on_worked_values() {
        let p = RssParams::for_grip(10.0);
        // Behind at 20 m/s, ahead at 20 m/s: 20 * 0.5 + 0.5 * 3 * 0.25 + 21.5^2 / 8 - 400 / 20.
        let expected = 10.0 + 0.375 + 21.5f64.powi(2) / 8.0 - 20.0;
        assert!((p.longitudinal(20.0, 20.0) - expected).abs() < 1e-9);
        // Far faster ahead: no distance needed.
        assert_eq!(p.longitudinal(5.0, 40.0), 0.0);
        // Both still sideways: each closes 0.5 * 0.5 * 0.5 + 0.5^2 / 4 = 0.1875 m, plus the margin.
        assert!((p.lateral(0.0, 0.0) - (0.3 + 2.0 * 0.1875)).abs() < 1e-9);
        // Moving apart fast enough, only the margin remains.
        assert_eq!(p.lateral(-3.0, -3.0), 0.3);
    }

    use std::sync::Arc;

    use lap_planner::track::Track;
    use lap_planner::vehicle::{VehicleParams, actuate};
    use lap_proto::ControlCommand;

    /// Two cars on the built-in circuit's main straight, driven by `commands` (given the world) until the
    /// first contact or 10 s; the judge's record of it.
    fn contact(
        ego: (f64, f64, f64),
        other: (f64, f64, f64),
        commands: impl Fn(&World) -> [ControlCommand; 2],
    ) -> ContactRecord {
        let car = VehicleParams::metagrandprix();
        let mut world = World::new(Arc::new(Track::builtin()), 0.01);
        world.add_car(car.clone(), ego.0, ego.1, ego.2);
        world.add_car(car.clone(), other.0, other.1, other.2);
        let mut judge = Judge::new(RssParams::for_grip(car.grip_long));
        while judge.contacts().is_empty() && world.time() < 10.0 {
            world.step(&commands(&world));
            judge.observe(&world);
        }
        judge.contacts().first().cloned().expect("a contact")
    }

    fn drive(world: &World, k: usize, accel: f64, wheel_angle: f64) -> ControlCommand {
        let c = &world.cars()[k];
        actuate(&c.params, world.stamp_ns(), c.state.speed, accel, wheel_angle)
    }

    #[test]
    fn a_car_that_rear_ends_the_braking_ego_is_at_fault() {
        // The ego brakes hard in its lane; the car 30 m behind at the same speed keeps going.
        let record =
            contact((130.0, 0.0, 25.0), (100.0, 0.0, 25.0), |w| [drive(w, 0, -9.0, 0.0), drive(w, 1, 0.0, 0.0)]);
        assert!(!record.ego_at_fault, "{record:?}");
        // The same with the roles swapped: the ego rear-ends the braking car.
        let record =
            contact((100.0, 0.0, 25.0), (130.0, 0.0, 25.0), |w| [drive(w, 0, 0.0, 0.0), drive(w, 1, -9.0, 0.0)]);
        assert!(record.ego_at_fault, "{record:?}");
        assert_eq!(record.reason, "closed on the car ahead");
    }

    #[test]
    fn an_ego_that_changes_lane_into_a_car_beside_it_is_at_fault_and_one_cut_across_is_not() {
        // Side by side 3 m apart; the ego steers left into the other car.
        let record =
            contact((100.0, 0.0, 20.0), (101.0, 3.0, 20.0), |w| [drive(w, 0, 0.0, 0.02), drive(w, 1, 0.0, 0.0)]);
        assert!(record.ego_at_fault, "{record:?}");
        assert_eq!(record.reason, "moved sideways into the other car");
        // The other car steers right into the ego.
        let record =
            contact((100.0, 0.0, 20.0), (101.0, 3.0, 20.0), |w| [drive(w, 0, 0.0, 0.0), drive(w, 1, 0.0, -0.02)]);
        assert!(!record.ego_at_fault, "{record:?}");
    }
}
