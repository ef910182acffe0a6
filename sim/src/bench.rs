//! `lap bench sim`: how many physics steps per second the simulator runs with traffic, on one core,
//! including the ego's planner and every background driver.

use std::sync::Arc;
use std::time::Instant;

use lap_planner::track::Track;
use serde::Serialize;

use crate::race::{self, RaceConfig};
use crate::traffic::TrafficConfig;

/// The figures `lap bench sim --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    pub track: String,
    pub background_cars: usize,
    pub runs: usize,
    pub steps_per_run: u64,
    /// Median over the runs, steps per wall-clock second.
    pub steps_per_s_median: f64,
    pub steps_per_s_min: f64,
    pub steps_per_s_max: f64,
}

/// Races one lap `runs` times on `track` with `cars` background cars and reports the step rate.
pub fn sim(track: Arc<Track>, cars: usize, runs: usize) -> SimBench {
    let mut config = RaceConfig::new(track.clone());
    config.traffic = TrafficConfig { count: cars, ..TrafficConfig::default() };
    let mut rates = Vec::with_capacity(runs);
    let mut steps = 0;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        let (result, _) = race::run(&config, |_| {});
        steps = result.sim_steps;
        rates.push(result.sim_steps as f64 / start.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    SimBench {
        track: track.name().to_string(),
        background_cars: cars,
        runs: rates.len(),
        steps_per_run: steps,
        steps_per_s_median: rates[rates.len() / 2],
        steps_per_s_min: rates[0],
        steps_per_s_max: rates[rates.len() - 1],
    }
}
