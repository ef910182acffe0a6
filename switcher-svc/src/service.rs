//! The switcher service: scenes from `lap/*/scene` for any number of vehicles, one decision in flight per
//! vehicle (a scene arriving meanwhile waits, replacing any older waiting one: only the newest is worth
//! answering), decisions on `lap/<vehicle>/decision` with their source and latency, the planners'
//! statuses (`lap/*/status`) to show what each applied, and the admin endpoint beside it.

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use anyhow::Context;
use lap_planner::arbiter::{RuleConfig, RuleSwitcher};
use lap_proto::keys::{self, key};
use lap_proto::validate::Validate;
use lap_proto::{PlannerStatus, SceneSnapshot, Topic, VehicleId};
use serde::Serialize;
use tokio::sync::watch;

use crate::config::SwitcherConfig;
use crate::llm::Gateway;
use crate::qdrant::QdrantIndex;
use crate::state::{Shared, Sums};
use lap_switcher::embed::Embedder;
use lap_switcher::engine::{Engine, Recalled};
use lap_switcher::experience::Store;
use lap_switcher::memory::{Backend, Memory, Opened};
use lap_switcher::model::Model;

/// What a run did, printed at shutdown.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub counters: BTreeMap<String, u64>,
    pub timings: Sums,
    pub experiences: usize,
}

/// One vehicle's queue: the newest scene waiting, and whether one is.
struct VehicleQueue {
    scenes: watch::Sender<Option<(SceneSnapshot, Instant)>>,
    waiting: Arc<AtomicBool>,
    /// When its last scene arrived.
    last_scene: Instant,
}

/// Builds the engine `config` describes: the models, and the experience log, a new one filled from
/// `seed` (JSONL, one experience a line); with what opening the log found.
pub async fn engine(config: &SwitcherConfig, seed: String) -> anyhow::Result<(Engine, Opened)> {
    let embedder = match config.embedding.clone() {
        Some(files) => Some(
            tokio::task::spawn_blocking(move || Embedder::load(&files))
                .await?
                .context("loading the embedding model")?,
        ),
        None => None,
    };
    let (path, retrieval, qdrant) = (config.experiences.clone(), config.retrieval, config.qdrant.clone());
    let (memory, opened) = tokio::task::spawn_blocking(move || {
        let backend = match qdrant {
            Some(qdrant) => Backend::Shared(Box::new(QdrantIndex::connect(&qdrant, retrieval.dimension())?)),
            None => Backend::Flat,
        };
        Memory::open(&path, retrieval, embedder, backend, &seed)
    })
    .await?
    .with_context(|| format!("opening the experiences at {}", config.experiences.display()))?;
    let model = match &config.llm {
        Some(llm) => {
            Some(Arc::new(Gateway::new(llm.clone(), |var| std::env::var(var).ok()).map_err(anyhow::Error::msg)?)
                as Arc<dyn Model>)
        }
        None => None,
    };
    let rules = RuleSwitcher::new(RuleConfig::default())?;
    Ok((
        Engine::new(config.policy, config.top_k, rules, memory, model, config.value, config.fixed)
            .map_err(anyhow::Error::msg)?,
        opened,
    ))
}

