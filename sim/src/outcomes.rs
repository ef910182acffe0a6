//! Outcome tables, how a choice is scored against them, and whether switching can pay at all.
//!
//! A switcher's choice is judged by what it leads to, not by a label. From a situation (drawn as the
//! oracle draws them, `situations::situation`), each of the six commands is held for `hold_s` (the
//! switcher's period) and the run then goes on under `base` for `tail_s` more, the planner replanning at
//! `plan_hz`. Each of `futures` futures draws the other drivers' hidden characters, their hard brakes and
//! the ego's perception errors again from its own seed, the same seed for every command (common random
//! numbers), so that two commands' outcomes differ by the commands alone. A rollout stops at the ego's
//! first at-fault contact or off-track.
//!
//! A rollout's value is `lap_switcher::outcome::Valuation`'s. The tie set of a scene is every command whose
//! mean value is within `tie_share` of the best or not told apart from it by the paired 95 % interval
//! over the futures, and that met trouble in no more futures than the best. A policy's regret in a scene
//! is its command's shortfall against the best mean, as a share of it. The headroom says how often a
//! constant command is as good as the best one, and what the best constant gives away against the
//! per-scene best (the most any switcher could gain).

use lap_planner::arbiter::{RuleConfig, RuleSwitcher};
use lap_planner::plan::{ConfigError, Decision};
use lap_planner::reference::SpeedEnvelope;
use lap_proto::{Mode, SceneSnapshot, SpeedCommand};
use lap_switcher::outcome::{COMMANDS, Outcome, Outcomes, Valuation, regrets};
use serde::Serialize;

use crate::rng::Rng;
use crate::session::Session;
use crate::setup::reference_speed;
use crate::situations::{OracleConfig, per_seed, situation};

/// A command ties with the best when its mean value is within this share of the best's (or not told
/// apart from it by the futures).
pub const TIE_SHARE: f64 = 0.005;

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
    /// How often the rollouts' planner replans, Hz (its command held in between; the simulation steps at
    /// the race's rate).
    pub plan_hz: f64,
    /// What a rollout is worth.
    pub value: Valuation,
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
            plan_hz: 25.0,
            value: Valuation::default(),
            tie_share: TIE_SHARE,
            stratified: false,
        }
    }
}

/// One scene's table: for each command of [`COMMANDS`], its outcome in each future.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    pub seed: u64,
    /// Other cars within 30 m of the ego when the scene was taken.
    pub cars_near: usize,
    /// The paper's rules' command for the scene, as an index into [`COMMANDS`].
    pub rule: usize,
    pub outcomes: Outcomes,
}

/// `x` to the hundredth (what a table records: cm, cm/s; compute times to 0.1 ms).
fn centi(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

/// Cars nearer than this are measured for the clearance, m.
const CLEARANCE_RANGE_M: f64 = 30.0;

/// Rolls out every command of situation `seed` in every future; the scene is what the planner sends
/// then.
pub fn table(
    config: &OutcomeConfig,
    planned: &SpeedEnvelope,
    seed: u64,
) -> Result<(Table, SceneSnapshot), ConfigError> {
    let (session, scene) = situation(&config.oracle, planned, seed)?;
    Ok((table_of(config, &session, seed)?, scene))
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
            let mut run = future.branch_planning_at(race, decision, config.plan_hz)?;
            let fault0 = run.judge().at_fault();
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
                if let Some(plan) = run.planned() {
                    outcome.cpu_ms += plan.solve_ns as f64 / 1e6;
                    outcome.failed_plans += u32::from(!plan.passed_check());
                }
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
            outcome.progress_m = centi(ego.progress - ego0.progress);
            outcome.end_speed = centi(ego.state.speed);
            outcome.min_clearance_m = outcome.min_clearance_m.map(centi);
            outcome.cpu_ms = (outcome.cpu_ms * 10.0).round() / 10.0;
            row.push(outcome);
        }
    }
    let outcomes = Outcomes {
        hold_s: config.hold_s,
        tail_s: config.tail_s,
        base_mode: config.base.mode,
        base_speed: config.base.speed,
        plan_hz: config.plan_hz,
        rows,
    };
    Ok(Table { seed, cars_near, rule, outcomes })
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
/// equal shares of the cells (the first seeds of each, in seed order; cells found on `threads` threads).
fn scene_seeds(config: &OutcomeConfig, planned: &SpeedEnvelope, threads: usize) -> Result<Vec<u64>, ConfigError> {
    let (n, first) = (config.oracle.samples, config.oracle.seed);
    if !config.stratified {
        return Ok((0..n as u64).map(|k| first + k).collect());
    }
    const CELLS: usize = 6;
    let quota = n.div_ceil(CELLS);
    let (mut counts, mut seeds) = ([0usize; CELLS], Vec::with_capacity(n));
    // Some cells may be rare on a track: give up on them after 50 draws a scene.
    let (end, batch) = (first + 50 * n as u64, 2 * n as u64);
    let mut next = first;
    while seeds.len() < n && next < end {
        let candidates: Vec<u64> = (next..(next + batch).min(end)).collect();
        next += batch;
        let cells = per_seed(&candidates, threads, |seed| cell(config, planned, seed))?;
        for (&seed, c) in candidates.iter().zip(cells) {
            if counts[c] < quota && seeds.len() < n {
                counts[c] += 1;
                seeds.push(seed);
            }
        }
    }
    Ok(seeds)
}

