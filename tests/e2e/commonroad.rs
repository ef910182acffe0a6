//! CommonRoad: our solutions to the shared scenarios, judged by CommonRoad's official solution checker
//! (PyPI `commonroad-drivability-checker`), and the command's refusals.

use std::path::Path;
use std::process::Command;

use clap::Parser;
use lap_sim::cli::Cli;
use lap_sim::commonroad::{CommonRoadConfig, CommonRoadPlanner, Scenario, solution_xml, solve};

use crate::python::{commonroad_python, workspace};
use crate::shared;

/// The checker's verdict on `solution` for `scenario`, as `commonroad_check.py` prints it.
fn check(scenario: &Path, solution: &Path) -> serde_json::Value {
    let script = workspace().join("tests/python/commonroad_check.py");
    let out = Command::new(commonroad_python()).arg(script).arg(scenario).arg(solution).output().expect("runs");
    assert!(out.status.success(), "the checker failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON line")
}

#[test]
fn the_official_checker_accepts_our_solutions() {
    let dir = std::env::temp_dir().join(format!("lap-commonroad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    // LAP (the default) on the two scenarios shipped first and on three where the checker accepts only one
    // mode's solution: FD's in ZAM_Over-1_1 (SA's swerve is not feasible for the KS model), SA's in
    // Muehlhausen and Toledo (FD's leaves the road boundary).
    let names = ["ZAM_Over-1_1", "DEU_Ibbenbueren-10_2_T-1", "more/DEU_Muehlhausen-4_1_T-1", "more/ESP_Toledo-7_5_T-1"];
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

#[test]
fn a_goal_out_of_reach_and_a_malformed_file_are_refused_with_reasons() {
    let dir = std::env::temp_dir().join(format!("lap-commonroad-refused-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let run = |args: &[&str]| lap_sim::cli::run(Cli::try_parse_from(args.iter().copied()).expect("valid arguments"));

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
