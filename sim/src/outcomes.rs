//! Outcome tables, and whether switching can pay at all on them.
//!
//! A switcher's choice is judged by what it leads to, not by a label. From a situation (drawn as the
//! oracle draws them, `experiences::situation`), each of the six commands is held for `hold_s` (the
//! switcher's period) and the run then goes on under `base` for `tail_s` more. Each of `futures` futures
//! draws the other drivers' hidden characters, their hard brakes and the ego's perception errors again from
//! its own seed, the same seed for every command (common random numbers), so that two commands' outcomes
//! differ by the commands alone. A rollout stops at the ego's first at-fault contact or off-track.
//!
//! A rollout's value is its progress plus `speed_weight_s` times its speed at the end (what that speed is
//! worth in the seconds after), less `penalty_m` for an at-fault contact or leaving the track. The tie set
//! of a scene is every command whose mean value is within `tie_share` of the best or not told apart from
//! it by the paired 95 % interval over the futures, and that met trouble in no more futures than the best. The headroom says how often a constant command is as
//! good as the best one, and what the best constant gives away against the per-scene best (the most any
//! switcher could gain).

use lap_planner::arbiter::{RuleConfig, RuleSwitcher};
use lap_planner::planner::{ConfigError, Decision};
use lap_planner::reference::SpeedEnvelope;
use lap_proto::{Mode, SpeedCommand};
use serde::{Deserialize, Serialize};

use crate::experiences::{COMMANDS, OracleConfig, per_seed, situation};
use crate::race::reference_speed;
use crate::rng::Rng;
use crate::session::Session;

/// How the tables are made and scored.
#[derive(Debug, Clone)]
pub struct OutcomeConfig {
    /// The situations (`oracle.samples` of them from `oracle.seed`) and the race they are in.
    pub oracle: OracleConfig,
    pub futures: usize,
    /// The command's hold, then the base policy's tail, s.
    pub hold_s: f64,
    pub tail_s: f64,
    pub base: Decision,
    pub speed_weight_s: f64,
    pub penalty_m: f64,
    pub tie_share: f64,
    /// Draw situations in equal shares of six cells (0, 1 or 2+ cars within 30 m, with or without a curve
    /// tighter than 200 m radius within 200 m) instead of as they come.
    pub stratified: bool,
}

impl OutcomeConfig {
    pub fn new(oracle: OracleConfig) -> Self {
        Self {
            oracle,
            futures: 8,
            hold_s: 1.0,
            tail_s: 2.0,
            base: Decision { mode: Mode::Fd, speed: SpeedCommand::Keep },
            speed_weight_s: 1.0,
            penalty_m: 1000.0,
            tie_share: 0.005,
            stratified: false,
        }
    }

    /// A rollout's value, m (see the module docs).
    pub fn value(&self, o: &Outcome) -> f64 {
        o.progress_m + self.speed_weight_s * o.end_speed - self.penalty_m * f64::from(o.at_fault + o.off_track)
    }
}

/// What one command led to in one future.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub progress_m: f64,
    pub end_speed: f64,
    /// The ego's contacts, those that were its fault, and its departures from the track.
    pub contacts: u32,
    pub at_fault: u32,
    pub off_track: u32,
    /// The smallest exact distance between the ego's footprint and another car's, m (none: no car came
    /// within 30 m).
    pub min_clearance_m: Option<f64>,
    /// Plans that failed the exact safety check.
    pub failed_plans: u32,
    /// The planner's compute time over the rollout by its clock (the wall clock), ms.
    pub cpu_ms: f64,
}

impl Outcome {
    pub fn clean(&self) -> bool {
        self.at_fault == 0 && self.off_track == 0
    }
}

/// One scene's table: for each command of [`COMMANDS`], its outcome in each future.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table {
    pub seed: u64,
    /// Other cars within 30 m of the ego when the scene was taken.
    pub cars_near: usize,
    /// The paper's rules' command for the scene, as an index into [`COMMANDS`].
    pub rule: usize,
    pub rows: Vec<Vec<Outcome>>,
}

/// Cars nearer than this are measured for the clearance, m.
const CLEARANCE_RANGE_M: f64 = 30.0;

/// Rolls out every command of situation `seed` in every future.
pub fn table(config: &OutcomeConfig, planned: &SpeedEnvelope, seed: u64) -> Result<Table, ConfigError> {
    let (session, _) = situation(&config.oracle, planned, seed)?;
    table_of(config, &session, seed)
}

