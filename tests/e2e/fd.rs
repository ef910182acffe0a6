//! The fast-driving planner through the simulator: the Optimistic bound, traffic, overtaking.

use std::sync::Arc;

use lap_planner::track::Track;
use lap_sim::overtake::{self, OvertakeConfig};
use lap_sim::race;
use lap_sim::setup::{self, PlannerKind, RaceConfig};
use lap_sim::traffic::{TrafficConfig, TrafficModel};

use crate::shared;

fn optimistic_lap(track: Track) -> lap_sim::race::RaceResult {
    let mut config = RaceConfig::new(Arc::new(track));
    config.planner = PlannerKind::Optimistic;
    race::run(&config, |_| {}).expect("valid settings").0
}

#[test]
fn optimistic_is_within_three_percent_of_the_envelope() {
    let macau = Track::load(&shared("tracks/macau_guia_ref_path.txt"), 10.0).expect("Macau path loads");
    for result in [optimistic_lap(Track::builtin()), optimistic_lap(macau)] {
        let lap = result.lap_time_s.unwrap_or(f64::INFINITY);
        assert!(result.completed && result.off_track_events == 0, "{result:?}");
        assert!(
            lap > result.envelope_lap_time_s && lap < 1.03 * result.envelope_lap_time_s,
            "{}: {lap} vs {}",
            result.track,
            result.envelope_lap_time_s
        );
        assert!(result.max_speed_kmh > 200.0, "{result:?}");
    }
}

#[test]
fn fd_races_through_traffic_faster_than_cf_pp_without_contact() {
    // The paper's table: lane-keepers, whom CF-PP can only follow.
    let mut config = RaceConfig::new(Arc::new(Track::builtin()));
    config.traffic = TrafficConfig { count: 10, seed: 1, model: TrafficModel::LaneKeeping, ..TrafficConfig::default() };
    let cf_pp = race::run(&config, |_| {}).expect("valid settings").0;
    config.planner = PlannerKind::Fd;
    let fd = race::run(&config, |_| {}).expect("valid settings").0;
    assert!(fd.completed && fd.collisions == 0 && fd.off_track_events == 0, "{fd:?}");
    let again = race::run(&config, |_| {}).expect("valid settings").0;
    assert_eq!((fd.lap_time_s, fd.sim_steps), (again.lap_time_s, again.sim_steps), "same seed, same race");
    assert!(fd.lap_time_s.unwrap_or(f64::INFINITY) < 0.8 * cf_pp.lap_time_s.unwrap_or(0.0), "{fd:?} vs {cf_pp:?}");
}

#[test]
fn fd_overtakes_a_single_car() {
    let mut config = OvertakeConfig::new(Arc::new(Track::builtin()), PlannerKind::Fd, 1);
    config.runs = 10;
    let result = overtake::run(&config).expect("valid settings");
    assert!(result.success_rate >= 0.9, "{result:?}");
    assert_eq!(result.collisions, 0, "{result:?}");
    // The same seeds give the same runs.
    let again = overtake::run(&config).expect("valid settings");
    let key = |r: &overtake::OvertakeResult| {
        r.outcomes.iter().map(|o| (o.success, o.time_s, o.distance_m)).collect::<Vec<_>>()
    };
    assert_eq!(key(&result), key(&again));
    // CF-PP never changes lanes: behind a car in its lane it follows, without contact, and never passes.
    config.planner = PlannerKind::CfPp;
    config.traffic = TrafficConfig { model: TrafficModel::LaneKeeping, max_offset: 0.0, ..TrafficConfig::default() };
    config.distance_limit = 800.0;
    config.runs = 3;
    let cf_pp = overtake::run(&config).expect("valid settings");
    assert_eq!((cf_pp.success_rate, cf_pp.collisions), (0.0, 0), "{cf_pp:?}");
    assert!(cf_pp.outcomes.iter().all(|o| o.passed == 0 && o.distance_m > 800.0), "{cf_pp:?}");
}

#[test]
fn in_dense_traffic_every_published_plan_passes_the_exact_check_or_brakes() {
    use lap_planner::fd::FdConfig;
    use lap_sim::session::Session;
    use lap_sim::traffic::TrafficDriver;
    let track = Arc::new(Track::builtin());
    let reference = {
        let config = RaceConfig::new(track.clone());
        Arc::new(setup::reference_speed(&track, &config.car, config.reference))
    };
    // FD's own settings, and a careless point model that relies on the exact check to keep it out of
    // the other cars.
    let careless = FdConfig { d_safe: 1.0, d_safe_lateral: 0.5, ..FdConfig::default() };
    for (fd, must_replace) in [(FdConfig::default(), false), (careless, true)] {
        let mut config = RaceConfig::new(track.clone());
        config.planner = PlannerKind::Fd;
        config.fd = fd;
        let min_distance = config.fd.min_distance;
        let (mut steps, mut replaced) = (0, 0);
        for start in [200.0, 1800.0, 3300.0] {
            // Five cars in a tight group across the road, slower than the ego.
            let group = (0..5)
                .map(|k| (start + 30.0 + 9.0 * k as f64, TrafficDriver::new(-2.5 + 1.25 * k as f64, 0.55)))
                .collect();
            let ego = (start, 0.0, 0.6 * reference.speed_at(start));
            let mut session = Session::new(&config, reference.clone(), ego, group).expect("valid settings");
            for _ in 0..2000 {
                session.step();
                let stats = session.last_stats().copied().expect("FD reports stats");
                steps += 1;
                replaced += usize::from(stats.replaced);
                assert!(stats.exact_clearance >= min_distance || stats.speed_level == 0.0, "{stats:?}");
            }
            assert_eq!(session.world().cars()[0].collisions, 0, "careless = {must_replace}");
        }
        assert_eq!(steps, 6000);
        assert_eq!(replaced > 0, must_replace, "{replaced} of {steps} plans replaced");
    }
}
