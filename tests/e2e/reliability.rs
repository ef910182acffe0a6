//! Reliability through the real parts. Crash safety of the experience store: switcher-svc, in a process of
//! its own, is killed with SIGKILL in the middle of a stream of writes through its admin API, again and
//! again; after each restart every write it had acknowledged (HTTP 200) must be there, and the store must
//! open. Load: one switcher answering many vehicles over Zenoh.
//!
//! The child process is this test binary, re-run with a filter that selects `switcher_child`, which runs
//! the real service (the same `switcher_svc::service::run` the binary runs) until it is killed.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use planner_svc::config::ZenohArgs;
use switcher_svc::config::{AdminConfig, SwitcherConfig};

use crate::switcher::{TOKEN, http};

/// Where the child keeps its log and serves its admin endpoint (set only in the child).
const CHILD_DIR: &str = "LAP_CRASH_SWITCHER_DIR";
const ADMIN: &str = "127.0.0.1:18490";
const ZENOH_PORT: u16 = 17490;
/// Kills, each at a different moment of the stream.
const RUNS: u64 = 40;

/// Runs switcher-svc until the process is killed; a no-op unless started by the crash test.
#[test]
#[ignore = "the crash test's child process"]
fn switcher_child() {
    let Ok(dir) = std::env::var(CHILD_DIR) else { return };
    let config = SwitcherConfig {
        experiences: std::path::Path::new(&dir).join("u.jsonl"),
        zenoh: ZenohArgs { listen: vec![format!("tcp/127.0.0.1:{ZENOH_PORT}")], ..ZenohArgs::default() },
        admin: AdminConfig { listen: ADMIN.into(), ..AdminConfig::default() },
        ..SwitcherConfig::default()
    };
    let runtime = tokio::runtime::Runtime::new().expect("a runtime");
    let served = runtime.block_on(switcher_svc::service::run(config, Some(TOKEN.into()), std::future::pending()));
    panic!("the switcher stopped: {served:?}");
}

fn start(dir: &std::path::Path) -> Child {
    let child = Command::new(std::env::current_exe().expect("this test binary"))
        .args(["--exact", "reliability::switcher_child", "--ignored", "--nocapture"])
        .env(CHILD_DIR, dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starts");
    let started = Instant::now();
    while http(ADMIN, "GET", "/healthz", &[], "").map(|(s, _)| s) != Ok(200) {
        assert!(started.elapsed() < Duration::from_secs(60), "the restarted switcher did not come up");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

/// The ids in the store, from its JSONL export.
fn stored_ids() -> std::collections::BTreeSet<u64> {
    let (status, export) = http(ADMIN, "GET", "/api/experiences", &[], "").expect("answers");
    assert_eq!(status, 200);
    export
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("JSON")["id"].as_u64().expect("id"))
        .collect()
}

#[test]
fn kill_9_loses_no_acknowledged_experience() {
    let dir = std::env::temp_dir().join(format!("lap-crash-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let template: serde_json::Value =
        serde_json::from_str(switcher_svc::seed::SEED.lines().next().expect("a seed line")).expect("JSON");
    let bearer = format!("Bearer {TOKEN}");
    let (mut acknowledged, mut next) = (Vec::new(), 1_000_000u64);
    for run in 0..RUNS {
        let mut child = start(&dir);
        let stored = stored_ids();
        let lost: Vec<_> = acknowledged.iter().filter(|id| !stored.contains(id)).collect();
        assert!(lost.is_empty(), "run {run}: acknowledged writes lost: {lost:?}");
        // Writes from another thread; the kill comes at a different moment each run.
        let writer = {
            let (bearer, template) = (bearer.clone(), template.clone());
            let first = next;
            std::thread::spawn(move || {
                let mut acked = Vec::new();
                for id in first.. {
                    let mut e = template.clone();
                    e["id"] = id.into();
                    e["situation"] = format!("crash test write {id}").into();
                    match http(ADMIN, "POST", "/api/experiences", &[("authorization", &bearer)], &e.to_string()) {
                        Ok((200, _)) => acked.push(id),
                        _ => return (acked, id + 1),
                    }
                }
                unreachable!()
            })
        };
        std::thread::sleep(Duration::from_millis(30 + (run * 37) % 200));
        child.kill().expect("SIGKILL");
        child.wait().expect("reaped");
        let (acked, after) = writer.join().expect("the writer");
        assert!(!acked.is_empty() || run > 0, "run {run}: no write was acknowledged before the kill");
        acknowledged.extend(acked);
        next = after;
    }
    let mut child = start(&dir);
    let stored = stored_ids();
    let lost = acknowledged.iter().filter(|id| !stored.contains(id)).count();
    child.kill().ok();
    child.wait().ok();
    std::fs::remove_dir_all(&dir).ok();
    println!("kill -9 runs: {RUNS}, acknowledged writes: {}, lost: {lost}", acknowledged.len());
    assert_eq!(lost, 0);
    assert!(acknowledged.len() as u64 >= RUNS, "too few writes to mean anything: {}", acknowledged.len());
}

/// The load bench in small: one switcher, 20 vehicles for 3 s, half the periodic scenes followed by a
/// reactive one; every vehicle is answered and almost every scene (a newer one may replace one in flight).
#[test]
fn one_switcher_answers_many_vehicles() {
    use lap_sim::switcher_bench::{LoadConfig, load};
    let figures = load(&LoadConfig { vehicles: 20, seconds: 3.0, reactive_share: 0.5, port: 17491 }).expect("runs");
    assert_eq!(figures.scenes_sent, 20 * 3 + 30, "{figures:?}");
    assert_eq!(figures.vehicles_without_decision, 0, "{figures:?}");
    assert!(figures.decisions * 10 >= figures.scenes_sent * 9, "{figures:?}");
}
