//! `lap eval all`: the paper's experiments in one run, written into one folder: `results.json` (every
//! figure), `report.md` (the tables docs/evaluation.md and the README show) and PNG plots (overtaking success
//! by group size, the LAP race's path coloured by speed with its SA stretches, lap times, the switcher's
//! regret per policy with its interval). Given a folder of CommonRoad scenarios, the benchmark too:
//! LAP, FD and SA on each, judged by the official checker when a Python with it is named.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use crate::commonroad::bench::{self, Bench};
use crate::commonroad::{CommonRoadConfig, CommonRoadPlanner};
use crate::eval::{Judged, Oracles, SwitcherEval, switcher_eval};
use crate::experiments::{Entrant, OvertakeTable, RaceTable, overtake_table, race_table};
use crate::overtake::OvertakeConfig;
use crate::setup::{PlannerKind, RaceConfig};
use crate::switcher::SwitcherSetup;

/// What `lap eval all` runs.
#[derive(Debug, Clone)]
pub struct AllConfig {
    pub race: RaceConfig,
    pub race_entrants: Vec<Entrant>,
    pub overtake: OvertakeConfig,
    pub overtake_entrants: Vec<Entrant>,
    pub opponents: Vec<usize>,
    /// The switchers judged on the test split, beside the baselines.
    pub switchers: Vec<SwitcherSetup>,
    pub oracles: Oracles,
    pub test: Judged,
    pub threads: usize,
    /// The CommonRoad benchmark's scenarios (every `.xml` under the folder), if it is to run.
    pub commonroad: Option<PathBuf>,
    /// A Python with CommonRoad's checker, to judge the benchmark's solutions.
    pub checker: Option<PathBuf>,
    /// The command line, for the report's first line.
    pub command: String,
    /// A second place to write the report (`docs/evaluation.md`), besides `report.md`.
    pub report: Option<PathBuf>,
}

/// `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Results {
    pub race: RaceTable,
    pub overtake: OvertakeTable,
    pub switcher: SwitcherEval,
    /// The CommonRoad benchmark, one table per planner (LAP, FD, SA); empty when it did not run.
    pub commonroad: Vec<Bench>,
    pub wall_s: f64,
}

