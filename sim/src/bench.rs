//! Benchmarks that print figures: `lap bench sim` (physics steps per second with traffic, on one core,
//! including the ego's planner and every background driver) and `lap bench planner` (the whole planner
//! step, both modes' work included, with a fixed number of cars in view, on the monotonic clock).

use std::sync::Arc;
use std::time::Instant;

use lap_planner::track::Track;
use serde::Serialize;

use lap_planner::clock::monotonic_ns;
use lap_planner::plan::ConfigError;
use lap_planner::plan::Decision;
use lap_planner::planner::Planner;
use lap_planner::vehicle::VehicleParams;
use lap_proto::{EgoState, Footprint, Mode, Obstacle, Pose2, SpeedCommand, Vec2};

use crate::race;
use crate::setup::{self, RaceConfig};
use crate::traffic::{TrafficConfig, TrafficModel};

/// The figures `lap bench sim --json` prints: each traffic model timed in the same run.
#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    pub track: String,
    pub background_cars: usize,
    pub runs: usize,
    pub models: Vec<SimBenchRow>,
}

/// One traffic model's step rate.
#[derive(Debug, Clone, Serialize)]
pub struct SimBenchRow {
    pub traffic_model: TrafficModel,
    pub steps_per_run: u64,
    /// Median over the runs, steps per wall-clock second.
    pub steps_per_s_median: f64,
    pub steps_per_s_min: f64,
    pub steps_per_s_max: f64,
}

/// Races one lap `runs` times on `track` with `cars` background cars of each traffic model, the models
/// taking turns so that both see the same machine, and reports the step rates.
pub fn sim(track: Arc<Track>, cars: usize, runs: usize) -> Result<SimBench, ConfigError> {
    let models = [TrafficModel::IdmMobil, TrafficModel::LaneKeeping];
    let mut rates = vec![Vec::with_capacity(runs); models.len()];
    let mut steps = [0; 2];
    for _ in 0..runs.max(1) {
        for (k, &model) in models.iter().enumerate() {
            let mut config = RaceConfig::new(track.clone());
            config.traffic = TrafficConfig { count: cars, model, ..TrafficConfig::default() };
            let start = Instant::now();
            let (result, _) = race::run(&config, |_| {})?;
            steps[k] = result.sim_steps;
            rates[k].push(result.sim_steps as f64 / start.elapsed().as_secs_f64());
        }
    }
    let models = models
        .iter()
        .zip(rates.iter_mut().zip(steps))
        .map(|(&traffic_model, (rates, steps_per_run))| {
            rates.sort_by(f64::total_cmp);
            SimBenchRow {
                traffic_model,
                steps_per_run,
                steps_per_s_median: rates[rates.len() / 2],
                steps_per_s_min: rates[0],
                steps_per_s_max: rates[rates.len() - 1],
            }
        })
        .collect();
    Ok(SimBench { track: track.name().to_string(), background_cars: cars, runs: runs.max(1), models })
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
    /// SA's iterations per step, on average (0 in FD).
    pub mean_iterations: f64,
    /// Steps whose published plan came from the mode asked for (the rest: the other mode's fallback).
    pub mode_share: f64,
}

/// What `lap bench planner --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerBench {
    pub mode: Mode,
    pub track: String,
    pub horizon_steps: usize,
    pub horizon_s: f64,
    pub paths: usize,
    pub speed_levels: usize,
    pub candidates: usize,
    /// SA's iterations per step and obstacle slots.
    pub sa_iterations: usize,
    pub sa_slots: usize,
    pub rows: Vec<PlannerBenchRow>,
}

/// Times the planner's step under a decision for `mode`: the ego drives its own plan along the track (each step moves it to the
/// plan's next point) with `n` cars ahead in alternating lanes that drive along the track at its speed, so
/// exactly `n` are in view every step; each row also reports how many the planner took into account.
pub fn planner(track: Arc<Track>, mode: Mode, counts: &[usize], steps: usize) -> Result<PlannerBench, ConfigError> {
    let car = VehicleParams::metagrandprix();
    let config = RaceConfig::new(track.clone());
    let (fd, sa) = (config.fd.clone(), config.sa.clone());
    let speed = Arc::new(setup::reference_speed(&track, &car.with_grip_share(config.planning_grip), config.reference));
    let mut rows = Vec::with_capacity(counts.len());
    for &n in counts {
        let mut planner =
            Planner::new(track.clone(), speed.clone(), car.clone(), fd.clone(), sa.clone(), monotonic_ns)?;
        let (x, y, yaw) = track.to_world(0.0, 0.0);
        let mut ego = EgoState {
            stamp_ns: 0,
            pose: Pose2 { x, y, yaw },
            speed: speed.speed_at(0.0),
            yaw_rate: 0.0,
            accel: 0.0,
            steer_angle: 0.0,
        };
        // Within 20..140 m ahead, so every one is in range.
        let gap = if n > 1 { (120.0 / (n - 1) as f64).min(8.0) } else { 8.0 };
        let lanes: Vec<(f64, f64)> =
            (0..n).map(|k| (20.0 + gap * k as f64, if k % 2 == 0 { -3.5 } else { 3.5 })).collect();
        let mut obstacles: Vec<Obstacle> = Vec::with_capacity(n);
        let mut times = Vec::with_capacity(steps);
        let (mut feasible, mut seen, mut iterations, mut in_mode) = (0, 0, 0, 0);
        for i in 0..steps {
            let ego_s = track.project(ego.pose.x, ego.pose.y, None).s;
            obstacles.clear();
            obstacles.extend(lanes.iter().enumerate().map(|(k, &(ahead, d))| {
                let (x, y, yaw) = track.to_world(ego_s + ahead, d);
                Obstacle {
                    id: k as u64,
                    stamp_ns: ego.stamp_ns,
                    pose: Pose2 { x, y, yaw },
                    velocity: Vec2 { x: ego.speed * yaw.cos(), y: ego.speed * yaw.sin() },
                    footprint: Footprint::Box { length: car.length, width: car.width },
                }
            }));
            let start = monotonic_ns();
            let plan = planner.step(ego.stamp_ns, &ego, &obstacles, Decision { mode, speed: SpeedCommand::Keep });
            times.push(monotonic_ns().saturating_sub(start) as f64 / 1e3);
            feasible += usize::from(plan.stats.feasible);
            seen += plan.stats.obstacles;
            iterations += plan.stats.iterations;
            in_mode += usize::from(plan.stats.mode == mode);
            let next = plan.trajectory.points[1];
            (ego.pose.x, ego.pose.y, ego.pose.yaw, ego.speed) = (next.x, next.y, next.yaw, next.v);
            ego.steer_angle = plan.control.steer * car.max_steer;
            ego.stamp_ns = (i as u64 + 1) * (fd.dt * 1e9) as u64;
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
            mean_iterations: iterations as f64 / count,
            mode_share: in_mode as f64 / count,
        });
    }
    Ok(PlannerBench {
        mode,
        track: track.name().to_string(),
        horizon_steps: fd.horizon,
        horizon_s: fd.horizon as f64 * fd.dt,
        paths: fd.paths,
        speed_levels: fd.speed_levels.len(),
        candidates: fd.candidates(),
        sa_iterations: sa.iterations,
        sa_slots: sa.max_obstacles,
        rows,
    })
}
