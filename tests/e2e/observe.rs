//! The services as an operator sees them, through real outside components: Debian's Prometheus scraping
//! both services' `/metrics` (checked through Prometheus' own query API), and the switcher's admin page
//! opened in Debian's headless Chromium. The pair runs as deployed: planner-svc and switcher-svc on
//! Zenoh through a router, a simulated car publishing its ego state and obstacles at 20 Hz in real time.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use lap_planner::track::Track;
use lap_proto::{ObstacleList, Topic, VehicleId};
use lap_sim::session::Session;
use lap_sim::setup::{self, PlannerKind, RaceConfig};
use lap_sim::traffic::{TrafficConfig, TrafficDriver};
use lap_svc::settings::{ZenohArgs, ZenohMode, private_endpoint};
use planner_svc::config::ServiceConfig;
use serde_json::Value;
use switcher_svc::config::SwitcherConfig;
use zenoh::Wait;

use crate::python::workspace;
use crate::switcher::{SwitcherService, http, runtime};

/// Both services through a router, a car driving among traffic and publishing what it sees.
struct Pair {
    switcher: SwitcherService,
    /// planner-svc's metrics endpoint, `host:port`.
    planner: String,
    runtime: tokio::runtime::Runtime,
    stop: tokio::sync::oneshot::Sender<()>,
    service: tokio::task::JoinHandle<anyhow::Result<planner_svc::service::Report>>,
    driving: Arc<AtomicBool>,
    driver: std::thread::JoinHandle<()>,
    _router: zenoh::Session,
}