/// Rolls out every command from `session`'s present in every future; `seed` draws the futures and
/// names the table.
pub fn table_of(config: &OutcomeConfig, session: &Session, seed: u64) -> Result<Table, ConfigError> {
    let race = &config.oracle.race;
    let ego0 = session.world().cars()[0].clone();
    let cars_near = session.world().cars()[1..]
        .iter()
        .filter(|c| (c.state.x - ego0.state.x).hypot(c.state.y - ego0.state.y) <= CLEARANCE_RANGE_M)
        .count();
    let rule = {
        let mut view = session.branch(race, config.base)?;
        let (ego, obstacles) = view.ego_view();
        let decided = RuleSwitcher::new(RuleConfig::default())?.decide(&ego, obstacles, &race.track);
        COMMANDS.iter().position(|c| c.mode == decided.mode && c.speed == decided.speed).unwrap_or(0)
    };
    let hold = (config.hold_s * race.rate_hz).round() as u64;
    let steps = hold + (config.tail_s * race.rate_hz).round() as u64;
    let mut rows = vec![Vec::with_capacity(config.futures); COMMANDS.len()];
    let mut future_seeds = Rng::new(seed ^ 0xF07E_5EED_0000_0001);
    for _ in 0..config.futures {
        let future_seed = future_seeds.next_u64();
        let mut future = session.branch(race, config.base)?;
        future.redraw_future(race, future_seed);
        for (row, &decision) in rows.iter_mut().zip(&COMMANDS) {
            let mut run = future.branch(race, decision)?;
            let (fault0, plans0) = (run.judge().at_fault(), run.plans().unsafe_plans);
            let mut outcome = Outcome {
                progress_m: 0.0,
                end_speed: 0.0,
                contacts: 0,
                at_fault: 0,
                off_track: 0,
                min_clearance_m: None,
                failed_plans: 0,
                cpu_ms: 0.0,
            };
            for step in 0..steps {
                if step == hold {
                    run.set_decision(config.base);
                }
                run.step();
                outcome.cpu_ms += run.last_stats().map_or(0.0, |s| s.solve_ns as f64 / 1e6);
                let clearance = run.world().clearance(0, CLEARANCE_RANGE_M);
                if clearance.is_finite() {
                    outcome.min_clearance_m = Some(outcome.min_clearance_m.map_or(clearance, |m| m.min(clearance)));
                }
                let ego = &run.world().cars()[0];
                outcome.contacts = (ego.collisions - ego0.collisions) as u32;
                outcome.at_fault = (run.judge().at_fault() - fault0) as u32;
                outcome.off_track = (ego.off_track_events - ego0.off_track_events) as u32;
                if !outcome.clean() {
                    break;
                }
            }
            let ego = &run.world().cars()[0];
            outcome.progress_m = ego.progress - ego0.progress;
            outcome.end_speed = ego.state.speed;
            outcome.failed_plans = (run.plans().unsafe_plans - plans0) as u32;
            row.push(outcome);
        }
    }
    Ok(Table { seed, cars_near, rule, rows })
}

/// The cell of [`OutcomeConfig::stratified`] situation `seed` falls in.
fn cell(config: &OutcomeConfig, planned: &SpeedEnvelope, seed: u64) -> Result<usize, ConfigError> {
    let (session, scene) = situation(&config.oracle, planned, seed)?;
    let cars = session.world().cars();
    let near = cars[1..]
        .iter()
        .filter(|c| (c.state.x - cars[0].state.x).hypot(c.state.y - cars[0].state.y) <= CLEARANCE_RANGE_M)
        .count();
    let curve = config.oracle.race.track.max_curvature_ahead(scene.track.s, 200.0).abs() > 1.0 / 200.0;
    Ok(near.min(2) * 2 + usize::from(curve))
}

