//! Background traffic: cars that keep a lane (a lateral offset of the track line), follow the car ahead
//! in it, and otherwise drive a fixed fraction of the reference speed. They never change lanes, so
//! overtaking them is the ego's job.

use lap_planner::control::{GapKeeping, PurePursuit, speed_accel};
use lap_planner::reference::SpeedEnvelope;
use lap_planner::vehicle::actuate;
use lap_proto::ControlCommand;

use crate::rng::Rng;
use crate::world::World;

/// Keeps a lane this far from the track's edge (to the car's centre), m.
const EDGE_MARGIN: f64 = 1.8;
/// Cars whose centres are this close sideways share a lane, m.
const LANE_HALF_WIDTH: f64 = 2.4;
/// Cars farther ahead than this are not followed, m.
const FOLLOW_RANGE: f64 = 120.0;

/// How many background cars, how fast and where.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficConfig {
    pub count: usize,
    /// Each car drives at a fraction of v* drawn uniformly from this band.
    pub speed_band: (f64, f64),
    /// Each car keeps a lane offset drawn uniformly from [-max_offset, max_offset], m.
    pub max_offset: f64,
    /// Where the first car starts ahead of the ego, m; the others spread evenly over the rest of the lap.
    pub first_gap: f64,
    pub seed: u64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self { count: 0, speed_band: (0.45, 0.7), max_offset: 2.5, first_gap: 150.0, seed: 1 }
    }
}

/// One background car's behaviour.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficDriver {
    pub lane_d: f64,
    pub speed_fraction: f64,
    pursuit: PurePursuit,
    gap: GapKeeping,
}

impl TrafficDriver {
    /// A car that keeps lane `lane_d` (m, left positive) at `speed_fraction` of v*.
    pub fn new(lane_d: f64, speed_fraction: f64) -> Self {
        Self { lane_d, speed_fraction, pursuit: PurePursuit::default(), gap: GapKeeping::default() }
    }

    /// Where the cars start (arc length) and how each drives, from the seed.
    pub fn spawn(config: &TrafficConfig, track_length: f64, ego_s: f64) -> Vec<(f64, TrafficDriver)> {
        let mut rng = Rng::new(config.seed);
        let span = (track_length - config.first_gap - 50.0).max(0.0);
        (0..config.count)
            .map(|k| {
                let s = ego_s + config.first_gap + span * k as f64 / config.count.max(1) as f64;
                let lane_d = rng.range(-config.max_offset, config.max_offset);
                (s, TrafficDriver::new(lane_d, rng.range(config.speed_band.0, config.speed_band.1)))
            })
            .collect()
    }

    /// The command for car `me` of `world`.
    pub fn command(&self, world: &World, me: usize, speed: &SpeedEnvelope) -> ControlCommand {
        let track = world.track();
        let car = &world.cars()[me];
        let s = &car.state;
        let p = track.sample(car.at.s);
        let (lo, hi) = (EDGE_MARGIN - p.width_right, p.width_left - EDGE_MARGIN);
        let lane = if lo <= hi { self.lane_d.clamp(lo, hi) } else { 0.5 * (lo + hi) };
        let target = self.speed_fraction * speed.speed_at(car.at.s + s.speed * 0.35);
        let mut accel = speed_accel(s.speed, target, 0.8);
        let leader = world
            .cars()
            .iter()
            .enumerate()
            .filter(|&(j, other)| j != me && (other.at.d - car.at.d).abs() < LANE_HALF_WIDTH)
            .map(|(_, other)| (track.signed_gap(car.at.s, other.at.s), other.state.speed))
            .filter(|&(gap, _)| gap > 0.0 && gap < FOLLOW_RANGE)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((gap, lead_speed)) = leader {
            accel = accel.min(self.gap.accel_limit(s.speed, gap - car.params.length, lead_speed));
        }
        let steer = self.pursuit.steer_on_track(track, &car.at, (s.x, s.y, s.yaw), s.speed, lane, car.params.wheelbase);
        actuate(&car.params, world.stamp_ns(), s.speed, accel, steer)
    }
}
