//! The planner as the real service over Zenoh, the simulator as its peer.

use std::sync::Arc;
use std::time::Duration;

use lap_cli::live::{self, LiveConfig};
use lap_planner::track::Track;
use lap_sim::setup::{PlannerKind, RaceConfig};
use lap_sim::traffic::TrafficConfig;
use lap_svc::settings::{ZenohArgs, private_endpoint};
use planner_svc::config::ServiceConfig;
use planner_svc::service::Report;

/// planner-svc on its own runtime, listening on a private endpoint, and a peer session connected to it.
pub struct Running {
    pub runtime: tokio::runtime::Runtime,
    pub session: zenoh::Session,
    /// Where the service listens, for more peers.
    pub endpoint: String,
    stop: tokio::sync::oneshot::Sender<()>,
    service: tokio::task::JoinHandle<anyhow::Result<Report>>,
}

impl Running {
    pub fn start(config: ServiceConfig) -> Self {
        let runtime =
            tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
        let endpoint = private_endpoint("planner").expect("a private endpoint");
        let config =
            ServiceConfig { zenoh: ZenohArgs { listen: vec![endpoint.clone()], ..ZenohArgs::default() }, ..config };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = runtime.spawn(planner_svc::service::run(config, async {
            let _ = stopped.await;
        }));
        let peer = ZenohArgs { connect: vec![endpoint.clone()], ..ZenohArgs::default() }.to_config().expect("config");
        let session = runtime.block_on(async { zenoh::open(peer).await }).expect("peer opens");
        Self { runtime, session, endpoint, stop, service }
    }

    /// Stops the service; returns its report.
    pub fn stop(self) -> Report {
        let _ = self.stop.send(());
        self.runtime.block_on(self.service).expect("joins").expect("service ran")
    }
}

#[test]
fn the_service_drives_a_lap_with_traffic_over_zenoh() {
    let mut race = RaceConfig::new(Arc::new(Track::builtin()));
    // The simulator's own planner is unused: every ego command comes over the wire.
    race.planner = PlannerKind::CfPp;
    race.traffic = TrafficConfig { count: 6, seed: 2, ..TrafficConfig::default() };
    // The service at 1 kHz, the simulator at 100 Hz: the lockstep race runs up to ten times faster than real time.
    let service = ServiceConfig { rate_hz: 1000.0, ..ServiceConfig::default() };
    let config = LiveConfig { race, service, reply_timeout: Duration::from_secs(2) };
    let result = live::race(&config).expect("the live race runs");
    assert!(result.race.completed, "{result:?}");
    assert_eq!((result.race.collisions, result.race.off_track_events, result.timeouts), (0, 0, 0), "{result:?}");
    assert!(result.replies as u64 >= result.race.sim_steps, "{result:?}");
    assert!(result.service.planned >= result.race.sim_steps && result.service.rejected.is_empty(), "{result:?}");
    assert!(result.race.lap_time_s.is_some_and(|t| t < 200.0), "{result:?}");
}

/// Garbage, NaN, oversized, reordered and wrong-kind messages on every key the service subscribes to: each is
/// rejected and counted by its reason, and the loop keeps its rate.
#[test]
fn hostile_input_is_counted_and_the_rate_holds() {
    use lap_proto::keys::key;
    use lap_proto::{EgoState, Topic, VehicleId};
    use zenoh::qos::CongestionControl;

    let running = Running::start(ServiceConfig { rate_hz: 100.0, ..ServiceConfig::default() });
    let (runtime, session) = (&running.runtime, &running.session);
    let vehicle = VehicleId::new("ego").expect("id");
    let ego = crate::ego_on_builtin(2_000_000_000, 100.0, 20.0);
    let valid = lap_proto::encode(&ego).expect("encodes");
    let older = lap_proto::encode(&EgoState { stamp_ns: 1_000_000_000, ..ego }).expect("encodes");
    let nan = String::from_utf8(valid.clone()).expect("json").replace("\"speed\":20.0", "\"speed\":NaN").into_bytes();
    let huge = vec![b'{'; 8 << 20];
    // Connected once a valid state gets its command back.
    let (tx, rx) = std::sync::mpsc::channel();
    let _controls = runtime
        .block_on(async {
            session
                .declare_subscriber(key(&vehicle, Topic::Control))
                .callback(move |_| {
                    let _ = tx.send(());
                })
                .await
        })
        .expect("subscribes");
    let connecting = std::time::Instant::now();
    while rx.try_recv().is_err() {
        assert!(connecting.elapsed() < Duration::from_secs(10), "the service never answered");
        runtime.block_on(async { session.put(key(&vehicle, Topic::Ego), valid.clone()).await }).expect("put");
        std::thread::sleep(Duration::from_millis(100));
    }
    runtime.block_on(async {
        for topic in [Topic::Ego, Topic::Obstacles, Topic::Decision] {
            let k = key(&vehicle, topic);
            for payload in [b"\x00\xffgarbage".to_vec(), huge.clone(), nan.clone(), b"{}".to_vec()] {
                for _ in 0..50 {
                    // Blocking, not dropping, under congestion: every message must arrive to be counted.
                    session.put(&k, payload.clone()).congestion_control(CongestionControl::Block).await.expect("put");
                }
            }
        }
        let ego_key = key(&vehicle, Topic::Ego);
        session.put(&ego_key, valid.clone()).await.expect("put");
        for _ in 0..20 {
            session.put(&ego_key, older.clone()).congestion_control(CongestionControl::Block).await.expect("put");
        }
        // Wrong kind: an ego state on the obstacles key.
        session.put(key(&vehicle, Topic::Obstacles), valid.clone()).await.expect("put");
    });
    std::thread::sleep(Duration::from_secs(2));
    let report = running.stop();
    let total: u64 = report.rejected.values().sum();
    assert!(total >= 600, "{report:?}");
    assert!(report.rejected.len() >= 4, "several reasons: {report:?}");
    assert!(report.rejected.get("out_of_order").copied().unwrap_or(0) >= 20, "{report:?}");
    // 100 Hz held: ticks within 10 % of the wall time, under 5 % of them late (8 MB payloads and two cores).
    assert!(report.ticks as f64 > 0.9 * 100.0 * report.run_s, "{report:?}");
    assert!(report.deadline_misses * 20 < report.ticks, "{report:?}");
    assert!(report.planned > 0, "the valid state was planned on: {report:?}");
}