/// Runs everything and writes the folder `out`.
pub fn all(config: &AllConfig, out: &Path) -> anyhow::Result<Results> {
    let wall = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (race, traces) = race_table(&config.race, &config.race_entrants, config.threads)?;
    let overtake = overtake_table(&config.overtake, &config.overtake_entrants, &config.opponents, config.threads)?;
    let switcher = switcher_eval(&config.switchers, &config.oracles, &config.test)?;
    let mut commonroad = Vec::new();
    if let Some(dir) = &config.commonroad {
        for planner in [CommonRoadPlanner::Lap, CommonRoadPlanner::Fd, CommonRoadPlanner::Sa] {
            let name = serde_json::json!(planner).as_str().unwrap_or_default().to_string();
            let solutions = out.join("commonroad").join(name);
            let cr = CommonRoadConfig { planner, ..CommonRoadConfig::default() };
            commonroad.push(bench::run(dir, &cr, &solutions, config.checker.as_deref(), |_| {})?);
        }
    }
    let results = Results { race, overtake, switcher, commonroad, wall_s: wall.elapsed().as_secs_f64() };

    let write = |name: &str, text: String| {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write("results.json", serde_json::to_string_pretty(&results)?)?;
    let report = markdown(&results, &config.command, out);
    if let Some(path) = &config.report {
        std::fs::write(path, &report).with_context(|| format!("writing {}", path.display()))?;
    }
    write("report.md", report)?;
    // The path of LAP with `rag`, else of the first LAP row, else of the first row.
    let shown = (results.race.rows.iter())
        .position(|r| r.race.switcher == Some(PolicyKind::Rag))
        .or_else(|| results.race.rows.iter().position(|r| r.race.planner == PlannerKind::Lap))
        .unwrap_or(0);
    if let (Some(row), Some(trace)) = (results.race.rows.get(shown), traces.get(shown)) {
        crate::plot::race_plot(&out.join("race.png"), &config.race.track, trace, &row.race)?;
    }
    let laps: Vec<(String, f64)> =
        results.race.rows.iter().filter_map(|r| r.race.lap_time_s.map(|t| (r.name.clone(), t))).collect();
    let title = format!("Best lap, {} with {} cars", results.race.track, results.race.traffic);
    crate::plot::bar_chart(&out.join("lap-times.png"), &title, "lap time (s)", &laps, " s")?;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for row in &results.overtake.rows {
        let point = (row.result.opponents as f64, 100.0 * row.result.success_rate);
        match series.iter_mut().find(|(name, _)| *name == row.name) {
            Some((_, points)) => points.push(point),
            None => series.push((row.name.clone(), vec![point])),
        }
    }
    let title = format!("Overtaking on {}, {} runs each", results.overtake.track, results.overtake.runs);
    crate::plot::line_chart(&out.join("overtake.png"), &title, ("opponents", "success (%)"), &series)?;
    let rows: Vec<(String, f64, (f64, f64))> = (results.switcher.rows.iter())
        .map(|p| (p.policy.clone(), 100.0 * p.regret.mean, (100.0 * p.regret.low, 100.0 * p.regret.high)))
        .collect();
    let title = format!("Switcher regret on {} test scenes (95 % intervals)", results.switcher.test);
    crate::plot::interval_chart(&out.join("switcher.png"), &title, "mean regret (% of the best command)", &rows, " %")?;
    Ok(results)
}

fn or_dash(value: Option<f64>, digits: usize) -> String {
    value.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// The race table in markdown.
pub fn race_markdown(table: &RaceTable) -> String {
    let laps = if table.laps == 1 { "one lap".to_string() } else { format!("best of {} laps", table.laps) };
    let mut md = format!(
        "Race on {}, {} background cars, {laps}:\n\n\
         | planner | lap (s) | vs optimistic | avg (km/h) | max (km/h) | collisions (at fault) | off-track | SA share | CPU per lap (s) |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        table.track, table.traffic
    );
    for row in &table.rows {
        let r = &row.race;
        let sa = (r.plans.plans > 0).then(|| format!("{:.0} %", 100.0 * r.plans.sa as f64 / r.plans.plans as f64));
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.1} | {} ({}) | {} | {} | {} |",
            row.name,
            or_dash(r.lap_time_s, 2),
            or_dash(row.lap_time_vs_optimistic, 3),
            or_dash(r.avg_speed_kmh, 1),
            r.max_speed_kmh,
            r.collisions,
            r.collisions_at_fault,
            r.off_track_events,
            sa.unwrap_or("-".into()),
            or_dash(r.cpu_s_per_lap, 2)
        );
    }
    md
}

/// The overtaking table in markdown: success by planner and group size.
pub fn overtake_markdown(table: &OvertakeTable) -> String {
    let mut sizes: Vec<usize> = table.rows.iter().map(|r| r.result.opponents).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut names: Vec<&str> = Vec::new();
    for row in &table.rows {
        if !names.contains(&row.name.as_str()) {
            names.push(&row.name);
        }
    }
    let header: String = sizes.iter().map(|n| format!(" {n} |")).collect();
    let mut md = format!(
        "Overtaking on {}, success (collisions, at fault) over {} runs per group size:\n\n| planner |{header}\n|---|{}\n",
        table.track,
        table.runs,
        "---|".repeat(sizes.len())
    );
    for name in names {
        let cells: String = sizes
            .iter()
            .map(|&n| {
                table.rows.iter().find(|r| r.name == name && r.result.opponents == n).map_or(" - |".into(), |r| {
                    format!(
                        " {:.0} % ({}, {}) |",
                        100.0 * r.result.success_rate,
                        r.result.collisions,
                        r.result.collisions_at_fault
                    )
                })
            })
            .collect();
        let _ = writeln!(md, "| {name} |{cells}");
    }
    md
}

