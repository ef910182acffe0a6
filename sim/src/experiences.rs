//! The hindsight oracle and the experiences it labels: the seed of the switcher's database U.
//!
//! A situation is drawn (a point on the track, the ego's speed, zero to six cars around it at random
//! gaps, lanes and speeds: clear straights, corners, single slow cars closing fast, dense groups), driven
//! for a short settling time, and branched: the deterministic simulator rolls out each of the six
//! commands (fd|sa x acc|keep|dec) from that same moment for a few seconds. The label is the best
//! outcome: no contact and no off-track first, then the most progress; progress within a tolerance of
//! the best counts as a tie, which goes to FD (the cheaper mode) and then to `keep`, `acc`, `dec`.

use std::sync::Arc;

use lap_planner::planner::{ConfigError, Decision};
use lap_planner::reference::SpeedEnvelope;
use lap_proto::{Mode, SceneSnapshot, SpeedCommand};
use switcher_svc::experience::Experience;

use crate::race::{PlannerKind, RaceConfig, reference_speed};
use crate::rng::Rng;
use crate::session::Session;
use crate::traffic::TrafficDriver;

/// The six commands, in the order ties are broken.
pub const COMMANDS: [Decision; 6] = [
    Decision { mode: Mode::Fd, speed: SpeedCommand::Keep },
    Decision { mode: Mode::Fd, speed: SpeedCommand::Acc },
    Decision { mode: Mode::Fd, speed: SpeedCommand::Dec },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Keep },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Acc },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Dec },
];

/// How situations are drawn and judged.
#[derive(Debug, Clone)]
pub struct OracleConfig {
    pub race: RaceConfig,
    /// Situations drawn from seeds `seed..seed + samples`.
    pub samples: usize,
    pub seed: u64,
    /// Driving before the branch (the cars settle into their lanes and speeds), s.
    pub settle_s: f64,
    /// Each command's rollout, s.
    pub horizon_s: f64,
    /// Progress within this share of the best counts as a tie.
    pub tie_share: f64,
}

impl OracleConfig {
    pub fn new(race: RaceConfig) -> Self {
        Self { race, samples: 400, seed: 1, settle_s: 0.5, horizon_s: 3.0, tie_share: 0.02 }
    }

    /// The oracle that labelled the shipped seed set and test split: the built-in circuit among
    /// lane-keepers.
    pub fn shipped() -> Self {
        let mut race = RaceConfig::new(Arc::new(lap_planner::track::Track::builtin()));
        race.traffic.model = crate::traffic::TrafficModel::LaneKeeping;
        Self::new(race)
    }
}

/// One command's rollout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rollout {
    pub decision: Decision,
    pub progress_m: f64,
    pub collisions: u64,
    pub off_track: u64,
}

impl Rollout {
    fn clean(&self) -> bool {
        self.collisions == 0 && self.off_track == 0
    }
}

/// The oracle's best of `rollouts` (in [`COMMANDS`] order), as described in the module docs.
pub fn best(rollouts: &[Rollout], tie_share: f64) -> Rollout {
    // Clean runs first; among runs with trouble, fewer contacts first.
    let class = |r: &Rollout| if r.clean() { 0 } else { 1 + r.collisions.min(1) };
    let top = rollouts.iter().map(class).min().unwrap_or(0);
    let candidates: Vec<&Rollout> = rollouts.iter().filter(|r| class(r) == top).collect();
    let most = candidates.iter().map(|r| r.progress_m).fold(f64::NEG_INFINITY, f64::max);
    let tolerance = tie_share * most.abs().max(1.0);
    *candidates.into_iter().find(|r| r.progress_m >= most - tolerance).unwrap_or(&rollouts[0])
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
    let mut base_config = race.clone();
    base_config.planner = PlannerKind::Sa;
    let mut session = Session::new(&base_config, reference.clone(), (start, rng.range(-1.5, 1.5), ego_speed), traffic)?;
    let settle = (config.settle_s * race.rate_hz).round() as u64;
    for _ in 0..settle {
        session.step();
    }
    let scene = session.scene(seed, planned);
    Ok((session, scene))
}

