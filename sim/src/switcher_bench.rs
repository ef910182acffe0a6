//! `lap bench switcher`: the switcher's figures, each from the real component.
//!
//! - Retrieval: exact top-5 over N experiences, by the features' 13 values and by 384-value text
//!   embeddings (unit vectors from a fixed seed: the search's cost depends on the sizes only).
//! - Embedding one scene's text on one thread (with the model's files).
//! - A `rag` decision end to end: switcher-svc over Zenoh on loopback, a scene published to its decision
//!   received, one scene at a time, the scenes taken from a simulated race with traffic.
//! - The `llm` policy's time to first token and total latency against a server, read back from the
//!   service's `/api/decisions` over HTTP.

use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use lap_planner::track::Track;
use lap_proto::keys::key;
use lap_proto::{ModeDecision, SceneSnapshot, Topic, VehicleId};
use planner_svc::config::ZenohArgs;
use serde::Serialize;
use switcher_svc::config::{AdminConfig, SwitcherConfig};
use switcher_svc::embed::{DIMENSION, Embedder, ModelFiles};
use switcher_svc::index::{Flat, Index};
use switcher_svc::llm::{GatewayConfig, Provider};
use switcher_svc::policy::PolicyKind;
use switcher_svc::scene::FEATURES;
use zenoh::Wait;

use crate::race::{PlannerKind, RaceConfig, reference_speed};
use crate::rng::Rng;
use crate::session::Session;
use crate::traffic::{TrafficConfig, TrafficDriver};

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
    /// Loopback port of the switcher's Zenoh endpoint.
    pub port: u16,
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
        index.upsert(id, &vector())?;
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
        scenes.push(crate::experiences::snapshot(&mut session, &planned, scenes.len() as u64 + 1));
    }
    Ok(scenes)
}

/// switcher-svc on its own runtime; `decide` publishes a scene and waits for its decision.
struct Running {
    runtime: tokio::runtime::Runtime,
    stop: tokio::sync::oneshot::Sender<()>,
    service: tokio::task::JoinHandle<anyhow::Result<switcher_svc::service::Summary>>,
    session: zenoh::Session,
    decisions: std::sync::mpsc::Receiver<(ModeDecision, Instant)>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    admin: String,
    dir: std::path::PathBuf,
}

impl Running {
    fn start(config: SwitcherConfig, port: u16, name: &str) -> anyhow::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
        let dir = std::env::temp_dir().join(format!("lap-bench-switcher-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let admin_port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let admin = format!("127.0.0.1:{admin_port}");
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let config = SwitcherConfig {
            zenoh: ZenohArgs { listen: vec![endpoint.clone()], ..ZenohArgs::default() },
            admin: AdminConfig { listen: admin.clone(), ..AdminConfig::default() },
            experiences: dir.join("u.jsonl"),
            ..config
        };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = runtime.spawn(switcher_svc::service::run(config, None, async {
            let _ = stopped.await;
        }));
        let peer = ZenohArgs { connect: vec![endpoint], ..ZenohArgs::default() }.to_config()?;
        let session = runtime.block_on(async { zenoh::open(peer).await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let (tx, decisions) = std::sync::mpsc::sync_channel(64);
        let subscriber = runtime.block_on(async {
            session
                .declare_subscriber(key(&VehicleId::new("ego")?, Topic::Decision))
                .callback(move |sample| {
                    if let Ok(d) = lap_proto::decode::<ModeDecision>(&sample.payload().to_bytes()) {
                        let _ = tx.try_send((d, Instant::now()));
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
                Ok((d, at)) if d.scene_seq == scene.seq => return Ok(at - sent),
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
        let mut stream = std::net::TcpStream::connect(&self.admin)?;
        write!(
            stream,
            "GET /api/decisions?limit=100000 HTTP/1.1\r\nhost: {}\r\nconnection: close\r\n\r\n",
            self.admin
        )?;
        let mut response = String::new();
        stream.read_to_string(&mut response)?;
        let body = response.split_once("\r\n\r\n").map(|(_, b)| b).unwrap_or_default();
        Ok(serde_json::from_str(body)?)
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
            let texts: Vec<String> = scenes.iter().map(|s| switcher_svc::scene::describe(s).text).collect();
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

    let rag = Running::start(SwitcherConfig::default(), config.port, "rag")?;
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
        let running = Running::start(switcher, config.port + 1, "llm")?;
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