/// The situations' seeds: `config.oracle.samples` of them from `config.oracle.seed`, as they come or in
/// equal shares of the cells (the first seeds of each, in seed order).
fn scene_seeds(config: &OutcomeConfig, planned: &SpeedEnvelope) -> Result<Vec<u64>, ConfigError> {
    let (n, first) = (config.oracle.samples, config.oracle.seed);
    if !config.stratified {
        return Ok((0..n as u64).map(|k| first + k).collect());
    }
    const CELLS: usize = 6;
    let quota = n.div_ceil(CELLS);
    let (mut counts, mut seeds) = ([0usize; CELLS], Vec::with_capacity(n));
    // Some cells may be rare on a track: give up on them after 50 draws a scene.
    for seed in (first..).take(50 * n) {
        let c = cell(config, planned, seed)?;
        if counts[c] < quota {
            counts[c] += 1;
            seeds.push(seed);
            if seeds.len() == n {
                break;
            }
        }
    }
    Ok(seeds)
}

/// The tables of `config.oracle.samples` situations on `threads` threads, in seed order.
pub fn tables(config: &OutcomeConfig, threads: usize, progress: impl Fn() + Sync) -> Result<Vec<Table>, ConfigError> {
    let race = &config.oracle.race;
    let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
    let seeds = scene_seeds(config, &planned)?;
    per_seed(&seeds, threads, progress, |seed| table(config, &planned, seed))
}

/// A scene's commands, scored.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// Each command's mean value over the futures, m.
    pub mean: Vec<f64>,
    /// The command with the best mean.
    pub best: usize,
    /// The commands tied with it (the best included).
    pub ties: Vec<usize>,
    /// Each command's share of futures with an at-fault contact or an off-track.
    pub trouble: Vec<f64>,
}

impl Scored {
    /// Command `k`'s regret: how far its mean falls short of the best one's, as a share of the best's
    /// (at least 1 m).
    pub fn regret(&self, k: usize) -> f64 {
        (self.mean[self.best] - self.mean[k]) / self.mean[self.best].abs().max(1.0)
    }

    /// Whether every command met trouble in some future.
    pub fn no_clean_command(&self) -> bool {
        self.trouble.iter().all(|&t| t > 0.0)
    }

    /// Whether choosing `k` risks trouble where a command without any exists.
    pub fn unsafe_choice(&self, k: usize) -> bool {
        self.trouble[k] > 0.0 && self.trouble.contains(&0.0)
    }
}

/// Scores `table` under `config`'s value and tie rule.
pub fn score(config: &OutcomeConfig, table: &Table) -> Scored {
    let values: Vec<Vec<f64>> = table.rows.iter().map(|row| row.iter().map(|o| config.value(o)).collect()).collect();
    let mean: Vec<f64> = values.iter().map(|v| v.iter().sum::<f64>() / v.len().max(1) as f64).collect();
    let best = (0..mean.len()).fold(0, |b, k| if mean[k] > mean[b] { k } else { b });
    let trouble: Vec<f64> = table
        .rows
        .iter()
        .map(|row| row.iter().filter(|o| !o.clean()).count() as f64 / row.len().max(1) as f64)
        .collect();
    let tolerance = config.tie_share * mean[best].abs().max(1.0);
    let ties = (0..mean.len())
        .filter(|&k| {
            let gap = mean[best] - mean[k];
            trouble[k] <= trouble[best] && (gap <= tolerance || gap <= 1.96 * paired_se(&values[best], &values[k]))
        })
        .collect();
    Scored { mean, best, ties, trouble }
}

/// The standard error of the mean of the paired differences `a - b` (0 with fewer than two pairs).
fn paired_se(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 2 {
        return 0.0;
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let m = d.iter().sum::<f64>() / n as f64;
    let var = d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64;
    (var / n as f64).sqrt()
}

/// A mean and its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    pub mean: f64,
    pub low: f64,
    pub high: f64,
}

/// The mean of `values` and its 95 % bootstrap interval (`resamples` resamples of the scenes, seeded).
pub fn bootstrap(values: &[f64], resamples: usize, seed: u64) -> Interval {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    if n == 0 {
        return Interval { mean, low: mean, high: mean };
    }
    let mut rng = Rng::new(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[(rng.unit() * n as f64) as usize % n]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * resamples as f64) as usize).min(resamples - 1)];
    Interval { mean, low: at(0.025), high: at(0.975) }
}

/// A policy's figures over the scenes.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyFigures {
    pub policy: String,
    /// Mean regret (a share of the best command's value) with its interval.
    pub regret: Interval,
    /// Scenes where it risked trouble though a command without any existed.
    pub unsafe_rate: f64,
    /// Scenes where its command is in the tie set.
    pub accuracy: f64,
}