/// Draws situation `seed`, labels it, and returns it as an experience (id `seed`).
pub fn label(config: &OracleConfig, planned: &SpeedEnvelope, seed: u64) -> Result<Experience, ConfigError> {
    let race = &config.race;
    let (session, scene) = situation(config, planned, seed)?;
    let horizon = (config.horizon_s * race.rate_hz).round() as u64;
    let rollouts = COMMANDS
        .iter()
        .map(|&decision| {
            let mut branch = session.branch(race, decision)?;
            let before = branch.world().cars()[0].clone();
            for _ in 0..horizon {
                branch.step();
                let ego = &branch.world().cars()[0];
                if ego.collisions > before.collisions || ego.off_track_events > before.off_track_events {
                    break;
                }
            }
            let after = &branch.world().cars()[0];
            Ok(Rollout {
                decision,
                progress_m: after.progress - before.progress,
                collisions: after.collisions - before.collisions,
                off_track: after.off_track_events - before.off_track_events,
            })
        })
        .collect::<Result<Vec<_>, ConfigError>>()?;
    let chosen = best(&rollouts, config.tie_share);
    let description = switcher_svc::scene::describe(&scene);
    let summary = |r: &Rollout| {
        let trouble = match (r.collisions, r.off_track) {
            (0, 0) => String::new(),
            (c, 0) => format!(" contact x{c}"),
            (0, o) => format!(" off track x{o}"),
            (c, o) => format!(" contact x{c} off track x{o}"),
        };
        format!("{}/{} {:+.1} m{trouble}", r.decision.mode, r.decision.speed, r.progress_m)
    };
    Ok(Experience {
        id: seed,
        situation: description.text,
        features: description.features.to_vec(),
        mode: chosen.decision.mode,
        speed: chosen.decision.speed,
        rationale: format!(
            "best of six {:.1} s rollouts: {}",
            config.horizon_s,
            rollouts.iter().map(summary).collect::<Vec<_>>().join(", ")
        ),
        outcome: if chosen.clean() {
            format!("no contact, {:+.1} m in {:.1} s", chosen.progress_m, config.horizon_s)
        } else {
            format!("every command had trouble; least: {}", summary(&chosen))
        },
        provenance: format!(
            "oracle {} seed {seed} s={:.0} m, {} cars",
            race.track.name(),
            scene.track.s,
            session.world().cars().len() - 1
        ),
    })
}

/// Labels `config.samples` situations on `threads` threads; in seed order.
pub fn generate(
    config: &OracleConfig,
    threads: usize,
    progress: impl Fn() + Sync,
) -> Result<Vec<Experience>, ConfigError> {
    let race = &config.race;
    let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
    let seeds: Vec<u64> = (0..config.samples as u64).map(|k| config.seed + k).collect();
    per_seed(&seeds, threads, progress, |seed| label(config, &planned, seed))
}

/// `work` on each of `seeds`, split in order over `threads` threads, `progress` called after each; the
/// results in seed order, or the first error.
pub(crate) fn per_seed<T: Send, E: Send>(
    seeds: &[u64],
    threads: usize,
    progress: impl Fn() + Sync,
    work: impl Fn(u64) -> Result<T, E> + Sync,
) -> Result<Vec<T>, E> {
    let chunk = seeds.len().div_ceil(threads.max(1)).max(1);
    let parts = std::thread::scope(|scope| {
        let workers: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                let (work, progress) = (&work, &progress);
                scope.spawn(move || {
                    part.iter()
                        .map(|&seed| {
                            let done = work(seed);
                            progress();
                            done
                        })
                        .collect::<Result<Vec<_>, _>>()
                })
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
    fn situations_are_labelled_deterministically_with_their_rollouts() {
        let config = OracleConfig { samples: 2, horizon_s: 1.0, ..OracleConfig::shipped() };
        let labelled = generate(&config, 2, || {}).expect("runs");
        assert_eq!(labelled.iter().map(|e| e.id).collect::<Vec<_>>(), [1, 2]);
        for e in &labelled {
            e.validate().expect("valid");
            let chosen = format!("{}/{} ", e.mode, e.speed);
            assert!(e.rationale.matches(" m").count() >= 6 && e.rationale.contains(&chosen), "{e:?}");
        }
        assert_eq!(generate(&config, 1, || {}).expect("runs"), labelled, "one thread or two, the same labels");
    }

    fn rollout(k: usize, progress_m: f64, collisions: u64, off_track: u64) -> Rollout {
        Rollout { decision: COMMANDS[k], progress_m, collisions, off_track }
    }

    #[test]
    fn the_best_is_clean_then_furthest_and_ties_go_to_fd_keep() {
        let runs = [rollout(0, 50.0, 1, 0), rollout(1, 49.0, 0, 0), rollout(3, 60.0, 0, 1), rollout(5, 40.0, 0, 0)];
        assert_eq!(best(&runs, 0.01).decision, COMMANDS[1], "the furthest clean run");
        let ties = [rollout(0, 49.9, 0, 0), rollout(3, 50.0, 0, 0)];
        assert_eq!(best(&ties, 0.02).decision, COMMANDS[0], "within 2 %: FD");
        let trouble = [rollout(0, 50.0, 1, 0), rollout(2, 30.0, 0, 1)];
        assert_eq!(best(&trouble, 0.01).decision, COMMANDS[2], "off track beats a contact");
    }
}