/// Runs the service until `shutdown` resolves, its admin endpoint bound to `config.admin.listen` (port 0:
/// one the OS picks, printed); admin writes need `token` (`None`: refused).
pub async fn run(
    config: SwitcherConfig,
    token: Option<String>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<Summary> {
    config.validate()?;
    let admin = std::net::TcpListener::bind(&config.admin.listen)
        .with_context(|| format!("binding the admin endpoint to {}", config.admin.listen))?;
    eprintln!("switcher-svc: admin endpoint on http://{}", admin.local_addr()?);
    run_on(config, admin, token, shutdown).await
}

/// As `run`, the admin endpoint served on `admin`, a listener the caller bound (`config.admin.listen` is
/// not used): whoever binds port 0 knows the address before the service starts.
pub async fn run_on(
    config: SwitcherConfig,
    admin: std::net::TcpListener,
    token: Option<String>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<Summary> {
    config.validate()?;
    admin.set_nonblocking(true).context("the admin endpoint's listener")?;
    let listener = tokio::net::TcpListener::from_std(admin).context("the admin endpoint's listener")?;
    let token = token.filter(|t| !t.is_empty());
    let (engine, opened) = engine(&config, lap_switcher::seed::SEED.to_owned()).await?;
    if opened.replay.torn + opened.replay.skipped > 0 || !opened.seed_refused.is_empty() {
        eprintln!("switcher-svc: experiences: {:?}; seed lines refused: {:?}", opened.replay, opened.seed_refused);
    }
    let shared = Arc::new(Shared::new(engine, config.history, token));
    let session = zenoh::open(config.zenoh.to_config()?).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;

    let queues: Arc<Mutex<HashMap<String, VehicleQueue>>> = Arc::default();
    // Decision numbers start at the start time in microseconds, so a restarted switcher's keep increasing
    // for the planners, which drop a number not above the last they took.
    let start_us = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros());
    let seq = Arc::new(AtomicU64::new(u64::try_from(start_us).unwrap_or(u64::MAX / 2)));
    let runtime = tokio::runtime::Handle::current();
    let (scene_shared, scene_session) = (shared.clone(), session.clone());
    let (max_vehicles, shard) = (config.max_vehicles, config.shard);
    let vehicle_idle = Duration::from_secs_f64(config.vehicle_idle_s);
    let scenes = session
        .declare_subscriber(format!("{}/*/{}", keys::ROOT, Topic::Scene))
        .callback(move |sample| {
            let shared = &scene_shared;
            shared.counters.add("scenes", 1);
            let received = Instant::now();
            let scene = match accept(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
                Ok(scene) => scene,
                Err(code) => return shared.counters.add(&format!("rejected_{code}"), 1),
            };
            if !shard.serves(&scene.vehicle) {
                return shared.counters.add("other_shard", 1);
            }
            let mut queues = queues.lock().unwrap_or_else(PoisonError::into_inner);
            if !queues.contains_key(&scene.vehicle) {
                // A queue dropped ends its worker once the decision in hand is sent.
                let before = queues.len();
                queues.retain(|_, queue| received.duration_since(queue.last_scene) < vehicle_idle);
                shared.counters.add("vehicles_evicted", (before - queues.len()) as u64);
                if queues.len() >= max_vehicles {
                    return shared.counters.add("rejected_too_many_vehicles", 1);
                }
                let (tx, rx) = watch::channel(None);
                let waiting = Arc::new(AtomicBool::new(false));
                let worker = worker(shared.clone(), scene_session.clone(), seq.clone(), rx, waiting.clone());
                runtime.spawn(worker);
                queues.insert(scene.vehicle.clone(), VehicleQueue { scenes: tx, waiting, last_scene: received });
            }
            let Some(queue) = queues.get_mut(&scene.vehicle) else { return };
            queue.last_scene = received;
            if queue.waiting.swap(true, Ordering::AcqRel) {
                shared.counters.add("superseded", 1);
            }
            queue.scenes.send_replace(Some((scene, received)));
        })
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let status_shared = shared.clone();
    let statuses = session
        .declare_subscriber(format!("{}/*/{}", keys::ROOT, Topic::Status))
        .callback(move |sample| {
            if let Ok(status) = lap_proto::decode::<PlannerStatus>(&sample.payload().to_bytes()) {
                status_shared.status(&status);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;

    let app = crate::admin::router(shared.clone(), &config.admin);
    let served = axum::serve(listener, app).with_graceful_shutdown(shutdown).await;
    drop((scenes, statuses));
    session.close().await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    served.context("the admin endpoint")?;
    let experiences = shared.engine.memory().read(Store::len);
    let timings = *shared.latency.lock().unwrap_or_else(PoisonError::into_inner);
    Ok(Summary { counters: shared.counters.snapshot(), timings, experiences })
}

/// A scene from key `key`, decoded and checked; else the counter code of why not.
fn accept(key: &str, bytes: &[u8]) -> Result<SceneSnapshot, String> {
    let (vehicle, _) = keys::parse(key).map_err(|_| "key".to_string())?;
    let scene: SceneSnapshot = lap_proto::decode(bytes).map_err(|e| e.code().to_string())?;
    scene.validate().map_err(|e| format!("invalid_{}", e.reason.code()))?;
    if scene.vehicle != vehicle.as_str() {
        return Err("vehicle_mismatch".into());
    }
    Ok(scene)
}

/// Answers one vehicle's scenes, one at a time, the newest first.
async fn worker(
    shared: Arc<Shared>,
    session: zenoh::Session,
    seq: Arc<AtomicU64>,
    mut scenes: watch::Receiver<Option<(SceneSnapshot, Instant)>>,
    waiting: Arc<AtomicBool>,
) {
    while scenes.changed().await.is_ok() {
        let Some((scene, received)) = scenes.borrow_and_update().clone() else { continue };
        waiting.store(false, Ordering::Release);
        // The retrieval (several ms to embed a query) off the I/O threads.
        let recall = {
            let (shared, scene) = (shared.clone(), scene.clone());
            tokio::task::spawn_blocking(move || shared.engine.recall(&scene)).await
        };
        let recalled = recall.unwrap_or_else(|e| Recalled {
            description: lap_switcher::scene::describe(&scene),
            hits: Err(format!("retrieval: {e}")),
        });
        let mut record = shared.engine.decide_recalled(&scene, recalled, received).await;
        record.seq = seq.fetch_add(1, Ordering::Relaxed) + 1;
        let decision = record.decision(&scene);
        // Before the put: the planner's next status may count this decision, and whoever got it may
        // read the counters at once.
        record.planner_counts = shared.planner_counts(&scene.vehicle);
        let counters = &shared.counters;
        counters.add(&format!("decisions_{}", record.source), 1);
        if let Some(reason) = &record.fallback {
            counters.add(&format!("fallback_{reason}"), 1);
        }
        let sent = match (VehicleId::new(scene.vehicle.clone()), lap_proto::encode(&decision)) {
            (Ok(vehicle), Ok(bytes)) => session.put(key(&vehicle, Topic::Decision), bytes).await.is_ok(),
            _ => false,
        };
        counters.add(if sent { "decisions_sent" } else { "decisions_unsent" }, 1);
        shared.remember(record);
    }
}