/// Whether switching can pay on a set of tables.
#[derive(Debug, Clone, Serialize)]
pub struct Headroom {
    pub scenes: usize,
    pub stratified: bool,
    pub futures: usize,
    pub hold_s: f64,
    pub tail_s: f64,
    pub base: String,
    /// Scenes where every command met trouble in some future: reported here, left out of the rest.
    pub no_clean_command: usize,
    /// Scenes whose tie set holds at most two commands.
    pub decisive: usize,
    /// Scenes where all six tie.
    pub all_tie: usize,
    /// The constant command with the least mean regret, and the share of scenes where it is in the tie set.
    pub best_constant: String,
    pub best_constant_in_ties: f64,
    /// Shares of scenes where only FD's commands, or only SA's, are in the tie set.
    pub only_fd_best: f64,
    pub only_sa_best: f64,
    /// The six constant policies, uniform random (its expected regret) and the paper's rules; the oracle's
    /// regret is 0.
    pub policies: Vec<PolicyFigures>,
    /// Compute time of the planner per scene's table, ms (mean).
    pub cpu_ms_per_scene: f64,
}

fn label(d: Decision) -> String {
    format!("{}/{}", d.mode, d.speed)
}

/// The headroom of `tables` under `config`.
pub fn headroom(config: &OutcomeConfig, tables: &[Table]) -> Headroom {
    let scored: Vec<Scored> = tables.iter().map(|t| score(config, t)).collect();
    let judged: Vec<&Scored> = scored.iter().filter(|s| !s.no_clean_command()).collect();
    let n = judged.len().max(1) as f64;
    let share = |f: &dyn Fn(&Scored) -> bool| judged.iter().filter(|s| f(s)).count() as f64 / n;
    let constant = |k: usize| PolicyFigures {
        policy: label(COMMANDS[k]),
        regret: bootstrap(&judged.iter().map(|s| s.regret(k)).collect::<Vec<_>>(), 1000, 7),
        unsafe_rate: share(&|s| s.unsafe_choice(k)),
        accuracy: share(&|s| s.ties.contains(&k)),
    };
    let mut policies: Vec<PolicyFigures> = (0..COMMANDS.len()).map(constant).collect();
    let best_constant =
        (0..COMMANDS.len()).fold(0, |b, k| if policies[k].regret.mean < policies[b].regret.mean { k } else { b });
    let six = COMMANDS.len() as f64;
    let random = PolicyFigures {
        policy: "random".into(),
        regret: bootstrap(
            &judged.iter().map(|s| (0..COMMANDS.len()).map(|k| s.regret(k)).sum::<f64>() / six).collect::<Vec<_>>(),
            1000,
            7,
        ),
        unsafe_rate: judged
            .iter()
            .map(|s| (0..COMMANDS.len()).filter(|&k| s.unsafe_choice(k)).count() as f64 / six)
            .sum::<f64>()
            / n,
        accuracy: judged.iter().map(|s| s.ties.len() as f64 / six).sum::<f64>() / n,
    };
    policies.push(random);
    let rules: Vec<(&Scored, usize)> =
        scored.iter().zip(tables).filter(|(s, _)| !s.no_clean_command()).map(|(s, t)| (s, t.rule)).collect();
    policies.push(PolicyFigures {
        policy: "rule".into(),
        regret: bootstrap(&rules.iter().map(|(s, k)| s.regret(*k)).collect::<Vec<_>>(), 1000, 7),
        unsafe_rate: rules.iter().filter(|(s, k)| s.unsafe_choice(*k)).count() as f64 / n,
        accuracy: rules.iter().filter(|(s, k)| s.ties.contains(k)).count() as f64 / n,
    });
    let only = |mode: Mode| move |s: &Scored| s.ties.iter().all(|&k| COMMANDS[k].mode == mode);
    let cpu: f64 = tables.iter().flat_map(|t| t.rows.iter().flatten()).map(|o| o.cpu_ms).sum();
    Headroom {
        scenes: tables.len(),
        stratified: config.stratified,
        futures: config.futures,
        hold_s: config.hold_s,
        tail_s: config.tail_s,
        base: label(config.base),
        no_clean_command: scored.len() - judged.len(),
        decisive: judged.iter().filter(|s| s.ties.len() <= 2).count(),
        all_tie: judged.iter().filter(|s| s.ties.len() == COMMANDS.len()).count(),
        best_constant: label(COMMANDS[best_constant]),
        best_constant_in_ties: policies[best_constant].accuracy,
        only_fd_best: share(&only(Mode::Fd)),
        only_sa_best: share(&only(Mode::Sa)),
        policies,
        cpu_ms_per_scene: cpu / tables.len().max(1) as f64,
    }
}