/// The CommonRoad benchmark: a line per planner, then the first planner's (LAP's) table.
pub fn commonroad_markdown(benches: &[Bench]) -> String {
    let mut md = String::from(
        "| planner | scenarios | goal reached | valid for the checker | our verdicts as the checker's |\n\
         |---|---|---|---|---|\n",
    );
    for b in benches {
        let planner = serde_json::json!(b.planner).as_str().unwrap_or_default().to_string();
        let valid = b.valid.map_or("not checked".into(), |v| v.to_string());
        let agreed = if b.valid.is_some() { format!("{} of {}", b.agreed, b.judged) } else { "-".into() };
        let _ = writeln!(md, "| {planner} | {} | {} | {valid} | {agreed} |", b.scenarios, b.reached);
    }
    if let Some(first) = benches.first() {
        let _ = write!(md, "\n{}", bench::markdown(first));
    }
    md
}

fn markdown(results: &Results, command: &str, out: &Path) -> String {
    let mut md = String::from("# LAP evaluation\n\n");
    let _ = writeln!(
        md,
        "Written by `{command}` in {:.0} s on this machine; every figure below is in `results.json` beside the \
         plots in `{}`. Each experiment's seeds are fixed, so a run repeats it; the CPU columns vary with the \
         machine's load.\n",
        results.wall_s,
        out.display()
    );
    let _ = writeln!(md, "## Race\n");
    let _ = writeln!(
        md,
        "Every planner laps the same circuit among the same background cars (the same seed). `vs optimistic` \
         divides the lap by the optimistic planner's, FD with the cars hidden from it: the paper's obstacle-free \
         bound. `fd` and `sa` hand over to the other mode when a plan fails the exact footprint check; \
         `fd-alone` and `sa-alone` drive one mode by itself. `lap (P)` is LAP with switcher policy P, \
         `lap (fixed C)` LAP whose switcher always answers C. SA share: the plans SA made. CPU per lap: the \
         planner's time over the plans it made and the switcher's over its decisions, per lap driven.\n"
    );
    let _ = writeln!(md, "{}", race_markdown(&results.race));
    let _ = writeln!(md, "## Overtaking a dense group\n");
    let _ = writeln!(
        md,
        "The ego starts behind N cars driving as a group at one shared desired speed; a run succeeds when it is \
         6 m ahead of every one of them within 2.5 km, with no contact and without leaving the track. Run k \
         uses seed + k.\n"
    );
    let _ = writeln!(md, "{}", overtake_markdown(&results.overtake));
    let _ = writeln!(md, "## The switcher, judged by regret\n");
    let _ = writeln!(
        md,
        "Each test scene carries an outcome table: what each of the six commands (fd|sa x acc|keep|dec) led to \
         from it, over sampled futures. A policy's regret is its command's shortfall against the scene's best, \
         as a share of the best (the 95 % interval by bootstrap over the scenes); `unsafe`: its command met an \
         at-fault contact or left the track where a clean command existed; `in tie set`: as good as the best; \
         `decisive`: scenes with a single best command. The best constant command's regret is all any switcher \
         can gain here.\n"
    );
    let _ = writeln!(md, "{}", crate::eval::markdown(&results.switcher));
    if !results.commonroad.is_empty() {
        let _ = writeln!(md, "## CommonRoad\n");
        let _ = writeln!(
            md,
            "LAP, FD and SA drive every scenario under the folder; a solution is valid when CommonRoad's own \
             checker accepts it: the goal reached in its time window, the trajectory feasible for the \
             kinematic single-track model, no collision and the body on the road. The last column counts the \
             drives where our collision and off-road verdicts are the checker's. LAP's drives follow, each \
             with the reason it fell short.\n"
        );
        let _ = writeln!(md, "{}", commonroad_markdown(&results.commonroad));
    }
    let _ = writeln!(
        md,
        "Plots in `{}`: `race.png` (the LAP race coloured by speed, its SA stretches banded), `lap-times.png`, \
         `overtake.png`, `switcher.png`.",
        out.display()
    );
    md
}
