//! Races through the simulator with the planners, on the built-in circuit and on real tracks.

use std::sync::Arc;

use lap_planner::reference::speed_envelope;
use lap_planner::track::Track;
use lap_planner::vehicle::VehicleParams;
use lap_sim::race::{self, RaceResult};
use lap_sim::setup::RaceConfig;
use lap_sim::traffic::TrafficConfig;

use crate::shared;

fn clear_lap(track: Track) -> RaceResult {
    let (result, _) = race::run(&RaceConfig::new(Arc::new(track)), |_| {}).expect("valid settings");
    result
}

fn assert_clean(result: &RaceResult) {
    assert!(result.completed, "{} not completed: {result:?}", result.track);
    assert_eq!(result.off_track_events, 0, "{}: {result:?}", result.track);
    assert_eq!(result.collisions, 0, "{}: {result:?}", result.track);
    let lap = result.lap_time_s.unwrap_or(f64::INFINITY);
    // CF-PP drives at 90 % of the envelope: slower than the bound, but not absurdly.
    assert!(
        lap > result.envelope_lap_time_s && lap < 1.4 * result.envelope_lap_time_s,
        "{}: lap {lap} vs envelope {}",
        result.track,
        result.envelope_lap_time_s
    );
}

#[test]
fn cf_pp_laps_the_builtin_circuit_cleanly() {
    let result = clear_lap(Track::builtin());
    assert_clean(&result);
    assert!(result.max_speed_kmh > 180.0, "{result:?}");
}

#[test]
fn cf_pp_laps_macau_cleanly() {
    let track = Track::load(&shared("tracks/macau_guia_ref_path.txt"), 10.0).expect("Macau path loads");
    assert_clean(&clear_lap(track));
}

#[test]
fn cf_pp_laps_every_tumftm_track_cleanly() {
    for name in ["Budapest", "Monza", "Norisring", "Silverstone", "Spa"] {
        let track = Track::load(&shared(&format!("tracks/tumftm/tracks/{name}.csv")), 10.0).expect("track loads");
        assert_clean(&clear_lap(track));
    }
}

#[test]
fn the_same_seed_gives_the_same_race_and_traffic_slows_cf_pp() {
    let mut config = RaceConfig::new(Arc::new(Track::builtin()));
    config.traffic = TrafficConfig { count: 10, seed: 42, ..TrafficConfig::default() };
    let (a, _) = race::run(&config, |_| {}).expect("valid settings");
    let (b, _) = race::run(&config, |_| {}).expect("valid settings");
    assert_eq!(
        (a.lap_time_s, a.sim_steps, a.collisions, a.off_track_events),
        (b.lap_time_s, b.sim_steps, b.collisions, b.off_track_events)
    );
    let clear = clear_lap(Track::builtin());
    assert!(a.lap_time_s.unwrap_or(f64::INFINITY) > clear.lap_time_s.unwrap_or(0.0) + 1.0, "{a:?} vs {clear:?}");
    config.traffic.seed = 43;
    let (c, _) = race::run(&config, |_| {}).expect("valid settings");
    assert_ne!(a.sim_steps, c.sim_steps);
}

#[test]
fn monza_raceline_envelope_matches_tumftm_within_ten_percent() {
    let track = Track::load(&shared("tracks/tumftm/racelines/Monza.csv"), 10.0).expect("raceline loads");
    let lap = speed_envelope(&track, &VehicleParams::tumftm_racecar()).lap_time();
    assert!((lap - 134.9).abs() / 134.9 < 0.10, "Monza envelope lap {lap} s");
}

#[test]
fn a_race_plot_is_written() {
    let mut config = RaceConfig::new(Arc::new(Track::builtin()));
    config.traffic = TrafficConfig { count: 3, ..TrafficConfig::default() };
    config.record = true;
    let (result, trace) = race::run(&config, |_| {}).expect("valid settings");
    let dir = std::env::temp_dir().join(format!("lap-plot-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    for name in ["race.png", "race.svg"] {
        let path = dir.join(name);
        lap_sim::plot::race_plot(&path, &config.track, &trace, &result).expect("plot");
        assert!(std::fs::metadata(&path).expect("written").len() > 10_000);
    }
    assert!(lap_sim::plot::race_plot(&dir.join("race.gif"), &config.track, &trace, &result).is_err());
    std::fs::remove_dir_all(&dir).ok();
}
