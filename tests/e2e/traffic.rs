//! Reactive traffic through the simulator: IDM / MOBIL drivers who cut in, seen by the planner before
//! they are in its lane; surprises and noisy perception that repeat with their seed.

use std::sync::Arc;

use lap_planner::track::Track;
use lap_sim::perception::PerceptionNoise;
use lap_sim::race;
use lap_sim::session::Session;
use lap_sim::setup::{self, PlannerKind, RaceConfig};
use lap_sim::traffic::{DriverParams, Surprises, TrafficConfig, TrafficDriver};

#[test]
fn a_car_cutting_in_is_seen_by_the_planner_before_it_is_in_the_lane() {
    let track = Arc::new(Track::builtin());
    let mut config = RaceConfig::new(track.clone());
    config.planner = PlannerKind::Fd;
    let reference = Arc::new(setup::reference_speed(&track, &config.car, config.reference));
    // An aggressive driver in the left lane 15 m ahead of the ego, stuck behind a slow car: its one way
    // out is the ego's lane.
    let aggressive = DriverParams {
        speed_share: 0.8,
        headway_s: 0.6,
        min_gap_m: 1.0,
        accel: 3.0,
        decel: 4.0,
        politeness: 0.0,
        safe_braking: 9.0,
        threshold: 0.05,
    };
    let slow = DriverParams { speed_share: 0.3, politeness: 0.5, safe_braking: 3.0, ..aggressive };
    let lanes = &config.traffic;
    let cars =
        vec![(215.0, TrafficDriver::idm(lanes, 2, aggressive, 1)), (245.0, TrafficDriver::idm(lanes, 2, slow, 2))];
    let mut session = Session::new(&config, reference, (200.0, 0.0, 30.0), cars).expect("valid settings");
    let (mut moving, mut reacted, mut in_lane) = (None, None, None);
    while session.world().time() < 8.0 && in_lane.is_none() {
        session.step();
        let (world, t) = (session.world(), session.world().time());
        let (ego, cutter) = (&world.cars()[0], &world.cars()[1]);
        let stats = session.last_stats().copied().expect("FD reports stats");
        if moving.is_none() && cutter.at.d < 2.9 {
            moving = Some(t);
        }
        let heads_on = (stats.target_offset - ego.at.d).abs() < 1.0 && stats.speed_level >= 1.0;
        if moving.is_some() && reacted.is_none() && !heads_on {
            reacted = Some(t);
        }
        // In the lane: its centre within half a lane (1.5 m) of the ego's line.
        if (cutter.at.d - ego.at.d).abs() < 1.5 {
            in_lane = Some(t);
        }
    }
    let (moving, reacted, in_lane) =
        (moving.expect("it cut in"), reacted.expect("FD reacted"), in_lane.expect("in lane"));
    assert!(
        moving < reacted && reacted < in_lane,
        "moving {moving:.2} s, reacted {reacted:.2} s, in the lane {in_lane:.2} s"
    );
    assert!(in_lane - moving > 1.0, "a lane change takes seconds: {:.2} s", in_lane - moving);
    assert_eq!(session.world().cars()[0].collisions, 0);
}

#[test]
fn the_same_seed_gives_the_same_race_with_surprises_and_noisy_perception() {
    let mut config = RaceConfig::new(Arc::new(Track::builtin()));
    config.planner = PlannerKind::Fd;
    config.traffic = TrafficConfig { count: 10, seed: 4, surprises: Surprises::DEFAULT, ..TrafficConfig::default() };
    config.perception = PerceptionNoise::at_level(1.0, 0.02);
    let run = |config: &RaceConfig| race::run(config, |_| {}).expect("valid settings").0;
    let (a, b) = (run(&config), run(&config));
    let key = |r: &race::RaceResult| {
        (r.lap_time_s, r.sim_steps, r.collisions, r.plans, r.background.lane_changes, r.background.hard_brakes)
    };
    assert_eq!(key(&a), key(&b));
    assert!(a.completed && a.background.lane_changes > 0 && a.background.hard_brakes > 0, "{a:?}");
    // Another seed, another race.
    config.traffic.seed = 5;
    assert_ne!(key(&run(&config)), key(&a));
}