/// Set in the process `the_live_bench_drives_in_real_time_and_applies_a_late_switcher` starts.
const BENCH_CHILD: &str = "LAP_LIVE_BENCH_CHILD";

/// The real-time bench with a switcher that joins 5 s in: the vehicle gets its commands at its rate, and
/// the switcher's rule decisions reach the arbiter over Zenoh. `control_cpu` moves every thread of the
/// process, so the bench runs in a process of its own (this test binary again), where no other test's
/// threads are.
#[test]
fn the_live_bench_drives_in_real_time_and_applies_a_late_switcher() {
    let out = std::process::Command::new(std::env::current_exe().expect("this test binary"))
        .args(["--exact", "timing::live::live_bench_child", "--ignored", "--nocapture"])
        .env(BENCH_CHILD, "1")
        .output()
        .expect("the child runs");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && stdout.contains("1 passed"), "{stdout}\n{stderr}");
}

#[test]
#[ignore = "run by the_live_bench_drives_in_real_time_and_applies_a_late_switcher in a process of its own"]
fn live_bench_child() {
    use lap_cli::live::{BenchConfig, SwitcherCondition};
    if std::env::var(BENCH_CHILD).is_err() {
        return;
    }

    let mut race = RaceConfig::new(Arc::new(Track::builtin()));
    race.traffic = TrafficConfig { count: 6, seed: 2, ..TrafficConfig::default() };
    // The control thread on the last CPU alone, as the bench's command line has it (none on one CPU).
    let cpus = planner_svc::affinity::allowed().expect("procfs");
    let control_cpu = planner_svc::affinity::last_spare().expect("procfs");
    let config = BenchConfig {
        race,
        service: ServiceConfig { control_cpu, ..ServiceConfig::default() },
        seconds: 7.0,
        conditions: vec![SwitcherCondition::AnsweringAfter5s],
    };
    let watcher = std::thread::spawn(move || {
        // The CPUs each thread may use once the control thread has pinned itself, or the last look after
        // 5 s. It starts with the others' CPUs (it is named before it pins itself), so only its own counts.
        let mut threads = Vec::new();
        for _ in 0..500 {
            threads = thread_cpus();
            let settled = |(name, cpus): &(String, Vec<usize>)| {
                name == "lap-control" && control_cpu.is_none_or(|cpu| cpus[..] == [cpu])
            };
            if threads.iter().any(settled) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        threads
    });
    let figures = live::bench(&config).expect("the bench runs");
    let c = &figures.conditions[0];
    assert_eq!((c.collisions, c.off_track_events, c.switcher_starts), (0, 0, 1), "{c:?}");
    assert!(c.steps >= 600 && c.answered * 10 >= c.steps * 8, "most steps answered in time: {c:?}");
    assert!(c.switcher_decisions > 0 && c.service.decisions_applied > 0, "{c:?}");
    assert!(c.service.tick_p50_us > 0.0 && c.latency_p50_us > 0.0, "{c:?}");
    assert_eq!(c.service.control_cpu, control_cpu);
    let threads = watcher.join().expect("the watcher ran");
    for (name, allowed) in &threads {
        match (name.as_str(), control_cpu) {
            ("lap-control", Some(cpu)) => assert_eq!(allowed, &vec![cpu], "{threads:?}"),
            (_, Some(cpu)) => assert!(!allowed.contains(&cpu), "{name} may run on the control CPU: {threads:?}"),
            (_, None) => assert_eq!(allowed, &cpus, "{threads:?}"),
        }
    }
    assert!(threads.iter().any(|(name, _)| name == "lap-control"), "{threads:?}");
    assert_eq!(planner_svc::affinity::allowed().expect("procfs"), cpus, "the service gave the CPUs back");
}

/// Each thread of this process by name, with the CPUs it may use (`Cpus_allowed_list`).
fn thread_cpus() -> Vec<(String, Vec<usize>)> {
    let tasks = std::fs::read_dir("/proc/self/task").expect("procfs");
    tasks
        .flatten()
        .filter_map(|task| {
            let status = std::fs::read_to_string(task.path().join("status")).ok()?;
            let field = |key: &str| status.lines().find_map(|l| l.strip_prefix(key)).map(str::trim);
            let cpus = field("Cpus_allowed_list:")?
                .split(',')
                .flat_map(|range| {
                    let (lo, hi) = range.split_once('-').unwrap_or((range, range));
                    lo.parse::<usize>().unwrap_or(0)..=hi.parse::<usize>().unwrap_or(0)
                })
                .collect();
            Some((field("Name:")?.to_string(), cpus))
        })
        .collect()
}
