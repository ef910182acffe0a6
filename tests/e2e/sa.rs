//! The shape-aware planner through the simulator: dense traffic, overtaking, and its solver checked by
//! cvxpy.

use std::io::Write;
use std::process::Command;
use std::sync::Arc;

use lap_planner::sa::{Recorded, Recording, solve_subproblem};
use lap_planner::track::Track;
use lap_sim::overtake::{self, OvertakeConfig};
use lap_sim::session::Session;
use lap_sim::setup::{self, PlannerKind, RaceConfig};
use lap_sim::traffic::TrafficDriver;

use crate::python::{python, workspace};

/// A race config for `planner` on the built-in circuit.
fn config(planner: PlannerKind) -> RaceConfig {
    let mut config = RaceConfig::new(Arc::new(Track::builtin()));
    config.planner = planner;
    config
}

/// Five cars in a tight group across the road at 55 % of v*, 30 m ahead of the ego at 60 %.
fn dense_group(config: &RaceConfig, start: f64) -> Session {
    let reference = Arc::new(setup::reference_speed(&config.track, &config.car, config.reference));
    let group =
        (0..5).map(|k| (start + 30.0 + 9.0 * k as f64, TrafficDriver::new(-2.5 + 1.25 * k as f64, 0.55))).collect();
    let ego = (start, 0.0, 0.6 * reference.speed_at(start));
    Session::new(config, reference, ego, group).expect("valid settings")
}

#[test]
fn in_dense_traffic_no_published_plan_fails_the_exact_check() {
    for planner in [PlannerKind::Sa, PlannerKind::Rda] {
        let config = config(planner);
        let min_distance = config.fd.min_distance;
        let (mut steps, mut in_sa, mut iterations) = (0, 0, 0);
        for start in [200.0, 1800.0, 3300.0] {
            let mut session = dense_group(&config, start);
            for _ in 0..1500 {
                session.step();
                let stats = session.last_stats().copied().expect("LAP reports stats");
                steps += 1;
                in_sa += usize::from(stats.mode == lap_proto::Mode::Sa);
                iterations += stats.iterations;
                assert!(stats.exact_clearance >= min_distance, "{planner:?} at {start}: {stats:?}");
            }
            let ego = &session.world().cars()[0];
            assert_eq!((ego.collisions, ego.off_track_events), (0, 0), "{planner:?} at {start}");
        }
        // SA planned nearly all of it; its fallback to FD is the exception.
        assert!(in_sa as f64 > 0.9 * steps as f64, "{planner:?}: {in_sa} of {steps} in SA");
        assert!(iterations > 0);
    }
}

#[test]
fn sa_overtakes_and_repeats_itself() {
    let mut config = OvertakeConfig::new(Arc::new(Track::builtin()), PlannerKind::Sa, 2);
    config.runs = 4;
    let result = overtake::run(&config).expect("valid settings");
    assert_eq!((result.success_rate, result.collisions), (1.0, 0), "{result:?}");
    let again = overtake::run(&config).expect("valid settings");
    let key = |r: &overtake::OvertakeResult| r.outcomes.iter().map(|o| (o.time_s, o.distance_m)).collect::<Vec<_>>();
    assert_eq!(key(&result), key(&again), "same seeds, same runs");
}

/// Subproblems SA solved in dense traffic, every `every`-th one.
fn recorded_in_dense_traffic(steps: usize, every: usize) -> Vec<Recorded> {
    let mut session = dense_group(&config(PlannerKind::Sa), 1800.0);
    session.sa_planner().expect("SA is LAP's").record(Recording::All);
    let mut kept = Vec::new();
    for _ in 0..steps {
        session.step();
        let recorded = session.sa_planner().expect("SA is LAP's").take_recorded();
        kept.extend(recorded);
    }
    kept.into_iter().step_by(every).collect()
}

/// The dumped subproblems under `tests/fixtures/sa/`.
fn fixtures() -> Vec<Recorded> {
    let dir = workspace().join("tests/fixtures/sa");
    let mut paths: Vec<_> =
        std::fs::read_dir(&dir).expect("fixtures exist").map(|e| e.expect("entry").path()).collect();
    paths.sort();
    paths
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .map(|p| serde_json::from_slice(&std::fs::read(p).expect("readable")).expect("a recorded subproblem"))
        .collect()
}

#[test]
fn dumped_subproblems_replay_to_the_same_optimum() {
    let fixtures = fixtures();
    assert!(fixtures.len() >= 3, "{} fixtures", fixtures.len());
    for recorded in fixtures {
        let objective = solve_subproblem(&recorded.problem).expect("solves");
        let before = recorded.objective.expect("a fixture records its optimum");
        // Within the solver's tolerances (1e-5): the fixtures were recorded with other ones.
        assert!((objective - before).abs() <= 1e-5 * before.abs().max(1.0), "{objective} vs {before}");
    }
}

#[test]
fn sa_subproblems_agree_with_cvxpy() {
    let mut recorded = recorded_in_dense_traffic(600, 15);
    let solved_here = recorded.len();
    assert!(solved_here >= 100, "{solved_here} recorded");
    let failed: Vec<&Recorded> = recorded.iter().filter(|r| r.objective.is_none()).collect();
    assert!(failed.is_empty(), "Clarabel failed on {} of them: {:?}", failed.len(), failed[0].error);
    let growing = recorded.iter().any(|r| r.problem.collisions.iter().any(|c| c.margin_slope > 0.0));
    assert!(growing, "no subproblem closes in on a car, so the margin's growth with speed goes unchecked");
    recorded.extend(fixtures());
    let input: String = recorded.iter().map(|r| serde_json::to_string(r).expect("serialises") + "\n").collect();
    let mut child = Command::new(python())
        .arg(workspace().join("tests/python/sa_check.py"))
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python starts");
    child.stdin.take().expect("stdin").write_all(input.as_bytes()).expect("input written");
    let out = child.wait_with_output().expect("python ends");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("a JSON report");
    assert_eq!(report["problems"].as_u64(), Some(recorded.len() as u64));
    let rows = report["rows"].as_array().expect("rows");
    assert!(rows.iter().all(|r| r["status"] == "optimal" && r["duals_feasible"] == true), "{report}");
    let worst = report["max_relative_difference"].as_f64().expect("a difference");
    eprintln!("cvxpy check: {} subproblems, largest relative difference of the optima {worst:.1e}", rows.len());
    assert!(worst <= 1e-4, "objectives differ by {worst} relative");
}
