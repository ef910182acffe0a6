//! `lap bench switcher`: the switcher's figures, each from the real component.
//!
//! - Retrieval: exact top-5 over N experiences, by the features' 13 values and by 384-value text
//!   embeddings (unit vectors from a fixed seed: the search's cost depends on the sizes only).
//! - Embedding one scene's text on one thread (with the model's files).
//! - A `rag` decision end to end: switcher-svc over Zenoh on loopback, a scene published to its decision
//!   received, one scene at a time, the scenes taken from a simulated race with traffic.
//! - The `llm` policy's time to first token and total latency against a server, read back from the
//!   service's `/api/decisions` over HTTP.
//! - Load (`lap bench switcher-load`): one switcher with the `rag` policy serving many vehicles, each sending
//!   a periodic scene a second and, after some of them, a reactive one (a new obstacle); decisions a
//!   second, latency from a scene's publication to its decision, scenes left unanswered (superseded by
//!   the same vehicle's next), and the process's memory.

use std::sync::Arc;
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use lap_planner::plan::Decision;
use lap_planner::track::Track;
use lap_proto::keys::{all_vehicles, key};
use lap_proto::{Mode, ModeDecision, SceneSnapshot, SpeedCommand, Topic, VehicleId};
use lap_svc::settings::ZenohArgs;
use lap_switcher::embed::{DIMENSION, Embedder, ModelFiles};
use lap_switcher::index::Flat;
use lap_switcher::policy::PolicyKind;
use lap_switcher::scene::FEATURES;
use serde::Serialize;
use switcher_svc::config::SwitcherConfig;
use switcher_svc::llm::{GatewayConfig, Provider};
use zenoh::Wait;

use lap_sim::rng::Rng;
use lap_sim::session::Session;
use lap_sim::setup::{PlannerKind, RaceConfig, reference_speed};
use lap_sim::traffic::{TrafficConfig, TrafficDriver};

#[derive(Debug, Clone)]
pub struct SwitcherBenchConfig {
    /// Experiences in the retrieval index.
    pub experiences: usize,
    pub queries: usize,
    /// `rag` decisions timed over Zenoh.
    pub decisions: usize,
    pub models: Option<ModelFiles>,
    /// An OpenAI-compatible base URL for the `llm` figures, and how many decisions to time.
    pub llm: Option<String>,
    pub llm_decisions: usize,
}

/// Quantiles of one measurement, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    pub n: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Timing {
    fn of(mut ms: Vec<f64>) -> Self {
        ms.sort_by(f64::total_cmp);
        let at = |q| crate::live::quantile(&ms, q);
        Timing { n: ms.len(), p50_ms: at(0.5), p99_ms: at(0.99), max_ms: at(1.0) }
    }
}

/// What `lap bench switcher --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SwitcherBench {
    pub experiences: usize,
    pub retrieval_features_top5: Timing,
    pub retrieval_text_top5: Timing,
    /// Without `--models`: not measured.
    pub embedding: Option<Timing>,
    pub rag_decision: Timing,
    /// Without `--llm`: not measured.
    pub llm_ttft: Option<Timing>,
    pub llm_total: Option<Timing>,
    /// `llm` decisions that fell back (and why), of `llm_decisions`.
    pub llm_fallbacks: Vec<String>,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Top-5 searches over `n` random unit vectors of `dimension` values.
fn retrieval(n: usize, dimension: usize, queries: usize) -> anyhow::Result<Timing> {
    let mut rng = Rng::new(7);
    let mut vector = || (0..dimension).map(|_| rng.range(-1.0, 1.0) as f32).collect::<Vec<f32>>();
    let mut index = Flat::new(dimension);
    for id in 0..n as u64 {
        index.insert(id, &vector())?;
    }
    let queries: Vec<Vec<f32>> = (0..queries).map(|_| vector()).collect();
    let mut times = Vec::with_capacity(queries.len());
    for q in &queries {
        let started = Instant::now();
        std::hint::black_box(index.search(q, 5)?);
        times.push(ms(started.elapsed()));
    }
    Ok(Timing::of(times))
}

/// Scenes from a race on the built-in circuit with traffic, one every half second of race time.
pub fn race_scenes(count: usize) -> anyhow::Result<Vec<SceneSnapshot>> {
    let track = Arc::new(Track::builtin());
    let mut race = RaceConfig::new(track.clone());
    race.planner = PlannerKind::CfPp;
    race.traffic = TrafficConfig { count: 12, seed: 3, ..TrafficConfig::default() };
    let reference = Arc::new(reference_speed(&track, &race.car, race.reference));
    let planned = reference_speed(&track, &race.car.with_grip_share(race.planning_grip), race.reference);
    let traffic = TrafficDriver::spawn(&race.traffic, track.length(), 0.0);
    let mut session = Session::new(&race, reference.clone(), (0.0, 0.0, reference.speed_at(0.0)), traffic)?;
    let mut scenes = Vec::with_capacity(count);
    while scenes.len() < count {
        for _ in 0..50 {
            session.step();
        }
        let in_force = Decision { mode: Mode::Sa, speed: SpeedCommand::Keep };
        scenes.push(session.scene(scenes.len() as u64 + 1, &planned, in_force));
    }
    Ok(scenes)
}