impl Pair {
    fn start(name: &str) -> Self {
        let runtime = runtime();
        let endpoint = private_endpoint("router").expect("a private endpoint");
        let router = ZenohArgs { mode: ZenohMode::Router, listen: vec![endpoint.clone()], ..ZenohArgs::default() };
        let router = runtime.block_on(async { zenoh::open(router.to_config().expect("config")).await }).expect("opens");
        let client = ZenohArgs { mode: ZenohMode::Client, connect: vec![endpoint], ..ZenohArgs::default() };
        let dir = std::env::temp_dir().join(format!("lap-observe-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a folder");
        let switcher = SwitcherService::start_on(
            SwitcherConfig { experiences: dir.join("experiences.jsonl"), ..SwitcherConfig::default() },
            client.clone(),
        );
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a loopback port");
        let planner = listener.local_addr().expect("its address").to_string();
        let config = ServiceConfig { zenoh: client.clone(), ..ServiceConfig::default() };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = runtime.spawn(planner_svc::service::run_on(config, Some(listener), async {
            let _ = stopped.await;
        }));
        let driving = Arc::new(AtomicBool::new(true));
        let driver = {
            let (driving, session) = (driving.clone(), zenoh::open(client.to_config().expect("config")).wait());
            let session = session.expect("the car's session opens");
            std::thread::spawn(move || drive(&session, &driving))
        };
        Self { switcher, planner, runtime, stop, service, driving, driver, _router: router }
    }

    /// Stops the car (the services keep running).
    fn park(&self) {
        self.driving.store(false, Ordering::SeqCst);
    }

    fn stop(self) -> planner_svc::service::Report {
        self.driving.store(false, Ordering::SeqCst);
        self.driver.join().expect("the car's thread");
        let _ = self.stop.send(());
        let report = self.runtime.block_on(self.service).expect("joins").expect("planner-svc ran");
        self.switcher.stop();
        report
    }
}

/// The ego on the builtin circuit among twenty cars, driven by the simulator's own CF-PP, its state and
/// obstacles published on `ego`'s keys at 20 Hz in real time until `driving` goes false; one malformed
/// ego state first, which planner-svc refuses and counts.
fn drive(session: &zenoh::Session, driving: &AtomicBool) {
    let track = Arc::new(Track::builtin());
    let mut race = RaceConfig::new(track.clone());
    race.planner = PlannerKind::CfPp;
    race.traffic = TrafficConfig { count: 20, seed: 3, ..TrafficConfig::default() };
    let reference = Arc::new(setup::reference_speed(&track, &race.car, race.reference));
    let traffic = TrafficDriver::spawn(&race.traffic, track.length(), 0.0);
    let mut sim =
        Session::new(&race, reference.clone(), (0.0, 0.0, reference.speed_at(0.0)), traffic).expect("session");
    let vehicle = VehicleId::new("ego").expect("id");
    let put = |topic, bytes: Vec<u8>| session.put(lap_proto::keys::key(&vehicle, topic), bytes).wait().expect("put");
    put(Topic::Ego, b"not an ego state".to_vec());
    while driving.load(Ordering::SeqCst) {
        for _ in 0..5 {
            sim.step();
        }
        let (ego, obstacles) = sim.ego_view();
        let list = ObstacleList { stamp_ns: ego.stamp_ns, obstacles: obstacles.to_vec() };
        put(Topic::Obstacles, lap_proto::encode(&list).expect("encodes"));
        put(Topic::Ego, lap_proto::encode(&ego).expect("encodes"));
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Polls `check` every 250 ms until it gives `Ok`, for up to `within`; panics with `what` and the last
/// `Err` it gave.
fn wait_for<T>(within: Duration, what: &str, mut check: impl FnMut() -> Result<T, String>) -> T {
    let started = Instant::now();
    loop {
        match check() {
            Ok(found) => return found,
            Err(last) if started.elapsed() > within => panic!("{what}: not within {within:?}; last: {last}"),
            Err(_) => std::thread::sleep(Duration::from_millis(250)),
        }
    }
}

/// A folder under target/ for what these tests leave for the record.
fn record_dir() -> PathBuf {
    let dir = workspace().join("target/lap-observe");
    std::fs::create_dir_all(&dir).expect("target/lap-observe");
    dir
}

/// Debian's Prometheus on a loopback port, scraping `targets` (job name, `host:port`) every second; its
/// own data in a fresh folder. Killed on drop.
struct Prometheus {
    child: Child,
    address: String,
}

impl Prometheus {
    fn start(targets: &[(&str, &str)]) -> Self {
        let program = crate::debian::program("prometheus", "/usr/bin/prometheus");
        let dir = std::env::temp_dir().join(format!("lap-prometheus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a folder");
        let mut config = String::from("global:\n  scrape_interval: 1s\n  scrape_timeout: 900ms\nscrape_configs:\n");
        for (job, target) in targets {
            config.push_str(&format!("  - job_name: {job}\n    static_configs:\n      - targets: ['{target}']\n"));
        }
        let file = dir.join("prometheus.yml");
        std::fs::write(&file, config).expect("written");
        let address = {
            let free = std::net::TcpListener::bind("127.0.0.1:0").expect("a loopback port");
            free.local_addr().expect("its address").to_string()
        };
        let log = std::fs::File::create(record_dir().join("prometheus.log")).expect("a log file");
        let child = Command::new(program)
            .arg(format!("--config.file={}", file.display()))
            .arg(format!("--storage.tsdb.path={}", dir.join("data").display()))
            .arg(format!("--web.listen-address={address}"))
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("prometheus starts");
        Self { child, address }
    }

    /// The result vector of an instant query, or what went wrong.
    fn query(&self, query: &str) -> Result<Vec<Value>, String> {
        let (status, body) = http(&self.address, "GET", &format!("/api/v1/query?query={}", encode(query)), &[], "")?;
        let answer: Value = serde_json::from_str(&body).map_err(|e| format!("{status} {e}: {body}"))?;
        if answer["status"] != "success" {
            return Err(format!("{status}: {body}"));
        }
        Ok(answer["data"]["result"].as_array().cloned().unwrap_or_default())
    }

    /// The one value `query` gives, or what went wrong.
    fn value(&self, query: &str) -> Result<f64, String> {
        let result = self.query(query)?;
        let [one] = result.as_slice() else { return Err(format!("{query}: {} series", result.len())) };
        one["value"][1].as_str().and_then(|v| v.parse().ok()).ok_or_else(|| format!("{query}: {one}"))
    }
}

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `text` percent-encoded for a URL's query.
fn encode(text: &str) -> String {
    text.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

#[test]
fn prometheus_scrapes_every_series_of_both_services_and_sees_them_move() {
    let pair = Pair::start("prometheus");
    let prometheus = Prometheus::start(&[("planner", &pair.planner), ("switcher", &pair.switcher.admin)]);
    wait_for(Duration::from_secs(60), "both targets up", || {
        let up = prometheus.query("up == 1")?;
        let jobs: Vec<&str> = up.iter().filter_map(|s| s["metric"]["job"].as_str()).collect();
        if jobs.contains(&"planner") && jobs.contains(&"switcher") { Ok(()) } else { Err(format!("{up:?}")) }
    });
    let series = [
        ("planner", "lap_planner_ticks_total"),
        ("planner", "lap_planner_deadline_misses_total"),
        ("planner", "lap_planner_plans_total"),
        ("planner", "lap_planner_fallbacks_total"),
        ("planner", "lap_planner_decisions_applied_total"),
        ("planner", "lap_planner_decisions_dropped_total"),
        ("planner", "lap_planner_inputs_refused_total"),
        ("planner", "lap_planner_tick_seconds_bucket"),
        ("planner", "lap_planner_tick_seconds_count"),
        ("planner", "lap_planner_control_latency_seconds_bucket"),
        ("planner", "lap_planner_control_latency_seconds_count"),
        ("planner", "lap_planner_basis"),
        ("planner", "lap_planner_mode"),
        ("planner", "lap_planner_speed"),
        ("switcher", "lap_switcher_events_total"),
        ("switcher", "lap_switcher_decision_latency_ms_count"),
        ("switcher", "lap_switcher_experiences"),
    ];
    for (job, name) in series {
        let found = prometheus.query(&format!("{name}{{job=\"{job}\"}}")).expect("Prometheus answers");
        assert!(!found.is_empty(), "Prometheus has no {name} from {job}");
    }
    let dropped = prometheus.query("lap_planner_decisions_dropped_total").expect("answers");
    assert_eq!(dropped.len(), 4, "one series per reason: {dropped:?}");
    let refused = prometheus.value("lap_planner_inputs_refused_total").expect("the malformed ego state, by its reason");
    assert!(refused >= 1.0, "{refused}");

    // Each moves: a later scrape holds more than an earlier one.
    let moving = [
        "lap_planner_ticks_total",
        "lap_planner_plans_total",
        "lap_planner_tick_seconds_count",
        "lap_planner_control_latency_seconds_count",
        "lap_planner_decisions_applied_total",
        "lap_switcher_decision_latency_ms_count",
        "sum(lap_switcher_events_total{event=\"decisions_sent\"})",
    ];
    let before: Vec<f64> = moving.iter().map(|q| prometheus.value(q).unwrap_or(0.0)).collect();
    for (query, before) in moving.iter().zip(before) {
        let after = wait_for(Duration::from_secs(30), query, || match prometheus.value(query)? {
            v if v > before => Ok(v),
            v => Err(format!("{v}, {before} before")),
        });
        eprintln!("prometheus: {query} {before} -> {after}");
    }
    // The switcher's decisions reach the planner: the basis in force is the switcher's.
    wait_for(Duration::from_secs(30), "the switcher's basis in force", || {
        let basis = prometheus.query("lap_planner_basis == 1")?;
        let codes: Vec<&str> = basis.iter().filter_map(|s| s["metric"]["basis"].as_str()).collect();
        if codes.iter().any(|c| c.starts_with("switcher_")) { Ok(()) } else { Err(format!("{codes:?}")) }
    });
    let report = pair.stop();
    assert!(report.decisions_applied > 0, "{report:?}");
}

/// Headless Chromium as root, isolated from the closed network (RECIPES.md), with a fresh profile.
fn chromium(profile: &Path) -> Command {
    let program = crate::debian::program("chromium", "/usr/bin/chromium");
    let mut command = Command::new(program);
    command.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
    ]);
    command.arg(format!("--user-data-dir={}", profile.display()));
    command
}

/// What the DOM dump holds as text between `<tag id="id"...>` and its close, with the entities undone.
fn text_of(dom: &str, id: &str) -> String {
    let Some(at) = dom.find(&format!("id=\"{id}\"")) else { return String::new() };
    let open = at + dom[at..].find('>').unwrap_or(0) + 1;
    let close = open + dom[open..].find("</").unwrap_or(0);
    unescape(&dom[open..close])
}

fn unescape(html: &str) -> String {
    html.replace("&lt;", "<").replace("&gt;", ">").replace("&quot;", "\"").replace("&#39;", "'").replace("&amp;", "&")
}

#[test]
fn the_admin_page_shows_the_decision_timeline_in_a_real_browser() {
    let pair = Pair::start("browser");
    let decisions: Vec<Value> = wait_for(Duration::from_secs(60), "decisions with retrieved experiences", || {
        let (_, body) = pair.switcher.get("/api/decisions?limit=200");
        let decisions: Vec<Value> = serde_json::from_str(&body).map_err(|e| e.to_string())?;
        let retrieved = decisions.iter().filter(|d| d["retrieved"].as_array().is_some_and(|r| !r.is_empty())).count();
        if decisions.len() >= 8 && retrieved > 0 {
            Ok(decisions)
        } else {
            Err(format!("{} decisions", decisions.len()))
        }
    });
    // Parked, so the page and this test read the same decisions.
    pair.park();
    std::thread::sleep(Duration::from_secs(2));
    let (_, body) = pair.switcher.get("/api/decisions?limit=200");
    let decisions: Vec<Value> = serde_json::from_str(&body).unwrap_or(decisions);
    let url = format!("http://{}/", pair.switcher.admin);
    let profile = std::env::temp_dir().join(format!("lap-chromium-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&profile);

    let out =
        chromium(&profile).args(["--virtual-time-budget=5000", "--dump-dom", &url]).output().expect("chromium runs");
    let (dom, log) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "chromium: {log}");
    let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE")).collect();
    assert!(console.is_empty(), "the page's console: {console:#?}");

    // The timeline holds every decision, coloured by its mode and speed, and the table a row for each.
    let ticks = dom.matches("class=\"tick ").count();
    assert_eq!(ticks, decisions.len(), "{dom}");
    for d in &decisions {
        let (mode, speed) = (d["mode"].as_str().unwrap_or_default(), d["speed"].as_str().unwrap_or_default());
        assert!(dom.contains(&format!("class=\"tick {mode}-{speed}")), "no {mode}-{speed} tick for {d}");
    }
    // Two header rows, a row per decision, the selected one's neighbours.
    assert_eq!(dom.matches("<tr").count(), 2 + decisions.len() + neighbours_shown(&decisions[0]), "{dom}");
    // The newest decision is selected: its scene, answer, latency and retrieved experiences.
    let newest = &decisions[0];
    assert_eq!(text_of(&dom, "detail-scene"), newest["scene"].as_str().unwrap_or_default());
    let answer =
        format!("{} / {}", newest["mode"].as_str().unwrap_or_default(), newest["speed"].as_str().unwrap_or_default());
    assert_eq!(text_of(&dom, "detail-answer"), answer);
    let latency = format!("{:.1} ms", newest["latency_ms"].as_f64().unwrap_or(f64::NAN));
    assert!(text_of(&dom, "detail-latency").starts_with(&latency), "{}", text_of(&dom, "detail-latency"));
    for neighbour in newest["retrieved"].as_array().into_iter().flatten() {
        let similarity = format!("<td>{:.3}</td>", neighbour["similarity"].as_f64().unwrap_or(f64::NAN));
        assert!(dom.contains(&similarity), "{similarity} not on the page");
        let situation = neighbour["situation"].as_str().unwrap_or_default();
        assert!(unescape(&dom).contains(situation), "{situation} not on the page");
    }
    assert!(
        text_of(&dom, "summary").starts_with(&format!("{} recent decisions", decisions.len())),
        "{}",
        text_of(&dom, "summary")
    );

    let screenshot = record_dir().join("admin-page.png");
    let _ = std::fs::remove_file(&screenshot);
    let shot = chromium(&profile)
        .args(["--virtual-time-budget=5000", "--window-size=1400,1100"])
        .arg(format!("--screenshot={}", screenshot.display()))
        .arg(&url)
        .output()
        .expect("chromium runs");
    assert!(shot.status.success() && screenshot.exists(), "{}", String::from_utf8_lossy(&shot.stderr));
    eprintln!("admin page: {} decisions, screenshot {}", decisions.len(), screenshot.display());
    pair.stop();
}

/// Rows in the neighbours table for `decision`: one per retrieved experience, or one saying none.
fn neighbours_shown(decision: &Value) -> usize {
    decision["retrieved"].as_array().map_or(0, Vec::len).max(1)
}