/// The tables of `config.oracle.samples` situations (skipping those of `done`) on `threads` threads, with
/// their scenes, in seed order; `progress` is called with each as it is done.
pub fn tables(
    config: &OutcomeConfig,
    threads: usize,
    done: &[u64],
    progress: impl Fn(&Table, &SceneSnapshot) + Sync,
) -> Result<Vec<(Table, SceneSnapshot)>, ConfigError> {
    let race = &config.oracle.race;
    let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
    let seeds: Vec<u64> = scene_seeds(config, &planned, threads)?.into_iter().filter(|s| !done.contains(s)).collect();
    per_seed(&seeds, threads, |seed| {
        let made = table(config, &planned, seed)?;
        progress(&made.0, &made.1);
        Ok(made)
    })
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
        regrets(&self.mean)[k]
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

/// Scores `table` by `value` with ties within `tie_share` of the best (or not told apart from it).
pub fn score(value: &Valuation, tie_share: f64, table: &Outcomes) -> Scored {
    let values: Vec<Vec<f64>> = table.rows.iter().map(|row| row.iter().map(|o| value.of(o)).collect()).collect();
    let mean = table.means(value);
    let best = (0..mean.len()).fold(0, |b, k| if mean[k] > mean[b] { k } else { b });
    let trouble = table.trouble();
    let tolerance = tie_share * mean[best].abs().max(1.0);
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
    pub scenes: usize,
    /// Mean regret (a share of the best command's value) with its 95 % bootstrap interval.
    pub regret: Interval,
    /// Scenes where it risked trouble though a command without any existed.
    pub unsafe_rate: f64,
    /// Scenes where its command is in the tie set, over all scenes and over the decisive ones (a tie set
    /// of at most two commands).
    pub accuracy: f64,
    pub decisive_accuracy: f64,
    /// Its share of FD commands.
    pub fd_share: f64,
    /// Median time to decide, ms (none for the constants and the oracle, which take none).
    pub decision_ms: Option<f64>,
    /// Decisions the policy could not make itself (it fell back to the next one).
    pub fallbacks: usize,
}

/// A scene's tie set is decisive when it holds at most this many commands.
pub const DECISIVE: usize = 2;

/// The figures of a policy that chose `choices[i]` (an index into [`COMMANDS`]) in scene `scored[i]`.
pub fn figures(policy: &str, scored: &[&Scored], choices: &[usize], decision_ms: Option<f64>) -> PolicyFigures {
    let n = scored.len().max(1) as f64;
    let pairs = || scored.iter().zip(choices);
    let decisive: Vec<(&&Scored, &usize)> = pairs().filter(|(s, _)| s.ties.len() <= DECISIVE).collect();
    PolicyFigures {
        policy: policy.into(),
        scenes: scored.len(),
        regret: bootstrap(&pairs().map(|(s, &k)| s.regret(k)).collect::<Vec<_>>(), 1000, 7),
        unsafe_rate: pairs().filter(|(s, k)| s.unsafe_choice(**k)).count() as f64 / n,
        accuracy: pairs().filter(|(s, k)| s.ties.contains(k)).count() as f64 / n,
        decisive_accuracy: decisive.iter().filter(|(s, k)| s.ties.contains(k)).count() as f64
            / decisive.len().max(1) as f64,
        fd_share: choices.iter().filter(|&&k| COMMANDS[k].mode == Mode::Fd).count() as f64 / n,
        decision_ms,
        fallbacks: 0,
    }
}

/// The oracle, the six constant policies and uniform random (drawn per scene from `seeds`), on `scored`.
pub fn baselines(scored: &[&Scored], seeds: &[u64]) -> Vec<PolicyFigures> {
    let mut rows = vec![figures("oracle", scored, &scored.iter().map(|s| s.best).collect::<Vec<_>>(), None)];
    for (k, command) in COMMANDS.iter().enumerate() {
        rows.push(figures(&label(*command), scored, &vec![k; scored.len()], None));
    }
    let random: Vec<usize> =
        seeds.iter().map(|&seed| (Rng::new(seed ^ 0x5A5D_0000_0000_0001).unit() * 6.0) as usize % 6).collect();
    rows.push(figures("random", scored, &random, None));
    rows
}

/// The constant command of least mean regret among `rows` (as [`baselines`] gives them).
pub fn best_constant(rows: &[PolicyFigures]) -> &PolicyFigures {
    let constants = COMMANDS.map(label);
    rows.iter()
        .filter(|r| constants.contains(&r.policy))
        .min_by(|a, b| a.regret.mean.total_cmp(&b.regret.mean))
        .expect("the six constants")
}

/// Whether switching can pay on a set of tables.
#[derive(Debug, Clone, Serialize)]
pub struct Headroom {
    pub scenes: usize,
    pub stratified: bool,
    pub futures: usize,
    pub hold_s: f64,
    pub tail_s: f64,
    pub plan_hz: f64,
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
    /// The oracle, the six constant policies, uniform random and the paper's rules.
    pub policies: Vec<PolicyFigures>,
    /// Compute time of the planner per scene's table, ms (mean).
    pub cpu_ms_per_scene: f64,
}

/// A command as `fd/keep`.
pub fn label(d: Decision) -> String {
    format!("{}/{}", d.mode, d.speed)
}

/// The share of `scored` whose tie set holds only `mode`'s commands.
pub fn only_best(scored: &[&Scored], mode: Mode) -> f64 {
    let only = scored.iter().filter(|s| s.ties.iter().all(|&k| COMMANDS[k].mode == mode)).count();
    only as f64 / scored.len().max(1) as f64
}

/// The headroom of `tables` under `config`.
pub fn headroom(config: &OutcomeConfig, tables: &[Table]) -> Headroom {
    let scored: Vec<Scored> = tables.iter().map(|t| score(&config.value, config.tie_share, &t.outcomes)).collect();
    let (judged, judged_tables): (Vec<&Scored>, Vec<&Table>) =
        scored.iter().zip(tables).filter(|(s, _)| !s.no_clean_command()).unzip();
    let mut policies = baselines(&judged, &judged_tables.iter().map(|t| t.seed).collect::<Vec<_>>());
    policies.push(figures("rule", &judged, &judged_tables.iter().map(|t| t.rule).collect::<Vec<_>>(), None));
    let best = best_constant(&policies).clone();
    let cpu: f64 = tables.iter().flat_map(|t| t.outcomes.rows.iter().flatten()).map(|o| o.cpu_ms).sum();
    Headroom {
        scenes: tables.len(),
        stratified: config.stratified,
        futures: config.futures,
        hold_s: config.hold_s,
        tail_s: config.tail_s,
        plan_hz: config.plan_hz,
        base: label(config.base),
        no_clean_command: scored.len() - judged.len(),
        decisive: judged.iter().filter(|s| s.ties.len() <= DECISIVE).count(),
        all_tie: judged.iter().filter(|s| s.ties.len() == COMMANDS.len()).count(),
        best_constant: best.policy,
        best_constant_in_ties: best.accuracy,
        only_fd_best: only_best(&judged, Mode::Fd),
        only_sa_best: only_best(&judged, Mode::Sa),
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
    use std::sync::Arc;

    use lap_planner::track::Track;

    use super::*;

    fn shipped() -> OracleConfig {
        OracleConfig::shipped(Arc::new(Track::builtin()))
    }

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
        let table = Outcomes {
            hold_s: 1.0,
            tail_s: 2.0,
            base_mode: Mode::Fd,
            base_speed: SpeedCommand::Keep,
            plan_hz: 25.0,
            rows,
        };
        let s = score(&Valuation { speed_weight_s: 0.0, ..Valuation::default() }, 0.01, &table);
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
        let oracle = OracleConfig { samples: 1, ..shipped() };
        let config = OutcomeConfig { futures: 3, hold_s: 1.0, tail_s: 2.0, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
        // The first of the seeds from 300001 with a car within 30 m.
        let (seed, first) = (300_001..300_050)
            .map(|seed| (seed, table(&config, &planned, seed).expect("rolls out").0))
            .find(|(_, t)| t.cars_near > 0)
            .expect("a situation with a car near");
        let timeless = |t: Table| {
            let rows =
                t.outcomes.rows.iter().map(|r| r.iter().map(|o| Outcome { cpu_ms: 0.0, ..*o }).collect()).collect();
            Table { outcomes: Outcomes { rows, ..t.outcomes }, ..t }
        };
        let again = table(&config, &planned, seed).expect("rolls out").0;
        assert_eq!(timeless(again), timeless(first.clone()), "the same seed, the same table");
        let differ = first.outcomes.rows.iter().any(|row| row.iter().any(|o| o.progress_m != row[0].progress_m));
        assert!(differ, "{first:?}");
    }

    #[test]
    fn stratified_situations_fill_every_cell_equally() {
        let oracle = OracleConfig { samples: 12, seed: 300_001, ..shipped() };
        let config = OutcomeConfig { stratified: true, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
        let seeds = scene_seeds(&config, &planned, 2).expect("draws");
        let mut counts = [0; 6];
        for &seed in &seeds {
            counts[cell(&config, &planned, seed).expect("draws")] += 1;
        }
        assert_eq!(counts, [2; 6], "{seeds:?}");
        assert_eq!(scene_seeds(&config, &planned, 1).expect("draws"), seeds, "one thread or two, the same seeds");
        let uniform = scene_seeds(&OutcomeConfig { stratified: false, ..config.clone() }, &planned, 2).expect("draws");
        assert_eq!(uniform, (300_001..300_013).collect::<Vec<_>>());
    }

    #[test]
    fn every_command_stops_short_of_a_stopped_car_ahead() {
        // The built-in circuit's straight, a stopped car 30 m ahead in the ego's lane, the ego at 20 m/s.
        use crate::traffic::TrafficDriver;

        // Exact perception and no surprises: nothing is left for the futures to draw.
        let mut oracle = shipped();
        oracle.race.perception = crate::perception::PerceptionNoise::at_level(0.0, 0.0);
        oracle.race.traffic.surprises = crate::traffic::Surprises::NONE;
        let config = OutcomeConfig { futures: 2, hold_s: 1.0, tail_s: 1.0, ..OutcomeConfig::new(oracle) };
        let race = &config.oracle.race;
        let reference = std::sync::Arc::new(reference_speed(&race.track, &race.car, race.reference));
        let stopped = (130.0, TrafficDriver::new(0.0, 0.0));
        let session = Session::new(race, reference, (100.0, 0.0, 20.0), vec![stopped]).expect("a session");
        let table = table_of(&config, &session, 1).expect("rolls out");
        assert_eq!(table.outcomes.rows.iter().map(Vec::len).collect::<Vec<_>>(), [2; 6]);
        assert_eq!(table.cars_near, 1);
        for (row, command) in table.outcomes.rows.iter().zip(&COMMANDS) {
            for o in row {
                // Whatever the command asks, the safety check stops the car short of the stopped one.
                assert!(o.clean() && o.contacts == 0, "{command:?}: {o:?}");
                assert!(o.end_speed < 1.0 && o.progress_m > 10.0 && o.progress_m < 25.0, "{command:?}: {o:?}");
                assert!(o.min_clearance_m.is_some_and(|c| c > 2.0) && o.cpu_ms > 0.0, "{command:?}: {o:?}");
            }
            // A lane-keeper has no hidden character and the ego's perception is exact: the futures agree.
            assert_eq!(row[0].progress_m, row[1].progress_m, "{command:?}");
        }
        let scored = score(&config.value, config.tie_share, &table.outcomes);
        assert!(scored.trouble.iter().all(|&t| t == 0.0) && !scored.no_clean_command(), "{scored:?}");
    }
}