/// The headroom in one line.
pub fn headroom_line(h: &Headroom) -> String {
    let best = h.policies.iter().find(|p| p.policy == h.best_constant).map_or(0.0, |p| p.regret.mean);
    format!(
        "headroom over {} {}scenes ({} futures, {:.1} s held then {} for {:.1} s; {} with no clean command left out): \
         the best constant, {}, is in the tie set in {:.0} % of scenes and gives away {:.2} % against the per-scene best; \
         only FD is best in {:.0} %, only SA in {:.0} %; {} decisive scenes, {} where all six tie",
        h.scenes,
        if h.stratified { "stratified " } else { "" },
        h.futures,
        h.hold_s,
        h.base,
        h.tail_s,
        h.no_clean_command,
        h.best_constant,
        100.0 * h.best_constant_in_ties,
        100.0 * best,
        100.0 * h.only_fd_best,
        100.0 * h.only_sa_best,
        h.decisive,
        h.all_tie,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(progress_m: f64, at_fault: u32) -> Outcome {
        Outcome {
            progress_m,
            end_speed: 0.0,
            contacts: at_fault,
            at_fault,
            off_track: 0,
            min_clearance_m: Some(1.0),
            failed_plans: 0,
            cpu_ms: 0.0,
        }
    }

    fn config() -> OutcomeConfig {
        OutcomeConfig { tie_share: 0.01, ..OutcomeConfig::new(OracleConfig::shipped()) }
    }

    #[test]
    fn regret_ties_and_unsafe_choices_on_hand_worked_numbers() {
        // Two futures. fd/keep 100 and 102 (mean 101); fd/acc 110 and 112 (111, the best); fd/dec 110.5 and
        // 111.3 (110.9: within 1 % of 111); sa/keep 90 and 130 (110: 1 m short, but the paired differences,
        // 20 and -18, have a standard error of 19); sa/acc contacts in one future; sa/dec 50 and 52.
        let rows = vec![
            vec![outcome(100.0, 0), outcome(102.0, 0)],
            vec![outcome(110.0, 0), outcome(112.0, 0)],
            vec![outcome(110.5, 0), outcome(111.3, 0)],
            vec![outcome(90.0, 0), outcome(130.0, 0)],
            vec![outcome(115.0, 1), outcome(112.0, 0)],
            vec![outcome(50.0, 0), outcome(52.0, 0)],
        ];
        let s = score(&config(), &Table { seed: 1, cars_near: 1, rule: 0, rows });
        assert_eq!(s.best, 1);
        assert_eq!(s.ties, [1, 2, 3]);
        assert!((s.regret(0) - 10.0 / 111.0).abs() < 1e-12, "{}", s.regret(0));
        assert!((s.regret(5) - 60.0 / 111.0).abs() < 1e-12);
        // sa/acc: (115 - 1000 + 112) / 2 = -386.5.
        assert!((s.mean[4] + 386.5).abs() < 1e-12);
        assert_eq!(s.trouble[4], 0.5);
        assert!(s.unsafe_choice(4) && !s.unsafe_choice(1) && !s.no_clean_command());
    }

    #[test]
    fn the_bootstrap_brackets_the_mean_and_shrinks_with_the_sample() {
        let small: Vec<f64> = (0..10).map(|k| f64::from(k % 2)).collect();
        let large: Vec<f64> = (0..1000).map(|k| f64::from(k % 2)).collect();
        let (a, b) = (bootstrap(&small, 2000, 1), bootstrap(&large, 2000, 1));
        assert_eq!((a.mean, b.mean), (0.5, 0.5));
        assert!(a.low < 0.5 && a.high > 0.5 && b.low < 0.5 && b.high > 0.5);
        // The half-width of a mean of n coin flips is about 1.96 x 0.5 / sqrt(n): 0.31 for 10, 0.031 for 1000.
        assert!((a.high - a.low - 0.62).abs() < 0.15, "{a:?}");
        assert!((b.high - b.low - 0.062).abs() < 0.015, "{b:?}");
        assert_eq!(bootstrap(&[2.0; 5], 100, 1), Interval { mean: 2.0, low: 2.0, high: 2.0 });
    }

    #[test]
    fn futures_repeat_and_differ_among_reactive_drivers() {
        // IDM drivers with surprises, seen through noisy perception: what each future draws moves the
        // outcomes apart, and the same seed gives the same table (but for the compute times).
        let mut oracle = OracleConfig { samples: 1, ..OracleConfig::shipped() };
        oracle.race.traffic.model = crate::traffic::TrafficModel::IdmMobil;
        oracle.race.traffic.surprises = crate::traffic::Surprises::DEFAULT;
        oracle.race.perception = crate::perception::PerceptionNoise::at_level(1.0, 0.0);
        let config = OutcomeConfig { futures: 3, hold_s: 1.0, tail_s: 2.0, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
        // The first of the seeds from 300001 with a car within 30 m.
        let (seed, first) = (300_001..300_050)
            .map(|seed| (seed, table(&config, &planned, seed).expect("rolls out")))
            .find(|(_, t)| t.cars_near > 0)
            .expect("a situation with a car near");
        let timeless = |t: Table| Table {
            rows: t.rows.into_iter().map(|r| r.into_iter().map(|o| Outcome { cpu_ms: 0.0, ..o }).collect()).collect(),
            ..t
        };
        let again = table(&config, &planned, seed).expect("rolls out");
        assert_eq!(timeless(again), timeless(first.clone()), "the same seed, the same table");
        let differ = first.rows.iter().any(|row| row.iter().any(|o| o.progress_m != row[0].progress_m));
        assert!(differ, "{first:?}");
    }

    #[test]
    fn stratified_situations_fill_every_cell_equally() {
        let mut oracle = OracleConfig { samples: 12, seed: 300_001, ..OracleConfig::shipped() };
        oracle.race.traffic.model = crate::traffic::TrafficModel::IdmMobil;
        let config = OutcomeConfig { stratified: true, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
        let seeds = scene_seeds(&config, &planned).expect("draws");
        let mut counts = [0; 6];
        for &seed in &seeds {
            counts[cell(&config, &planned, seed).expect("draws")] += 1;
        }
        assert_eq!(counts, [2; 6], "{seeds:?}");
        let uniform = scene_seeds(&OutcomeConfig { stratified: false, ..config.clone() }, &planned).expect("draws");
        assert_eq!(uniform, (300_001..300_013).collect::<Vec<_>>());
    }

    #[test]
    fn every_command_stops_short_of_a_stopped_car_ahead() {
        // The built-in circuit's straight, a stopped car 30 m ahead in the ego's lane, the ego at 20 m/s.
        use crate::traffic::TrafficDriver;

        let mut oracle = OracleConfig::shipped();
        oracle.race.traffic.model = crate::traffic::TrafficModel::IdmMobil;
        let config = OutcomeConfig { futures: 2, hold_s: 1.0, tail_s: 1.0, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let reference = std::sync::Arc::new(reference_speed(&race.track, &race.car, race.reference));
        let stopped = (130.0, TrafficDriver::new(0.0, 0.0));
        let session = Session::new(race, reference, (100.0, 0.0, 20.0), vec![stopped]).expect("a session");
        let table = table_of(&config, &session, 1).expect("rolls out");
        assert_eq!(table.rows.iter().map(Vec::len).collect::<Vec<_>>(), [2; 6]);
        assert_eq!(table.cars_near, 1);
        for (row, command) in table.rows.iter().zip(&COMMANDS) {
            for o in row {
                // Whatever the command asks, the safety check stops the car short of the stopped one.
                assert!(o.clean() && o.contacts == 0, "{command:?}: {o:?}");
                assert!(o.end_speed < 1.0 && o.progress_m > 10.0 && o.progress_m < 25.0, "{command:?}: {o:?}");
                assert!(o.min_clearance_m.is_some_and(|c| c > 2.0) && o.cpu_ms > 0.0, "{command:?}: {o:?}");
            }
            // A lane-keeper has no hidden character and the ego's perception is exact: the futures agree.
            assert_eq!(row[0].progress_m, row[1].progress_m, "{command:?}");
        }
        let scored = score(&config, &table);
        assert!(scored.trouble.iter().all(|&t| t == 0.0) && !scored.no_clean_command(), "{scored:?}");
    }
}
