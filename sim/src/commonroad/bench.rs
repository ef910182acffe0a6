//! Every scenario of a folder as a benchmark: planned, its solution written, and judged by CommonRoad's
//! official checker.
//!
//! A user submitting to the benchmark wants one table: which problems were solved, which the checker
//! accepts, and why each other one is not. The planning runs here one scenario after another (so the
//! planning times are not shared with a sibling); the checker (`sim/python/commonroad_check.py`, built
//! into the binary) runs afterwards in one Python process for all the solutions, and is started again
//! on the rest if it dies on one (the library crashes outright on some road networks).
//!
//! The drives that miss the goal are written and judged too (as `*.missed.xml`: the checker fails their
//! goal, and still says whether they touched an obstacle or left the road), so that our own collision
//! and off-road verdicts can be held against the checker's on every scenario planned.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::Serialize;

use super::{CommonRoadConfig, CommonRoadPlanner, Scenario, solution_xml, solve};

/// The checker script, as shipped in the binary.
const CHECKER: &str = include_str!("../../python/commonroad_check.py");

/// One scenario's line of the table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// The file, relative to the folder.
    pub scenario: String,
    /// Why the scenario could not be planned at all (read or route), if so.
    pub refused: Option<String>,
    pub reached_goal: bool,
    pub goal_time_step: Option<u64>,
    /// Without the goal: why not (see `solve::Outcome::missed`).
    pub missed: Option<String>,
    /// Our own measures of the drive (see `solve::Outcome`).
    pub collisions: usize,
    pub off_road_steps: usize,
    pub planning_time_ms: f64,
    pub switches: usize,
    /// The checker's verdict on the drive (a solution, or the missed drive), when it ran.
    pub checker: Option<Verdict>,
}

impl Row {
    /// Where our verdicts differ from the checker's (collision with an obstacle, leaving the road), if
    /// anywhere; `None` without a verdict from the checker. A check the checker could not make (it
    /// raised something other than its collision error) is left out.
    pub fn disagreement(&self) -> Option<Vec<&'static str>> {
        let verdict = self.checker.as_ref().filter(|v| v.error.is_none())?;
        let mut differ = Vec::new();
        for (check, ours, name) in [
            ("no_obstacle_collision", self.collisions > 0, "collision"),
            ("no_boundary_collision", self.off_road_steps > 0, "off-road"),
        ] {
            if verdict.collided(check).is_some_and(|theirs| theirs != ours) {
                differ.push(name);
            }
        }
        Some(differ)
    }
}

/// What the checker said of one solution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub valid: bool,
    /// The checks that failed, by the checker's names, each with its message.
    pub failed: Vec<(String, String)>,
    /// The cost under the solution's cost function, if the checker could compute it.
    pub cost: Option<f64>,
    /// Why there is no verdict at all (the checker could not read the pair, or it crashed), if so.
    pub error: Option<String>,
}

impl Verdict {
    /// The checker's answer to one of its collision checks: whether the ego collided, `None` where the
    /// check raised anything but its collision error (it could not judge).
    pub fn collided(&self, check: &str) -> Option<bool> {
        match self.failed.iter().find(|(name, _)| name == check) {
            None => Some(false),
            Some((_, message)) => message.starts_with("CollisionException").then_some(true),
        }
    }
}

/// The table and its totals.
#[derive(Debug, Clone, Serialize)]
pub struct Bench {
    pub planner: CommonRoadPlanner,
    pub scenarios: usize,
    pub reached: usize,
    /// Solutions the checker accepts (`None`: the checker did not run).
    pub valid: Option<usize>,
    /// Drives the checker judged, and those where our collision and off-road verdicts are both its own.
    pub judged: usize,
    pub agreed: usize,
    pub rows: Vec<Row>,
}

