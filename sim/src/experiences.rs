//! The hindsight oracle's experiences: the seed of the switcher's database U and the test split.
//!
//! A situation is drawn (a point on the track, the ego's speed, zero to six cars around it at random
//! gaps, lanes and speeds: clear straights, corners, single slow cars closing fast, dense groups; one of
//! the six commands in force), driven for a short settling time, and branched: each command's outcome
//! over sampled futures (`outcomes`) becomes the experience's table. The experience's command is the
//! one of best mean value, and its texts summarise the table; a policy or an evaluation uses the table
//! itself.

use std::sync::Arc;

use lap_planner::planner::ConfigError;
use lap_planner::reference::SpeedEnvelope;
use lap_planner::track::Track;
use lap_proto::SceneSnapshot;
use switcher_svc::experience::Experience;
use switcher_svc::outcome::COMMANDS;

use crate::outcomes::{OutcomeConfig, Table, label, score};
use crate::perception::PerceptionNoise;
use crate::race::{PlannerKind, RaceConfig, reference_speed};
use crate::rng::Rng;
use crate::session::Session;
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

/// Situation `table.seed`, taken as `scene`, as an experience (id `seed`) carrying its table.
pub fn experience(config: &OutcomeConfig, table: Table, scene: &SceneSnapshot) -> Experience {
    let scored = score(&config.value, config.tie_share, &table.outcomes);
    let description = switcher_svc::scene::describe(scene);
    let best = COMMANDS[scored.best];
    let means: Vec<String> =
        COMMANDS.iter().zip(&scored.mean).map(|(c, m)| format!("{} {m:+.1} m", label(*c))).collect();
    let ties: Vec<String> = scored.ties.iter().map(|&k| label(COMMANDS[k])).collect();
    let futures = table.outcomes.futures();
    let row = &table.outcomes.rows[scored.best];
    let mean = |f: &dyn Fn(&switcher_svc::outcome::Outcome) -> f64| row.iter().map(f).sum::<f64>() / futures as f64;
    let trouble = row.iter().filter(|o| !o.clean()).count();
    Experience {
        id: table.seed,
        situation: description.text,
        features: description.features.to_vec(),
        mode: best.mode,
        speed: best.speed,
        rationale: format!(
            "mean value (progress + {} s x the speed at the end) over {futures} futures ({:.1} s held, then {} for {:.1} s): {}; tied with the best: {}",
            config.value.speed_weight_s,
            config.hold_s,
            label(config.base),
            config.tail_s,
            means.join(", "),
            ties.join(" ")
        ),
        outcome: format!(
            "{}: {:+.1} m, {:.1} m/s at the end, {}",
            label(best),
            mean(&|o| o.progress_m),
            mean(&|o| o.end_speed),
            match trouble {
                0 => "no contact".to_string(),
                n if scored.no_clean_command() =>
                    format!("trouble in {n} of {futures} futures (every command had some)"),
                n => format!("trouble in {n} of {futures} futures"),
            }
        ),
        provenance: format!(
            "oracle {} seed {} s={:.0} m, {} cars seen",
            config.oracle.race.track.name(),
            table.seed,
            scene.track.s,
            scene.obstacles.len()
        ),
        outcomes: Some(table.outcomes),
    }
}

/// The track an oracle experience was drawn on, from its provenance.
pub fn track_of(e: &Experience) -> Option<&str> {
    e.provenance.strip_prefix("oracle ")?.split(" seed ").next()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_experience_carries_its_table_and_names_its_best_command() {
        let oracle = OracleConfig { samples: 2, ..OracleConfig::shipped(Arc::new(Track::builtin())) };
        let config = OutcomeConfig { futures: 2, hold_s: 0.5, tail_s: 0.5, ..OutcomeConfig::new(oracle) };
        let made = crate::outcomes::tables(&config, 2, &[], |_, _| {}).expect("runs");
        assert_eq!(made.iter().map(|(t, _)| t.seed).collect::<Vec<_>>(), [1, 2]);
        for (table, scene) in made {
            let e = experience(&config, table.clone(), &scene);
            e.validate().expect("valid");
            let scored = score(&config.value, config.tie_share, &table.outcomes);
            assert_eq!((e.mode, e.speed), (COMMANDS[scored.best].mode, COMMANDS[scored.best].speed));
            assert!(e.rationale.matches(" m").count() >= 6 && e.outcome.starts_with(&label(COMMANDS[scored.best])));
            assert_eq!(track_of(&e), Some("builtin"), "{}", e.provenance);
            assert_eq!(e.outcomes.as_ref(), Some(&table.outcomes));
            let line = serde_json::to_string(&e).expect("json");
            assert!(line.starts_with(r#"{"schema":2,"#), "{line}");
            assert_eq!(serde_json::from_str::<Experience>(&line).expect("read back"), e);
        }
    }
}
