//! What runs on the wall clock: deadlines, rates and a fault bench, through the real parts.

use std::time::{Duration, Instant};

use lap_switcher::model::LlmError;
use lap_switcher::{policy, scene};
use switcher_svc::config::{AdminConfig, SwitcherConfig};

use crate::switcher::{closing_scene, gateway, llm_server, runtime};

#[test]
fn a_call_past_its_deadline_and_a_dead_server_are_errors_not_hangs() {
    let rt = runtime();
    let slow = gateway(llm_server(), 1, 120);
    let messages = policy::prompt(&scene::describe(&closing_scene()), &[]);
    let started = Instant::now();
    let err =
        rt.block_on(slow.complete(&messages, "decision", &policy::answer_schema())).expect_err("1 ms is too short");
    assert_eq!(err, LlmError::Timeout(1));
    assert!(started.elapsed() < Duration::from_secs(2), "{:?}", started.elapsed());
    let free = std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port");
    let dead = gateway(&format!("http://{free}/v1"), 5_000, 120);
    let started = Instant::now();
    let err = rt.block_on(dead.complete(&messages, "decision", &policy::answer_schema())).expect_err("nothing listens");
    assert_eq!(err.code(), "llm_transport", "{err}");
    // Two retries with 20 ms and 40 ms of backoff, well inside the deadline.
    assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());
}

/// Beyond its rate, the admin endpoint answers 429 and counts it; it serves again a second later.
#[test]
fn the_admin_endpoint_limits_its_rate() {
    use crate::switcher::SwitcherService;
    let dir = std::env::temp_dir().join(format!("lap-rate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let config = SwitcherConfig {
        experiences: dir.join("u.jsonl"),
        admin: AdminConfig { max_requests_per_s: 20.0, ..AdminConfig::default() },
        ..SwitcherConfig::default()
    };
    let switcher = SwitcherService::start(config);
    std::thread::sleep(Duration::from_millis(1100));
    let statuses: Vec<u16> = (0..100).map(|_| switcher.get("/api/decisions").0).collect();
    let (ok, limited) =
        (statuses.iter().filter(|s| **s == 200).count(), statuses.iter().filter(|s| **s == 429).count());
    assert!(ok + limited == 100 && (20..=30).contains(&ok), "{ok} answered, {limited} refused");
    std::thread::sleep(Duration::from_millis(1100));
    let (status, metrics) = switcher.get("/metrics");
    assert_eq!(status, 200);
    assert!(
        metrics.contains(&format!("lap_switcher_events_total{{event=\"admin_rate_limited\"}} {limited}")),
        "{metrics}"
    );
    switcher.stop();
    std::fs::remove_dir_all(&dir).ok();
}

/// The faults bench in small: the switcher killed, the LLM streaming prose, the router restarted, the
/// obstacle key flooded, 5 s each with 5 s to recover. The vehicle is answered all along and the planner
/// keeps its rate; its status shows the fallback (`stale`, or the switcher's own fallback counted by
/// reason) and, after each fault, `llm` decisions again; the flood is refused and counted.
#[test]
fn the_planner_rides_out_faults_and_recovers() {
    use lap_cli::faults::{self, Fault, FaultsConfig, Plan};
    use lap_planner::track::Track;
    use lap_sim::setup::RaceConfig;
    use lap_sim::traffic::TrafficConfig;

    let mut race = RaceConfig::new(std::sync::Arc::new(Track::builtin()));
    race.traffic = TrafficConfig { count: 6, seed: 2, ..TrafficConfig::default() };
    let config = FaultsConfig {
        race,
        service: planner_svc::config::ServiceConfig::default(),
        phase_s: 5.0,
        plan: Plan::Faults(vec![
            Fault::SwitcherKilled,
            Fault::LlmGarbage,
            Fault::RouterRestart,
            Fault::ObstacleFlood,
            Fault::FutureStamp,
            Fault::ClockReset,
            Fault::ObstacleFeedStopped,
        ]),
        ego_delay_ms: 50.0,
        llm_timeout_ms: 1000,
    };
    let figures = faults::bench(&config).expect("the bench runs");
    assert_eq!(figures.phases.len(), 15, "{figures:?}");
    for p in &figures.phases {
        assert!(p.ticks >= 450 && p.deadline_misses * 20 <= p.ticks, "the rate held: {p:?}");
        assert!(p.answered * 10 >= p.steps * 8, "most steps answered in time: {p:?}");
    }
    let phase = |name: &str| figures.phases.iter().find(|p| p.phase == name).expect("a phase");
    assert!(phase("switcher_killed").basis.contains_key("stale"), "{:?}", phase("switcher_killed"));
    assert!(phase("router_restart").basis.contains_key("stale"), "{:?}", phase("router_restart"));
    let garbage = phase("llm_garbage");
    assert!(
        garbage.basis.contains_key("switcher_fallback")
            && garbage.switcher_events.get("fallback_llm_invalid_answer").is_some_and(|&n| n > 0),
        "{garbage:?}"
    );
    let flood = phase("obstacle_flood");
    let refused: u64 = flood.rejected.values().sum();
    assert!(flood.flooded.is_some_and(|n| n > 1000) && refused > 1000, "{flood:?}");
    let refused = |name: &str, code: &str| phase(name).rejected.get(code).copied().unwrap_or(0);
    assert!(refused("future_stamp", "future") >= 4, "one stray a second: {:?}", phase("future_stamp"));
    // The ego states' and the obstacle lists' clocks, followed at the phase's start and at its end.
    assert_eq!(refused("clock_reset", "peer_clock_reset"), 2, "{:?}", phase("clock_reset"));
    assert_eq!(refused("after_clock_reset", "peer_clock_reset"), 2, "{:?}", phase("after_clock_reset"));
    let stopped = phase("obstacle_feed_stopped");
    assert!(stopped.basis.get("obstacles_stale").is_some_and(|&n| n > 0), "{stopped:?}");
    for name in ["after_switcher_killed", "after_llm_garbage", "after_router_restart"] {
        assert!(phase(name).recovered_after_s.is_some(), "no llm decision again: {:?}", phase(name));
    }
    assert_eq!((figures.collisions, figures.switcher_starts), (0, 2), "{figures:?}");
}