/// Every `.xml` file under `dir`, its subfolders included, in path order.
pub fn scenario_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut folders = vec![dir.to_path_buf()];
    while let Some(folder) = folders.pop() {
        for entry in std::fs::read_dir(&folder)? {
            let path = entry?.path();
            if path.is_dir() {
                folders.push(path);
            } else if path.extension().is_some_and(|e| e == "xml") {
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Plans every scenario under `dir` with `config`, writes each drive into `solutions` (a solution
/// where the goal is reached, else the missed drive), and has `checker` (a Python with
/// `commonroad-drivability-checker`) judge them, if given; `progress` is called with each scenario as
/// it is planned.
pub fn run(
    dir: &Path,
    config: &CommonRoadConfig,
    solutions: &Path,
    checker: Option<&Path>,
    progress: impl Fn(&Row),
) -> anyhow::Result<Bench> {
    use anyhow::Context as _;
    let files = scenario_files(dir).with_context(|| format!("listing {}", dir.display()))?;
    anyhow::ensure!(!files.is_empty(), "{}: no .xml scenario in it or its subfolders", dir.display());
    std::fs::create_dir_all(solutions).with_context(|| format!("making {}", solutions.display()))?;
    let mut rows = Vec::with_capacity(files.len());
    let mut judged = Vec::new();
    for file in &files {
        let name = file.strip_prefix(dir).unwrap_or(file).display().to_string();
        let mut row = Row {
            scenario: name.trim_end_matches(".xml").to_string(),
            refused: None,
            reached_goal: false,
            goal_time_step: None,
            missed: None,
            collisions: 0,
            off_road_steps: 0,
            planning_time_ms: 0.0,
            switches: 0,
            checker: None,
        };
        let planned = std::fs::read_to_string(file)
            .map_err(|e| e.to_string())
            .and_then(|text| Scenario::parse(&text).map_err(|e| e.to_string()))
            .and_then(|scenario| Ok((solve(&scenario, config).map_err(|e| e.to_string())?, scenario)));
        match planned {
            Err(why) => row.refused = Some(why),
            Ok((outcome, scenario)) => {
                row.reached_goal = outcome.reached_goal;
                row.goal_time_step = outcome.goal_time_step;
                row.missed = outcome.missed.clone();
                row.collisions = outcome.collisions;
                row.off_road_steps = outcome.off_road_steps;
                row.planning_time_ms = outcome.planning_time_ms;
                row.switches = outcome.switches;
                let kind = if outcome.reached_goal { "solution" } else { "missed" };
                let solution = solutions.join(format!("{}.{kind}.xml", row.scenario.replace('/', "__")));
                std::fs::write(&solution, solution_xml(&scenario, &outcome, &config.cost_function))
                    .with_context(|| format!("writing {}", solution.display()))?;
                judged.push((rows.len(), file.clone(), solution));
            }
        }
        progress(&row);
        rows.push(row);
    }
    if let Some(python) = checker {
        let pairs: Vec<(PathBuf, PathBuf)> = judged.iter().map(|(_, s, x)| (s.clone(), x.clone())).collect();
        let verdicts = check_all(python, solutions, &pairs)?;
        for ((row, _, _), verdict) in judged.iter().zip(verdicts) {
            rows[*row].checker = Some(verdict);
        }
    }
    let valid = checker.map(|_| rows.iter().filter(|r| r.checker.as_ref().is_some_and(|v| v.valid)).count());
    let disagreements: Vec<_> = rows.iter().filter_map(Row::disagreement).collect();
    Ok(Bench {
        planner: config.planner,
        scenarios: rows.len(),
        reached: rows.iter().filter(|r| r.reached_goal).count(),
        valid,
        judged: disagreements.len(),
        agreed: disagreements.iter().filter(|d| d.is_empty()).count(),
        rows,
    })
}

/// The checker's verdicts on `pairs` (scenario, solution), in order, from as few Python processes as it
/// takes: one that dies leaves the pair it was on with the error and is started again on the rest.
fn check_all(python: &Path, scratch: &Path, pairs: &[(PathBuf, PathBuf)]) -> anyhow::Result<Vec<Verdict>> {
    use anyhow::Context as _;
    let script = scratch.join("commonroad_check.py");
    std::fs::File::create(&script)
        .and_then(|mut f| f.write_all(CHECKER.as_bytes()))
        .with_context(|| format!("writing {}", script.display()))?;
    let mut verdicts = Vec::with_capacity(pairs.len());
    while verdicts.len() < pairs.len() {
        let rest = &pairs[verdicts.len()..];
        // Its warnings go to a file: a pipe nobody reads while its verdicts are read could fill and stall it.
        let log = scratch.join("commonroad_check.log");
        let stderr = std::fs::File::create(&log).with_context(|| format!("writing {}", log.display()))?;
        let mut child = Command::new(python)
            .arg(&script)
            .args(rest.iter().flat_map(|(s, x)| [s.as_os_str(), x.as_os_str()]))
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .with_context(|| format!("starting the checker with {}", python.display()))?;
        let before = verdicts.len();
        let stdout = child.stdout.take().context("the checker's output")?;
        for line in BufReader::new(stdout).lines() {
            let line = line.context("reading the checker's output")?;
            verdicts.push(verdict(&line));
        }
        let status = child.wait().context("waiting for the checker")?;
        if verdicts.len() < pairs.len() {
            let stderr = std::fs::read_to_string(&log).unwrap_or_default();
            let last = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").trim();
            // Nothing judged and nothing to blame on one pair: the checker cannot run at all.
            anyhow::ensure!(
                verdicts.len() > before || status.code().is_none(),
                "the checker ({}) failed before its first verdict ({status}): {last}",
                python.display()
            );
            verdicts.push(Verdict {
                valid: false,
                failed: Vec::new(),
                cost: None,
                error: Some(format!("the checker crashed on it ({status}) {last}").trim().to_string()),
            });
        }
    }
    Ok(verdicts)
}

/// One line of `commonroad_check.py`'s output as a verdict.
fn verdict(line: &str) -> Verdict {
    let parsed: serde_json::Value = match serde_json::from_str(line) {
        Ok(v) => v,
        Err(e) => {
            return Verdict {
                valid: false,
                failed: Vec::new(),
                cost: None,
                error: Some(format!("unreadable checker line ({e}): {line}")),
            };
        }
    };
    let failed = parsed["checks"]
        .as_object()
        .map(|checks| {
            checks
                .iter()
                .filter(|(_, passed)| **passed != serde_json::Value::Bool(true))
                .map(|(name, why)| (name.clone(), why.as_str().unwrap_or("failed").to_string()))
                .collect()
        })
        .unwrap_or_default();
    Verdict {
        valid: parsed["valid"] == serde_json::Value::Bool(true),
        failed,
        cost: parsed["cost"].as_f64(),
        error: parsed["error"].as_str().map(str::to_string),
    }
}

/// The table as markdown: one line per scenario with the reason for each miss.
pub fn markdown(bench: &Bench) -> String {
    use std::fmt::Write as _;
    let mut md = format!(
        "`{}`: {} scenarios, goal reached in {}, {}\n\n\
         | scenario | goal | checker | SM1 cost | collisions (ours) | off-road steps (ours) | planning (ms) |\n\
         |---|---|---|---|---|---|---|\n",
        serde_json::json!(bench.planner).as_str().unwrap_or_default(),
        bench.scenarios,
        bench.reached,
        bench.valid.map_or("not checked".into(), |v| {
            format!(
                "{v} valid for the checker; our collision and off-road verdicts are the checker's on {} of \
                 the {} drives it judged",
                bench.agreed, bench.judged
            )
        }),
    );
    for r in &bench.rows {
        let goal = match (&r.refused, r.goal_time_step) {
            (Some(why), _) => format!("refused: {why}"),
            (None, Some(step)) => format!("reached at step {step}"),
            (None, None) => format!("not reached: {}", r.missed.as_deref().unwrap_or("-")),
        };
        let checker = r.checker.as_ref().map_or("-".into(), |v| match (&v.error, v.valid) {
            (Some(e), _) => e.clone(),
            (None, true) => "**valid**".into(),
            (None, false) => {
                let failed = v.failed.iter().map(|(name, message)| match v.collided(name) {
                    None if name.starts_with("no_") => format!("{name} (not judged: {message})"),
                    _ => name.clone(),
                });
                format!("invalid: {}", failed.collect::<Vec<_>>().join(", "))
            }
        });
        let cost = r.checker.as_ref().and_then(|v| v.cost).filter(|_| r.reached_goal);
        let cost = cost.map_or("-".into(), |c| format!("{c:.0}"));
        let checker = match r.disagreement() {
            Some(differ) if !differ.is_empty() => format!("{checker} (ours differ: {})", differ.join(", ")),
            _ => checker,
        };
        let _ = writeln!(
            md,
            "| `{}` | {goal} | {checker} | {cost} | {} | {} | {:.0} |",
            r.scenario, r.collisions, r.off_road_steps, r.planning_time_ms
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checker_line_becomes_a_verdict_with_its_failed_checks() {
        let line = r#"{"benchmark_id": "KS2:SM1:X:2020a", "valid": false, "checks": {"goal_reached": true,
            "feasible": "FeasibilityException: not feasible"}, "valid_solution": "x", "cost": 12.5}"#;
        let v = verdict(&line.replace('\n', " "));
        assert_eq!((v.valid, v.cost, v.error.clone()), (false, Some(12.5), None));
        assert_eq!(v.failed, [("feasible".to_string(), "FeasibilityException: not feasible".to_string())]);
        let crashed = verdict(r#"{"error": "KeyError: 3"}"#);
        assert_eq!((crashed.valid, crashed.error.as_deref()), (false, Some("KeyError: 3")));
        assert!(verdict("Segmentation fault").error.expect("an error").contains("unreadable checker line"));
        // A collision check that raised its own error collided; one that raised anything else did not judge.
        let line = r#"{"valid": false, "checks": {"no_obstacle_collision": "CollisionException: ego hit 7",
            "no_boundary_collision": "ValueError: list.remove(x): x not in list", "feasible": true}}"#;
        let v = verdict(&line.replace('\n', " "));
        assert_eq!(v.collided("no_obstacle_collision"), Some(true));
        assert_eq!(v.collided("no_boundary_collision"), None);
        assert_eq!(v.collided("feasible"), Some(false));
    }
}
