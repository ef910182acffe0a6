//! The situations the hindsight oracle branches: a point on the track, the ego's speed, zero to six cars
//! around it at random gaps, lanes and speeds (clear straights, corners, single slow cars closing fast,
//! dense groups), one of the six commands in force, driven for a short settling time; and the work over
//! many of them, split across threads.

use std::sync::Arc;

use lap_planner::plan::ConfigError;
use lap_planner::reference::SpeedEnvelope;
use lap_planner::track::Track;
use lap_proto::SceneSnapshot;
use lap_switcher::outcome::COMMANDS;

use crate::perception::PerceptionNoise;
use crate::rng::Rng;
use crate::session::Session;
use crate::setup::{PlannerKind, RaceConfig, reference_speed};
use crate::traffic::{Surprises, TrafficDriver, TrafficModel};

/// How situations are drawn.
#[derive(Debug, Clone)]
pub struct OracleConfig {
    pub race: RaceConfig,
    /// Situations drawn from seeds `seed..seed + samples`.
    pub samples: usize,
    pub seed: u64,
    /// Driving before the branch (the cars settle into their lanes and speeds), s.
    pub settle_s: f64,
}

impl OracleConfig {
    pub fn new(race: RaceConfig) -> Self {
        Self { race, samples: 400, seed: 1, settle_s: 0.5 }
    }

    /// The oracle of the shipped seed set and test split on `track`: IDM/MOBIL drivers with surprises,
    /// seen through perception errors of level 1.
    pub fn shipped(track: Arc<Track>) -> Self {
        let mut race = RaceConfig::new(track);
        race.traffic.model = TrafficModel::IdmMobil;
        race.traffic.surprises = Surprises::DEFAULT;
        race.perception = PerceptionNoise::at_level(1.0, 0.0);
        Self::new(race)
    }
}

/// Situation `seed` at the moment it is branched: the session and the scene the planner sends then.
pub fn situation(
    config: &OracleConfig,
    planned: &SpeedEnvelope,
    seed: u64,
) -> Result<(Session, SceneSnapshot), ConfigError> {
    let race = &config.race;
    let track = &race.track;
    let reference = Arc::new(reference_speed(track, &race.car, race.reference));
    let mut rng = Rng::new(seed);
    let start = rng.range(0.0, track.length());
    let ego_speed = rng.range(0.5, 1.0) * reference.speed_at(start);
    let cars = [0, 0, 1, 1, 2, 3, 4, 5, 6][(rng.range(0.0, 9.0) as usize).min(8)];
    let slow = rng.range(0.3, 0.8);
    let mut s = start + rng.range(12.0, 80.0);
    let traffic: Vec<(f64, TrafficDriver)> = (0..cars)
        .map(|_| {
            let across = rng.unit();
            let share = (slow + rng.range(-0.08, 0.08)).clamp(0.25, 0.9);
            let car = (s, TrafficDriver::of_model(&race.traffic, across, share, &mut rng));
            s += rng.range(8.0, 40.0);
            car
        })
        .collect();
    let in_force = COMMANDS[(rng.unit() * COMMANDS.len() as f64) as usize % COMMANDS.len()];
    let mut base_config = race.clone();
    // The drivers' surprises and the ego's perception errors are drawn from the situation's own seed.
    base_config.traffic.seed = seed;
    base_config.planner = match in_force.mode {
        lap_proto::Mode::Fd => PlannerKind::Fd,
        lap_proto::Mode::Sa => PlannerKind::Sa,
    };
    let mut session = Session::new(&base_config, reference.clone(), (start, rng.range(-1.5, 1.5), ego_speed), traffic)?;
    session.set_decision(in_force);
    let settle = (config.settle_s * race.rate_hz).round() as u64;
    for _ in 0..settle {
        session.step();
    }
    let scene = session.scene(seed, planned, in_force);
    Ok((session, scene))
}

/// `work` on each of `seeds`, split in order over `threads` threads; the results in seed order, or the
/// first error.
pub(crate) fn per_seed<T: Send, E: Send>(
    seeds: &[u64],
    threads: usize,
    work: impl Fn(u64) -> Result<T, E> + Sync,
) -> Result<Vec<T>, E> {
    let chunk = seeds.len().div_ceil(threads.max(1)).max(1);
    let parts = std::thread::scope(|scope| {
        let workers: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                let work = &work;
                scope.spawn(move || part.iter().map(|&seed| work(seed)).collect::<Result<Vec<_>, _>>())
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
            .collect::<Vec<_>>()
    });
    let mut all = Vec::with_capacity(seeds.len());
    for part in parts {
        all.extend(part?);
    }
    Ok(all)
}
