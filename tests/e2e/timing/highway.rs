//! highway-env (PyPI) as an outside simulator: `tests/python/highway_peer.py` publishes its world on our keys
//! and drives its ego car with planner-svc's Ackermann commands over Zenoh, in lockstep at 100 Hz.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use planner_svc::config::ServiceConfig;

use super::live::Running;
use crate::python::{python, workspace};

/// The peer's summary of one run.
fn drive(env: &str, seed: u64, seconds: f64) -> serde_json::Value {
    let dir = std::env::temp_dir().join(format!("lap-highway-{env}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let peer = workspace().join("tests/python/highway_peer.py");
    let road = dir.join("road.txt");
    let out =
        Command::new(python()).arg(&peer).args(["--env", env, "--write-track"]).arg(&road).output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let written: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let config = ServiceConfig {
        track: road.to_string_lossy().into(),
        track_width: written["width_m"].as_f64().expect("a width"),
        ..ServiceConfig::default()
    };
    let running = Running::start(config);
    let mut child = Command::new(python())
        .arg(&peer)
        .args(["--connect", &running.endpoint, "--env", env])
        .args(["--seed", &seed.to_string(), "--seconds", &seconds.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("runs");
    // A hung peer fails the test instead of holding up the run.
    let deadline = Instant::now() + Duration::from_secs_f64(60.0 + 4.0 * seconds);
    while child.try_wait().expect("waits").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the highway-env peer ({env}, seed {seed}) did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().expect("output");
    let report = running.stop();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    eprintln!("{env} seed {seed}: {summary}; planner {}", serde_json::json!(report));
    assert!(report.rejected.is_empty(), "{report:?}");
    summary
}

#[test]
fn our_planner_drives_a_minute_of_dense_highway_traffic_without_a_crash() {
    let run = drive("highway-v0", 1, 60.0);
    assert!(run["cars"].as_u64().is_some_and(|n| n >= 20), "{run}");
    assert_eq!((run["steps"].as_u64(), run["collisions"].as_u64()), (Some(6000), Some(0)), "{run}");
    assert_eq!((run["off_road_steps"].as_u64(), run["timeouts"].as_u64()), (Some(0), Some(0)), "{run}");
    assert!(run["overtakes"].as_u64().is_some_and(|n| n >= 1), "{run}");
}

#[test]
fn on_a_two_way_road_our_planner_passes_a_slower_car_without_a_crash() {
    let run = drive("two-way-v0", 1, 20.0);
    assert_eq!((run["collisions"].as_u64(), run["off_road_steps"].as_u64()), (Some(0), Some(0)), "{run}");
    assert!(run["overtakes"].as_u64().is_some_and(|n| n >= 1), "{run}");
}
