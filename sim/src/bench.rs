//! Benchmarks that print figures: `lap bench sim` (physics steps per second with traffic, on one core,
//! including the ego's planner and every background driver) and `lap bench planner` (the planner's step
//! time in closed loop, read from its own stats, which time it with the injected monotonic clock).

use std::sync::Arc;
use std::time::Instant;

use lap_planner::track::Track;
use serde::Serialize;

use lap_planner::fd::FdConfigError;

use crate::race::{self, PlannerKind, RaceConfig};
use crate::session::Session;
use crate::traffic::{TrafficConfig, TrafficDriver};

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
pub fn sim(track: Arc<Track>, cars: usize, runs: usize) -> Result<SimBench, FdConfigError> {
    let mut config = RaceConfig::new(track.clone());
    config.traffic = TrafficConfig { count: cars, ..TrafficConfig::default() };
    let mut rates = Vec::with_capacity(runs);
    let mut steps = 0;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        let (result, _) = race::run(&config, |_| {})?;
        steps = result.sim_steps;
        rates.push(result.sim_steps as f64 / start.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    Ok(SimBench {
        track: track.name().to_string(),
        background_cars: cars,
        runs: rates.len(),
        steps_per_run: steps,
        steps_per_s_median: rates[rates.len() / 2],
        steps_per_s_min: rates[0],
        steps_per_s_max: rates[rates.len() - 1],
    })
}

/// One obstacle count's figures in `lap bench planner`.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerBenchRow {
    pub obstacles: usize,
    pub steps: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
    /// Steps where some candidate was feasible, as a share.
    pub feasible_share: f64,
    /// Obstacles the planner took into account, on average over the steps.
    pub mean_obstacles: f64,
}

/// What `lap bench planner --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerBench {
    pub mode: String,
    pub track: String,
    pub horizon_steps: usize,
    pub horizon_s: f64,
    pub paths: usize,
    pub speed_levels: usize,
    pub candidates: usize,
    pub rows: Vec<PlannerBenchRow>,
}

/// Times the FD planner's step in closed loop: the ego behind a group of `n` cars (alternating lanes,
/// 12 m apart) that drives at the full-grip v*, never slower than the ego's own reference, so the cars
/// stay ahead and in range; each row reports how many the planner took into account on average.
pub fn planner(track: Arc<Track>, counts: &[usize], steps: usize) -> Result<PlannerBench, FdConfigError> {
    let mut config = RaceConfig::new(track.clone());
    config.planner = PlannerKind::Fd;
    let fd = config.fd.clone();
    let reference = Arc::new(race::reference_speed(&track, &config.car, config.reference));
    let mut rows = Vec::with_capacity(counts.len());
    for &n in counts {
        let group = (0..n)
            .map(|k| (25.0 + 12.0 * k as f64, TrafficDriver::new(if k % 2 == 0 { -2.0 } else { 2.0 }, 1.0)))
            .collect();
        let mut session = Session::new(&config, reference.clone(), (0.0, 0.0, reference.speed_at(0.0)), group)?;
        let mut times = Vec::with_capacity(steps);
        let (mut feasible, mut seen) = (0, 0);
        for _ in 0..steps {
            session.step();
            if let Some(stats) = session.last_stats() {
                times.push(stats.solve_ns as f64 / 1e3);
                feasible += usize::from(stats.feasible);
                seen += stats.obstacles;
            }
        }
        times.sort_by(f64::total_cmp);
        let at = |q: f64| {
            times.get(((times.len() as f64 * q) as usize).min(times.len().saturating_sub(1))).copied().unwrap_or(0.0)
        };
        let count = times.len().max(1) as f64;
        rows.push(PlannerBenchRow {
            obstacles: n,
            steps: times.len(),
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us: times.last().copied().unwrap_or(0.0),
            mean_us: times.iter().sum::<f64>() / count,
            feasible_share: feasible as f64 / count,
            mean_obstacles: seen as f64 / count,
        });
    }
    Ok(PlannerBench {
        mode: "fd".into(),
        track: track.name().to_string(),
        horizon_steps: fd.horizon,
        horizon_s: fd.horizon as f64 * fd.dt,
        paths: fd.paths,
        speed_levels: fd.speed_levels.len(),
        candidates: fd.candidates(),
        rows,
    })
}
