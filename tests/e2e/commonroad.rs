//! CommonRoad: our solutions to the shared scenarios, judged by CommonRoad's official solution checker
//! (PyPI `commonroad-drivability-checker`), and the command's refusals.

use std::path::Path;
use std::process::Command;

use clap::Parser;
use lap_cli::cli::Cli;
use lap_sim::commonroad::{CommonRoadConfig, CommonRoadPlanner, Scenario, bench, solution_xml, solve};

use crate::python::{commonroad_python, workspace};
use crate::shared;

/// The checker's verdict on `solution` for `scenario`, as `commonroad_check.py` prints it.
fn check(scenario: &Path, solution: &Path) -> serde_json::Value {
    let script = workspace().join("sim/python/commonroad_check.py");
    let out = Command::new(commonroad_python()).arg(script).arg(scenario).arg(solution).output().expect("runs");
    assert!(out.status.success(), "the checker failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON line")
}

#[test]
fn the_official_checker_accepts_our_solutions() {
    let dir = std::env::temp_dir().join(format!("lap-commonroad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    // LAP (the default) on the two scenarios shipped first and on three where the checker accepts only one
    // mode's solution: FD's in US101-15 (a goal three lanes over; SA's leaves the road boundary on the way),
    // SA's in Muehlhausen and Toledo (FD's leaves the road boundary).
    let names = [
        "ZAM_Over-1_1",
        "DEU_Ibbenbueren-10_2_T-1",
        "more/USA_US101-15_1_T-1",
        "more/DEU_Muehlhausen-4_1_T-1",
        "more/ESP_Toledo-7_5_T-1",
    ];
    for name in names {
        let path = shared(&format!("commonroad/{name}.xml"));
        let scenario = Scenario::parse(&std::fs::read_to_string(&path).expect("shared data")).expect("reads");
        let config = CommonRoadConfig::default();
        assert_eq!(config.planner, CommonRoadPlanner::Lap);
        let outcome = solve(&scenario, &config).expect("plans");
        assert!(outcome.reached_goal && outcome.collisions == 0 && outcome.off_road_steps == 0, "{outcome:?}");
        assert!(outcome.lookaheads >= 2, "{outcome:?}");
        let name = name.trim_start_matches("more/");
        let solution = dir.join(format!("{name}.solution.xml"));
        std::fs::write(&solution, solution_xml(&scenario, &outcome, &config.cost_function)).expect("writes");

        let verdict = check(&path, &solution);
        assert_eq!(verdict["valid"], true, "{name}: {verdict}");
        for (check, passed) in verdict["checks"].as_object().expect("checks") {
            assert_eq!(passed, &serde_json::Value::Bool(true), "{name}: {check}: {passed}");
        }
        assert!(verdict["cost"].as_f64().is_some_and(|c| c > 0.0), "{name}: {verdict}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Solutions the checker accepts when LAP plans every shared scenario (`lap commonroad --all
/// ../shared/commonroad --checker ...`); docs/commonroad.md gives the reason for each of the others.
const VALID_WITH_LAP: usize = 21;

#[test]
fn the_benchmark_over_every_shared_scenario_counts_what_the_checker_accepts() {
    let dir = std::env::temp_dir().join(format!("lap-commonroad-bench-{}", std::process::id()));
    let table =
        bench::run(&shared("commonroad"), &CommonRoadConfig::default(), &dir, Some(commonroad_python()), |_| {})
            .expect("the benchmark runs");
    let md = bench::markdown(&table);
    assert_eq!(table.scenarios, 32, "{md}");
    assert!(table.rows.iter().all(|r| r.refused.is_none()), "no shared file is refused: {md}");
    assert_eq!(table.valid, Some(VALID_WITH_LAP), "{md}");
    // Every drive has a verdict, missed ones too; the one the checker crashes on is named, and the rest
    // still judged: on each of those, our collision and off-road verdicts are the checker's.
    assert!(table.rows.iter().all(|r| r.checker.is_some()), "{md}");
    let frankfurt = table.rows.iter().find(|r| r.scenario.contains("Frankfurt")).expect("listed");
    let error = frankfurt.checker.as_ref().and_then(|v| v.error.clone()).unwrap_or_default();
    assert!(error.contains("the checker crashed on it"), "{md}");
    assert_eq!((table.judged, table.agreed), (31, 31), "{md}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn no_planner_stays_at_rest_on_a_free_road() {
    // ZAM-Ramp-1_1-T-1: at rest, no limit posted, the goal 45-55 m ahead, the nearest car 95 m away.
    let path = shared("commonroad/more/ZAM-Ramp-1_1-T-1.xml");
    let scenario = Scenario::parse(&std::fs::read_to_string(&path).expect("shared data")).expect("reads");
    assert_eq!(scenario.problem.initial.velocity, 0.0);
    for planner in [CommonRoadPlanner::Fd, CommonRoadPlanner::Sa, CommonRoadPlanner::Lap] {
        let outcome = solve(&scenario, &CommonRoadConfig { planner, ..CommonRoadConfig::default() }).expect("plans");
        assert!(outcome.reached_goal, "{planner:?}: {outcome:?}");
        // It pulls away at what the tyres give (the friction circle's 11.3 m/s^2, less above 7.3 m/s where
        // the engine's limit falls) and holds 50 km/h, the limit where none is posted.
        let v = |step: usize| outcome.states[step].velocity;
        assert!(v(5) > 5.0 && v(10) > 10.0, "{planner:?}: {} m/s after 0.5 s, {} after 1 s", v(5), v(10));
        let top = outcome.states.iter().map(|s| s.velocity).fold(0.0, f64::max);
        assert!((top - 50.0 / 3.6).abs() < 0.05, "{planner:?}: {top} m/s");
    }
}

#[test]
fn a_goal_out_of_reach_and_a_malformed_file_are_refused_with_reasons() {
    let dir = std::env::temp_dir().join(format!("lap-commonroad-refused-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let run = |args: &[&str]| lap_cli::cli::run(Cli::try_parse_from(args.iter().copied()).expect("valid arguments"));

    // The goal 52 m ahead at 20 m/s, but its time window closed after 1 s: an error, and no solution file.
    let text = std::fs::read_to_string(shared("commonroad/ZAM_Over-1_1.xml")).expect("shared data");
    let hurried = text.replacen("<intervalEnd>30</intervalEnd>", "<intervalEnd>10</intervalEnd>", 1);
    let scenario = dir.join("hurried.xml");
    std::fs::write(&scenario, &hurried).expect("writes");
    let out = dir.join("sa.xml");
    let args = ["lap", "commonroad", scenario.to_str().expect("utf-8"), "--planner", "sa", "--out"];
    let err = run(&[&args[..], &[out.to_str().expect("utf-8")]].concat()).expect_err("the goal is not reached");
    assert!(format!("{err:#}").contains("the goal was not reached by time step 10"), "{err:#}");
    assert!(!out.exists());
    let config = CommonRoadConfig { planner: CommonRoadPlanner::Sa, ..CommonRoadConfig::default() };
    let outcome = solve(&Scenario::parse(&hurried).expect("reads"), &config).expect("plans");
    assert!(!outcome.reached_goal && outcome.collisions == 0, "{outcome:?}");

    // A scenario whose ego velocity is a word.
    let broken = dir.join("broken.xml");
    std::fs::write(&broken, text.replacen("<exact>20</exact>", "<exact>twenty</exact>", 1)).expect("writes");
    let err = run(&["lap", "commonroad", broken.to_str().expect("utf-8")]).expect_err("malformed");
    let message = format!("{err:#}");
    assert!(message.contains("commonRoad/planningProblem/initialState/velocity/exact"), "{message}");
    assert!(message.contains("\"twenty\""), "{message}");
    std::fs::remove_dir_all(&dir).ok();
}