/// switcher-svc on its own runtime; `decide` publishes a scene and waits for its decision.
struct Running {
    runtime: tokio::runtime::Runtime,
    stop: tokio::sync::oneshot::Sender<()>,
    service: tokio::task::JoinHandle<anyhow::Result<switcher_svc::service::Summary>>,
    session: zenoh::Session,
    decisions: std::sync::mpsc::Receiver<(String, ModeDecision, Instant)>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    admin: String,
    dir: std::path::PathBuf,
}

impl Running {
    fn start(config: SwitcherConfig, name: &str) -> anyhow::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
        let dir = std::env::temp_dir().join(format!("lap-bench-switcher-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        let admin = listener.local_addr()?.to_string();
        let endpoint = lap_svc::settings::private_endpoint(name)?;
        let config = SwitcherConfig {
            zenoh: ZenohArgs { listen: vec![endpoint.clone()], ..ZenohArgs::default() },
            experiences: dir.join("u.jsonl"),
            ..config
        };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = runtime.spawn(switcher_svc::service::run_on(config, listener, None, async {
            let _ = stopped.await;
        }));
        let peer = ZenohArgs { connect: vec![endpoint], ..ZenohArgs::default() }.to_config()?;
        let session = runtime.block_on(async { zenoh::open(peer).await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let (tx, decisions) = std::sync::mpsc::sync_channel(4096);
        let subscriber = runtime.block_on(async {
            session
                .declare_subscriber(all_vehicles(Topic::Decision))
                .callback(move |sample| {
                    let vehicle = lap_proto::keys::parse(sample.key_expr().as_str()).map(|(v, _)| v.to_string());
                    if let (Ok(vehicle), Ok(d)) =
                        (vehicle, lap_proto::decode::<ModeDecision>(&sample.payload().to_bytes()))
                    {
                        let _ = tx.try_send((vehicle, d, Instant::now()));
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
        })?;
        Ok(Self { runtime, stop, service, session, decisions, _subscriber: subscriber, admin, dir })
    }

    /// Publishes a warm-up scene (seq 0) every `attempt` (longer than a decision takes, so none queue up)
    /// until its decision arrives: the peers have found each other.
    fn connect(&self, scene: &SceneSnapshot, attempt: Duration, timeout: Duration) -> anyhow::Result<()> {
        let warm_up = SceneSnapshot { seq: 0, ..scene.clone() };
        let started = Instant::now();
        while self.decide(&warm_up, attempt).is_err() {
            anyhow::ensure!(started.elapsed() < timeout, "the switcher did not answer within {timeout:?}");
        }
        Ok(())
    }

    /// Publishes `scene` once; the time to its decision.
    fn decide(&self, scene: &SceneSnapshot, timeout: Duration) -> anyhow::Result<Duration> {
        let bytes = lap_proto::encode(scene)?;
        let topic = key(&VehicleId::new(scene.vehicle.clone())?, Topic::Scene);
        let sent = Instant::now();
        self.session.put(&topic, bytes).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        loop {
            match self.decisions.recv_timeout((sent + timeout).saturating_duration_since(Instant::now())) {
                Ok((vehicle, d, at)) if vehicle == scene.vehicle && d.scene_seq == scene.seq => return Ok(at - sent),
                Ok(_) => continue,
                Err(RecvTimeoutError::Timeout) => {
                    anyhow::bail!("no decision for scene {} within {timeout:?}", scene.seq)
                }
                Err(RecvTimeoutError::Disconnected) => anyhow::bail!("the decision subscriber closed"),
            }
        }
    }

    /// `/api/decisions` over HTTP.
    fn records(&self) -> anyhow::Result<Vec<serde_json::Value>> {
        Ok(serde_json::from_str(&crate::http::get(&self.admin, "/api/decisions?limit=100000")?)?)
    }

    /// The switcher's event counters, from `/metrics`.
    fn events(&self) -> anyhow::Result<std::collections::BTreeMap<String, u64>> {
        let metrics = crate::http::get(&self.admin, "/metrics")?;
        Ok(metrics
            .lines()
            .filter_map(|l| {
                let rest = l.strip_prefix("lap_switcher_events_total{event=\"")?;
                let (name, value) = rest.split_once("\"} ")?;
                Some((name.to_string(), value.trim().parse().ok()?))
            })
            .collect())
    }

    fn stop(self) -> anyhow::Result<()> {
        let _ = self.stop.send(());
        self.runtime.block_on(async { self.session.close().await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        self.runtime.block_on(self.service)??;
        let _ = std::fs::remove_dir_all(&self.dir);
        Ok(())
    }
}

pub fn bench(config: &SwitcherBenchConfig) -> anyhow::Result<SwitcherBench> {
    let retrieval_features_top5 = retrieval(config.experiences, FEATURES, config.queries)?;
    let retrieval_text_top5 = retrieval(config.experiences, DIMENSION, config.queries)?;
    let scenes = race_scenes(config.decisions.max(config.llm_decisions).max(1))?;
    let embedding = match &config.models {
        Some(files) => {
            let mut embedder = Embedder::load(files)?;
            let texts: Vec<String> = scenes.iter().map(|s| lap_switcher::scene::describe(s).text).collect();
            embedder.embed(&texts[0])?;
            let mut times = Vec::with_capacity(texts.len());
            for text in &texts {
                let started = Instant::now();
                embedder.embed(text)?;
                times.push(ms(started.elapsed()));
            }
            Some(Timing::of(times))
        }
        None => None,
    };

    let rag = Running::start(SwitcherConfig::default(), "rag")?;
    rag.connect(&scenes[0], Duration::from_millis(500), Duration::from_secs(10))?;
    let mut times = Vec::with_capacity(config.decisions);
    for scene in &scenes[..config.decisions] {
        times.push(ms(rag.decide(scene, Duration::from_secs(10))?));
    }
    rag.stop()?;
    let rag_decision = Timing::of(times);

    let (mut llm_ttft, mut llm_total, mut llm_fallbacks) = (None, None, Vec::new());
    if let Some(url) = &config.llm {
        let llm = GatewayConfig {
            providers: vec![Provider { base_url: url.clone(), model: "local".into(), api_key_env: None }],
            timeout_ms: 120_000,
            ..GatewayConfig::default()
        };
        let switcher = SwitcherConfig { policy: PolicyKind::Llm, llm: Some(llm), ..SwitcherConfig::default() };
        let running = Running::start(switcher, "llm")?;
        running.connect(&scenes[0], Duration::from_secs(30), Duration::from_secs(180))?;
        for scene in &scenes[..config.llm_decisions] {
            running.decide(scene, Duration::from_secs(180))?;
        }
        let mut records = running.records()?;
        records.retain(|r| r["scene_seq"] != 0);
        running.stop()?;
        let field = |name: &str| records.iter().filter_map(|r| r[name].as_f64()).collect::<Vec<f64>>();
        llm_ttft = Some(Timing::of(field("ttft_ms")));
        llm_total = Some(Timing::of(field("latency_ms")));
        llm_fallbacks = records.iter().filter_map(|r| r["fallback"].as_str().map(str::to_string)).collect();
    }
    Ok(SwitcherBench {
        experiences: config.experiences,
        retrieval_features_top5,
        retrieval_text_top5,
        embedding,
        rag_decision,
        llm_ttft,
        llm_total,
        llm_fallbacks,
    })
}

#[derive(Debug, Clone)]
pub struct LoadConfig {
    pub vehicles: usize,
    pub seconds: f64,
    /// Share of periodic scenes followed, 100 ms later, by a reactive one.
    pub reactive_share: f64,
}

/// What `lap bench switcher-load --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct LoadBench {
    pub vehicles: usize,
    pub seconds: f64,
    pub scenes_sent: usize,
    pub reactive_scenes: usize,
    pub decisions: usize,
    /// Over the load's duration.
    pub decisions_per_s: f64,
    /// Scene publication to its decision's arrival.
    pub latency: Timing,
    /// Scenes sent that got no decision.
    pub unanswered: usize,
    /// By the switcher's own counters over the load: the scenes it took in, and those a newer one of
    /// the same vehicle replaced before their turn.
    pub scenes_received: u64,
    pub superseded: u64,
    /// Vehicles that got no decision at all (must be 0).
    pub vehicles_without_decision: usize,
    /// The bench process's resident memory (switcher, its index and the publisher), MB: before the
    /// switcher started, at the end, and the peak.
    pub rss_start_mb: f64,
    pub rss_end_mb: f64,
    pub rss_peak_mb: f64,
}

/// A field of `/proc/self/status` in MB (0 where there is no procfs).
pub(crate) fn memory_mb(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = status.lines().find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok());
    kb.unwrap_or(0.0) / 1024.0
}

/// One switcher (`rag`), `vehicles` vehicles at 1 Hz plus reactive scenes, for `seconds`.
pub fn load(config: &LoadConfig) -> anyhow::Result<LoadBench> {
    anyhow::ensure!(config.vehicles >= 1 && config.seconds > 0.0, "at least one vehicle and a positive duration");
    let scenes = race_scenes(64)?;
    let rss_start_mb = memory_mb("VmRSS:");
    let running = Running::start(SwitcherConfig::default(), "load")?;
    running.connect(&scenes[0], Duration::from_millis(500), Duration::from_secs(10))?;
    while running.decisions.try_recv().is_ok() {}
    let before = running.events()?;

    // The schedule: vehicle v's periodic scenes at v / vehicles of each second, a reactive one 100 ms after
    // every k-th of them.
    let every = if config.reactive_share > 0.0 { (1.0 / config.reactive_share).round().max(1.0) as usize } else { 0 };
    let mut schedule: Vec<(Duration, usize, lap_proto::Trigger)> = Vec::new();
    let periods = config.seconds.ceil() as usize;
    for second in 0..periods {
        for v in 0..config.vehicles {
            let at = second as f64 + v as f64 / config.vehicles as f64;
            if at < config.seconds {
                schedule.push((Duration::from_secs_f64(at), v, lap_proto::Trigger::Periodic));
                if every > 0 && (second * config.vehicles + v).is_multiple_of(every) {
                    schedule.push((Duration::from_secs_f64(at + 0.1), v, lap_proto::Trigger::NewObstacle));
                }
            }
        }
    }
    schedule.sort_by_key(|(at, v, _)| (*at, *v));
    let names: Vec<String> = (0..config.vehicles).map(|v| format!("car{v}")).collect();
    let topics: Vec<String> =
        names.iter().map(|n| Ok(key(&VehicleId::new(n.clone())?, Topic::Scene))).collect::<anyhow::Result<_>>()?;
    let mut sent: std::collections::HashMap<(usize, u64), Instant> = std::collections::HashMap::new();
    let mut seq = vec![0u64; config.vehicles];
    let (mut latencies, mut answered, mut reactive) = (Vec::new(), vec![false; config.vehicles], 0);
    let mut rss_peak_mb = memory_mb("VmRSS:");
    let drain = |sent: &std::collections::HashMap<(usize, u64), Instant>,
                 latencies: &mut Vec<f64>,
                 answered: &mut Vec<bool>| {
        while let Ok((vehicle, d, at)) = running.decisions.try_recv() {
            let Some(v) = names.iter().position(|n| *n == vehicle) else { continue };
            if let Some(published) = sent.get(&(v, d.scene_seq)) {
                latencies.push(ms(at - *published));
                answered[v] = true;
            }
        }
    };
    let started = Instant::now();
    for (k, &(at, v, trigger)) in schedule.iter().enumerate() {
        while started.elapsed() < at {
            drain(&sent, &mut latencies, &mut answered);
            std::thread::sleep(Duration::from_micros(500));
        }
        seq[v] += 1;
        reactive += usize::from(trigger == lap_proto::Trigger::NewObstacle);
        let base = &scenes[(k + v) % scenes.len()];
        let scene = SceneSnapshot { seq: seq[v], vehicle: names[v].clone(), trigger, ..base.clone() };
        let bytes = lap_proto::encode(&scene)?;
        sent.insert((v, seq[v]), Instant::now());
        running.session.put(&topics[v], bytes).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        if k % 100 == 0 {
            rss_peak_mb = rss_peak_mb.max(memory_mb("VmRSS:"));
        }
    }
    // The last decisions in flight.
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_secs(2) {
        drain(&sent, &mut latencies, &mut answered);
        std::thread::sleep(Duration::from_millis(5));
    }
    let rss_end_mb = memory_mb("VmRSS:");
    let after = running.events()?;
    let grown = |name: &str| after.get(name).copied().unwrap_or(0) - before.get(name).copied().unwrap_or(0);
    let (scenes_received, superseded) = (grown("scenes"), grown("superseded"));
    running.stop()?;
    let decisions = latencies.len();
    Ok(LoadBench {
        vehicles: config.vehicles,
        seconds: config.seconds,
        scenes_sent: sent.len(),
        reactive_scenes: reactive,
        decisions,
        decisions_per_s: decisions as f64 / config.seconds,
        latency: Timing::of(latencies),
        unanswered: sent.len() - decisions,
        scenes_received,
        superseded,
        vehicles_without_decision: answered.iter().filter(|a| !**a).count(),
        rss_start_mb,
        rss_end_mb,
        rss_peak_mb: rss_peak_mb.max(rss_end_mb).max(memory_mb("VmHWM:")),
    })
}
