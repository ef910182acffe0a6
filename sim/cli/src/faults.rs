//! `lap bench faults`: the live race over Zenoh in real time while its parts fail, one fault at a time, each
//! followed by a phase to recover in. The topology is a deployment's: planner-svc is a peer the vehicle
//! (the simulator) connects to directly, and it reaches switcher-svc (policy `llm`, a client) through a
//! Zenoh router. The language model is a scripted OpenAI-compatible server on loopback that can be told to
//! answer, hang, stream prose, stream out-of-schema values or stop listening. The vehicle's side is the race
//! loop's: it can hold its messages back, send a state stamped an hour ahead, restart its clock at zero, or
//! stop its obstacle feed.
//!
//! `lap bench soak` runs the same race with nothing going wrong, phase after phase, for memory and latency
//! over a long run. The planner, the switcher and the simulator share this process: its resident memory
//! at each phase's end is theirs together.
//!
//! The figures come from what the planner publishes: its status (ticks, deadline misses, and what the
//! decision in force rests on: `switcher_llm`, `switcher_fallback` when the switcher fell back to its
//! retrieved vote, `stale` when no decision is fresh), the control commands the vehicle received in time,
//! and the switcher's own counters read over its admin endpoint (fallbacks by reason among them).

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use lap_proto::keys::key;
use lap_proto::{PlannerStatus, Topic};
use lap_svc::settings::{ZenohArgs, ZenohMode};
use lap_switcher::policy::PolicyKind;
use planner_svc::config::ServiceConfig;
use planner_svc::service::Report;
use serde::Serialize;
use switcher_svc::config::SwitcherConfig;
use switcher_svc::llm::{GatewayConfig, Provider};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use zenoh::Wait;

use crate::live::{Link, Pace, quantile};
use lap_sim::race;
use lap_sim::setup::RaceConfig;

/// How far ahead a `future_stamp` state is stamped, ns.
const HOUR_NS: u64 = 3_600_000_000_000;

/// What goes wrong in a fault phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    /// switcher-svc stops dead (its runtime dropped: no shutdown, no goodbye) and starts again after.
    SwitcherKilled,
    /// The LLM server takes requests and never answers.
    LlmHangs,
    /// The LLM server streams prose instead of the answer's JSON.
    LlmGarbage,
    /// The LLM server streams JSON with values outside the schema.
    LlmInvalidValues,
    /// The LLM server stops listening: connections are refused.
    LlmGone,
    /// The Zenoh router closes, and opens again on the same endpoint after; its clients reconnect.
    RouterRestart,
    /// The vehicle's state reaches the planner late (`--ego-delay-ms`).
    EgoDelayed,
    /// A second session floods the planner's obstacle key as fast as Zenoh takes it with lists it must
    /// refuse: garbage, non-finite values, stamps older than the last list taken.
    ObstacleFlood,
    /// Once a second, an extra ego state stamped an hour ahead (a replayed or wrong-clock message) goes
    /// out just before the real one.
    FutureStamp,
    /// The vehicle's clock restarts at zero for the phase (a restarted sender), and steps forward to the
    /// simulator's again after it.
    ClockReset,
    /// Perception stops: no obstacle list for the phase, the ego states go on.
    ObstacleFeedStopped,
}

impl Fault {
    pub const ALL: [Self; 11] = [
        Self::SwitcherKilled,
        Self::LlmHangs,
        Self::LlmGarbage,
        Self::LlmInvalidValues,
        Self::LlmGone,
        Self::RouterRestart,
        Self::EgoDelayed,
        Self::ObstacleFlood,
        Self::FutureStamp,
        Self::ClockReset,
        Self::ObstacleFeedStopped,
    ];

    fn name(self) -> &'static str {
        match self {
            Self::SwitcherKilled => "switcher_killed",
            Self::LlmHangs => "llm_hangs",
            Self::LlmGarbage => "llm_garbage",
            Self::LlmInvalidValues => "llm_invalid_values",
            Self::LlmGone => "llm_gone",
            Self::RouterRestart => "router_restart",
            Self::EgoDelayed => "ego_delayed",
            Self::ObstacleFlood => "obstacle_flood",
            Self::FutureStamp => "future_stamp",
            Self::ClockReset => "clock_reset",
            Self::ObstacleFeedStopped => "obstacle_feed_stopped",
        }
    }
}

/// What the run does, phase by phase.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Plan {
    /// A warm-up, then each fault for a phase and a phase to recover from it.
    Faults(Vec<Fault>),
    /// This many phases with nothing going wrong (a soak).
    Quiet(usize),
}

#[derive(Debug, Clone)]
pub struct FaultsConfig {
    pub race: RaceConfig,
    pub service: ServiceConfig,
    /// Real time of each phase, s.
    pub phase_s: f64,
    pub plan: Plan,
    pub ego_delay_ms: f64,
    /// The switcher's LLM call deadline, ms: how long a hanging server holds a decision back.
    pub llm_timeout_ms: u64,
}

/// One phase's figures.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseFigures {
    /// `warm_up`, a fault's name, or `after_` and the fault's name.
    pub phase: String,
    pub start_s: f64,
    /// Vehicle steps, and those that got their command within the step.
    pub steps: u64,
    pub answered: u64,
    /// Ego state published to its command received, us.
    pub latency_p50_us: f64,
    pub latency_p99_us: f64,
    pub latency_max_us: f64,
    /// From the planner's status: its ticks and deadline misses in the phase.
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Status messages by what the decision in force rested on.
    pub basis: BTreeMap<String, u64>,
    /// Input messages the planner refused in the phase, by reason (from its status).
    pub rejected: BTreeMap<String, u64>,
    /// Messages the flood sent, in an `obstacle_flood` phase.
    pub flooded: Option<u64>,
    /// The process's resident memory at the phase's end, MB.
    pub rss_mb: f64,
    /// The switcher's counters that grew in the phase (fallbacks by reason among them).
    pub switcher_events: BTreeMap<String, u64>,
    /// In a fault phase: seconds from its start to the first status not resting on an `llm` decision.
    pub fell_back_after_s: Option<f64>,
    /// In a recovery phase: seconds from its start (the fault's end) to the first status resting on an
    /// `llm` decision again.
    pub recovered_after_s: Option<f64>,
}

/// What `lap bench faults --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FaultsBench {
    pub rate_hz: f64,
    pub traffic: usize,
    pub phase_s: f64,
    pub ego_delay_ms: f64,
    pub phases: Vec<PhaseFigures>,
    /// The ego's contacts over the run, and those that were its fault.
    pub collisions: u64,
    pub collisions_at_fault: u64,
    pub off_track_events: u64,
    pub switcher_starts: u64,
    pub service: Report,
}

/// What the scripted LLM server does with a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Script {
    Answer,
    Hang,
    Prose,
    OutOfSchema,
}

/// An OpenAI-compatible `/chat/completions` server on loopback that follows its script; one request per
/// connection. `away` closes its listener, `back` opens it again on the same port.
struct ScriptedLlm {
    port: u16,
    script: Arc<Mutex<Script>>,
    accepting: Option<tokio::task::JoinHandle<()>>,
}

impl ScriptedLlm {
    fn start(runtime: &tokio::runtime::Runtime) -> anyhow::Result<Self> {
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let port = listener.local_addr()?.port();
        let mut llm = Self { port, script: Arc::new(Mutex::new(Script::Answer)), accepting: None };
        llm.accepting = Some(runtime.spawn(Self::accept(listener, llm.script.clone())));
        Ok(llm)
    }

    fn set(&self, script: Script) {
        *self.script.lock().unwrap_or_else(PoisonError::into_inner) = script;
    }

    fn away(&mut self) {
        if let Some(task) = self.accepting.take() {
            task.abort();
        }
    }

    fn back(&mut self, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
        if self.accepting.is_none() {
            let listener = runtime.block_on(tokio::net::TcpListener::bind(("127.0.0.1", self.port)))?;
            self.accepting = Some(runtime.spawn(Self::accept(listener, self.script.clone())));
        }
        Ok(())
    }

    async fn accept(listener: tokio::net::TcpListener, script: Arc<Mutex<Script>>) {
        while let Ok((stream, _)) = listener.accept().await {
            let script = *script.lock().unwrap_or_else(PoisonError::into_inner);
            tokio::spawn(Self::respond(stream, script));
        }
    }

    async fn respond(mut stream: tokio::net::TcpStream, script: Script) {
        // The request: its head, then as much body as its content length says.
        let mut request = Vec::new();
        let mut chunk = [0u8; 8192];
        loop {
            match stream.read(&mut chunk).await {
                Ok(0) | Err(_) => return,
                Ok(n) => request.extend_from_slice(&chunk[..n]),
            }
            let Some(head_end) = request.windows(4).position(|w| w == b"\r\n\r\n") else { continue };
            let head = String::from_utf8_lossy(&request[..head_end]).to_ascii_lowercase();
            let length = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .and_then(|v| v.trim().parse::<usize>().ok())
                .unwrap_or(0);
            if request.len() >= head_end + 4 + length {
                break;
            }
        }
        let content = match script {
            Script::Hang => return std::future::pending().await,
            Script::Answer => r#"{"reasoning": "scripted: keep the plan", "mode": "fd", "speed": "keep"}"#,
            Script::Prose => "I think the car should probably overtake on the left, carefully.",
            Script::OutOfSchema => r#"{"reasoning": "scripted", "mode": "warp", "speed": "max"}"#,
        };
        let event = serde_json::json!({"choices": [{"delta": {"content": content}, "finish_reason": "stop"}]});
        let body = format!("data: {event}\n\ndata: [DONE]\n\n");
        let response = format!(
            "HTTP/1.1 200 OK\r\ncontent-type: text/event-stream\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        );
        let _ = stream.write_all(response.as_bytes()).await;
        let _ = stream.shutdown().await;
    }
}

/// switcher-svc on a runtime of its own, so that dropping the runtime kills it.
struct SwitcherService {
    config: SwitcherConfig,
    running: Option<(tokio::runtime::Runtime, tokio::sync::oneshot::Sender<()>)>,
    admin: String,
    starts: u64,
}

impl SwitcherService {
    fn start(&mut self) -> anyhow::Result<()> {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
        // A fresh admin port each start, from the OS: a killed instance's listener may linger a moment.
        let admin = std::net::TcpListener::bind("127.0.0.1:0")?;
        self.admin = admin.local_addr()?.to_string();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        runtime.spawn(switcher_svc::service::run_on(self.config.clone(), admin, None, async {
            let _ = stopped.await;
        }));
        self.running = Some((runtime, stop));
        self.starts += 1;
        Ok(())
    }

    fn kill(&mut self) {
        if let Some((runtime, _)) = self.running.take() {
            runtime.shutdown_background();
        }
    }

    /// Its counters, from `/metrics` (empty while it is down or not yet up).
    fn counters(&self) -> BTreeMap<String, u64> {
        if self.running.is_none() {
            return BTreeMap::new();
        }
        let metrics = crate::http::get(&self.admin, "/metrics").unwrap_or_default();
        metrics
            .lines()
            .filter_map(|l| {
                let rest = l.strip_prefix("lap_switcher_events_total{event=\"")?;
                let (event, value) = rest.split_once("\"} ")?;
                Some((event.to_string(), value.trim().parse().ok()?))
            })
            .collect()
    }

    fn stop(mut self) {
        if let Some((runtime, stop)) = self.running.take() {
            let _ = stop.send(());
            runtime.shutdown_timeout(Duration::from_secs(5));
        }
    }
}

/// A Zenoh router on a private endpoint that can be closed and opened again on it.
struct Router {
    endpoint: String,
    session: Option<zenoh::Session>,
}

impl Router {
    fn open(&mut self) -> anyhow::Result<()> {
        let args = ZenohArgs { mode: ZenohMode::Router, listen: vec![self.endpoint.clone()], ..ZenohArgs::default() };
        self.session = Some(zenoh::open(args.to_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?);
        Ok(())
    }

    fn close(&mut self) -> anyhow::Result<()> {
        if let Some(session) = self.session.take() {
            session.close().wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        }
        Ok(())
    }
}

/// What the faults act on.
struct Parts {
    switcher: SwitcherService,
    llm: ScriptedLlm,
    router: Router,
    flood: Flood,
}

impl Parts {
    fn inflict(&mut self, fault: Fault) -> anyhow::Result<()> {
        match fault {
            Fault::SwitcherKilled => self.switcher.kill(),
            Fault::LlmHangs => self.llm.set(Script::Hang),
            Fault::LlmGarbage => self.llm.set(Script::Prose),
            Fault::LlmInvalidValues => self.llm.set(Script::OutOfSchema),
            Fault::LlmGone => self.llm.away(),
            Fault::RouterRestart => self.router.close()?,
            // The race loop does what goes wrong on the vehicle's side.
            Fault::EgoDelayed | Fault::FutureStamp | Fault::ClockReset | Fault::ObstacleFeedStopped => {}
            Fault::ObstacleFlood => self.flood.start()?,
        }
        Ok(())
    }

    fn lift(&mut self, fault: Fault, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
        match fault {
            Fault::SwitcherKilled => self.switcher.start()?,
            Fault::LlmHangs | Fault::LlmGarbage | Fault::LlmInvalidValues => self.llm.set(Script::Answer),
            Fault::LlmGone => self.llm.back(runtime)?,
            Fault::RouterRestart => self.router.open()?,
            Fault::EgoDelayed | Fault::FutureStamp | Fault::ClockReset | Fault::ObstacleFeedStopped => {}
            Fault::ObstacleFlood => self.flood.stop(),
        }
        Ok(())
    }
}

/// Floods a key from a Zenoh session of its own, on a thread, until stopped.
struct Flood {
    endpoint: String,
    key: String,
    running: Option<(Arc<AtomicBool>, std::thread::JoinHandle<u64>)>,
    /// Puts the last flood made.
    sent: Option<u64>,
}

impl Flood {
    fn start(&mut self) -> anyhow::Result<()> {
        let args = ZenohArgs { connect: vec![self.endpoint.clone()], ..ZenohArgs::default() };
        let session = zenoh::open(args.to_config()?).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        // Stamped 1 ns: older than any list the planner has taken.
        let old = lap_proto::encode(&lap_proto::ObstacleList { stamp_ns: 1, obstacles: Vec::new() })?;
        let text = String::from_utf8_lossy(&old).into_owned();
        let payloads = [
            b"\x00\xffnot an obstacle list".to_vec(),
            text.replace("\"stamp_ns\":1", "\"stamp_ns\":NaN").into_bytes(),
            old,
        ];
        let (stop, key) = (Arc::new(AtomicBool::new(false)), self.key.clone());
        let stopping = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut sent = 0u64;
            while !stopping.load(Ordering::Relaxed) {
                for payload in &payloads {
                    sent += u64::from(session.put(&key, payload.as_slice()).wait().is_ok());
                }
            }
            let _ = session.close().wait();
            sent
        });
        self.running = Some((stop, thread));
        Ok(())
    }

    fn stop(&mut self) {
        if let Some((stop, thread)) = self.running.take() {
            stop.store(true, Ordering::Relaxed);
            self.sent = thread.join().ok();
        }
    }
}

/// The phases: a name, the fault it is about, and whether it is the recovery from it.
fn schedule(plan: &Plan) -> Vec<(String, Option<Fault>, bool)> {
    match plan {
        Plan::Faults(faults) => std::iter::once(("warm_up".to_string(), None, false))
            .chain(faults.iter().flat_map(|&f| {
                [(f.name().to_string(), Some(f), false), (format!("after_{}", f.name()), Some(f), true)]
            }))
            .collect(),
        Plan::Quiet(n) => (1..=*n).map(|k| (format!("phase_{k}"), None, false)).collect(),
    }
}

/// The planner's status messages, stamped on arrival.
struct Heard {
    statuses: Receiver<(Instant, PlannerStatus)>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

fn listen(link: &Link) -> anyhow::Result<Heard> {
    let (tx, statuses) = std::sync::mpsc::sync_channel(1 << 16);
    let subscriber = link
        .session
        .declare_subscriber(key(&link.vehicle, Topic::Status))
        .callback(move |sample| {
            if let Ok(status) = lap_proto::decode::<PlannerStatus>(&sample.payload().to_bytes()) {
                let _ = tx.try_send((Instant::now(), status));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    Ok(Heard { statuses, _subscriber: subscriber })
}

/// A phase's figures as they build up.
#[derive(Default)]
struct Tally {
    steps: u64,
    latencies: Vec<f64>,
    basis: BTreeMap<String, u64>,
    first_status: Option<PlannerStatus>,
    last_status: Option<PlannerStatus>,
    fell_back: Option<Instant>,
    recovered: Option<Instant>,
}

impl Tally {
    fn hear(&mut self, heard: &Heard) {
        while let Ok((at, status)) = heard.statuses.try_recv() {
            let llm = status.basis == "switcher_llm";
            if !llm && self.fell_back.is_none() {
                self.fell_back = Some(at);
            }
            if llm && self.recovered.is_none() {
                self.recovered = Some(at);
            }
            *self.basis.entry(status.basis.clone()).or_default() += 1;
            self.first_status.get_or_insert_with(|| status.clone());
            self.last_status = Some(status);
        }
    }

    /// The figures of `phase` (as [`schedule`] gives it), which began at `start` into the run that began at
    /// `origin`, after the status `previous`; also its last status.
    fn finish(
        mut self,
        (phase, fault, recovery): (String, Option<Fault>, bool),
        (start, origin): (Instant, Instant),
        previous: Option<&PlannerStatus>,
        switcher_events: BTreeMap<String, u64>,
    ) -> (PhaseFigures, Option<PlannerStatus>) {
        let since = |at: Option<Instant>| at.map(|t| t.saturating_duration_since(start).as_secs_f64());
        let base = previous.or(self.first_status.as_ref());
        let (ticks, deadline_misses, rejected) = match (base, &self.last_status) {
            (Some(a), Some(b)) => (
                b.ticks.saturating_sub(a.ticks),
                b.deadline_misses.saturating_sub(a.deadline_misses),
                grown(&a.rejected, &b.rejected),
            ),
            _ => (0, 0, BTreeMap::new()),
        };
        self.latencies.sort_by(f64::total_cmp);
        let figures = PhaseFigures {
            phase,
            start_s: start.duration_since(origin).as_secs_f64(),
            steps: self.steps,
            answered: self.latencies.len() as u64,
            latency_p50_us: quantile(&self.latencies, 0.5),
            latency_p99_us: quantile(&self.latencies, 0.99),
            latency_max_us: quantile(&self.latencies, 1.0),
            ticks,
            deadline_misses,
            basis: self.basis,
            rejected,
            flooded: None,
            rss_mb: crate::switcher_bench::memory_mb("VmRSS:"),
            switcher_events,
            fell_back_after_s: if fault.is_some() && !recovery { since(self.fell_back) } else { None },
            recovered_after_s: if recovery { since(self.recovered) } else { None },
        };
        (figures, self.last_status)
    }
}

/// Counters that grew from `before` to `after` (a restarted switcher starts again from zero).
fn grown(before: &BTreeMap<String, u64>, after: &BTreeMap<String, u64>) -> BTreeMap<String, u64> {
    after
        .iter()
        .map(|(k, &v)| (k.clone(), v.checked_sub(before.get(k).copied().unwrap_or(0)).unwrap_or(v)))
        .filter(|(_, v)| *v > 0)
        .collect()
}

/// Runs the race through the phases in real time.
pub fn bench(config: &FaultsConfig) -> anyhow::Result<FaultsBench> {
    anyhow::ensure!(config.race.track.name() == "builtin", "the live mode races the built-in circuit");
    anyhow::ensure!(config.phase_s.is_finite() && config.phase_s >= 1.0, "--phase-seconds must be at least 1");
    anyhow::ensure!(
        config.ego_delay_ms.is_finite() && (0.0..=1000.0).contains(&config.ego_delay_ms),
        "--ego-delay-ms must be within [0, 1000]"
    );
    let router_endpoint = lap_svc::settings::private_endpoint("router")?;
    let mut router = Router { endpoint: router_endpoint.clone(), session: None };
    router.open()?;
    let mut service = config.service.clone();
    service.zenoh.connect = vec![router_endpoint.clone()];
    let link = Link::open(&service)?;
    let heard = listen(&link)?;
    let llm = ScriptedLlm::start(&link.runtime)?;
    let dir = std::env::temp_dir().join(format!("lap-bench-faults-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut switcher = SwitcherService {
        config: SwitcherConfig {
            policy: PolicyKind::Llm,
            llm: Some(GatewayConfig {
                providers: vec![Provider {
                    base_url: format!("http://127.0.0.1:{}/v1", llm.port),
                    model: "scripted".into(),
                    api_key_env: None,
                }],
                timeout_ms: config.llm_timeout_ms,
                ..GatewayConfig::default()
            }),
            zenoh: ZenohArgs { mode: ZenohMode::Client, connect: vec![router_endpoint], ..ZenohArgs::default() },
            experiences: dir.join("u.jsonl"),
            ..SwitcherConfig::default()
        },
        running: None,
        admin: String::new(),
        starts: 0,
    };
    switcher.start()?;
    let flood =
        Flood { endpoint: link.endpoint.clone(), key: key(&link.vehicle, Topic::Obstacles), running: None, sent: None };
    let mut parts = Parts { switcher, llm, router, flood };

    let phases = schedule(&config.plan);
    let phase_length = Duration::from_secs_f64(config.phase_s);
    let delay_steps = (config.ego_delay_ms / 1e3 * config.race.rate_hz).round() as usize;
    let mut delayed: VecDeque<(u64, Vec<u8>, Vec<u8>)> = VecDeque::new();
    // The simulator's stamp at a `clock_reset` phase's start.
    let mut reset_at: Option<u64> = None;
    let mut pace: Option<Pace> = None;
    let (mut index, mut tally, mut figures) = (0usize, Tally::default(), Vec::new());
    let (mut phase_start, mut last_status, mut counters) = (Instant::now(), None, BTreeMap::new());
    let mut failure: Option<anyhow::Error> = None;
    // Laps enough for every phase (a lap of the circuit takes well over a minute): the phases end the run.
    let race =
        RaceConfig { laps: (phases.len() as f64 * config.phase_s / 60.0).ceil() as u32 + 1, ..config.race.clone() };
    let (result, _) = race::run_with(
        &race,
        |_| {},
        |sim| {
            let Some(pace) = &mut pace else {
                pace = link.first_step(sim, config.race.rate_hz, &mut failure);
                phase_start = Instant::now();
                return pace.is_some();
            };
            // The next phase: end this one's tally, lift its fault, bring on the next one's.
            if phase_start.elapsed() >= phase_length {
                tally.hear(&heard);
                let (_, fault, recovery) = phases[index];
                let now_counters = parts.switcher.counters();
                let events = grown(&counters, &now_counters);
                counters = now_counters;
                let (done, status) = std::mem::take(&mut tally).finish(
                    phases[index].clone(),
                    (phase_start, pace.started),
                    last_status.as_ref(),
                    events,
                );
                figures.push(done);
                last_status = status.or(last_status.take());
                index += 1;
                phase_start = Instant::now();
                let Some((_, next_fault, next_recovery)) = phases.get(index).cloned() else { return false };
                let lifted = match (fault, recovery) {
                    (Some(f), false) => parts.lift(f, &link.runtime),
                    _ => Ok(()),
                };
                let changed = lifted.and_then(|()| match (next_fault, next_recovery) {
                    (Some(f), false) => parts.inflict(f),
                    _ => Ok(()),
                });
                if let Err(e) = changed {
                    failure = Some(e);
                    return false;
                }
                if let Some(done) = figures.last_mut() {
                    done.flooded = parts.flood.sent.take();
                }
            }
            let deadline = pace.wait();
            let during = |fault| phases[index].1 == Some(fault) && !phases[index].2;
            let captured = if during(Fault::ClockReset) {
                // The sender's clock from 0 at the phase's start.
                let zero = *reset_at.get_or_insert_with(|| sim.ego_view().0.stamp_ns);
                link.capture_stamped(sim, |stamp| stamp - zero + 1)
            } else {
                reset_at = None;
                link.capture(sim)
            };
            let Some(mut now) = captured else { return false };
            if during(Fault::FutureStamp) && tally.steps % (config.race.rate_hz.round() as u64).max(1) == 0 {
                let Some((_, ahead, _)) = link.capture_stamped(sim, |stamp| stamp + HOUR_NS) else { return false };
                if !link.put(&ahead, &[]) {
                    return false;
                }
            }
            if during(Fault::ObstacleFeedStopped) {
                now.2.clear();
            }
            let ego_delayed = during(Fault::EgoDelayed);
            let (stamp, ego, obstacles) = if ego_delayed {
                delayed.push_back(now);
                if delayed.len() <= delay_steps {
                    sim.step_with(pace.held);
                    tally.steps += 1;
                    return true;
                }
                delayed.pop_front().unwrap_or_default()
            } else {
                delayed.clear();
                now
            };
            if !link.put(&ego, &obstacles) {
                return false;
            }
            let sent = Instant::now();
            tally.steps += 1;
            if let Ok((command, at)) = link.answer(stamp, deadline) {
                tally.latencies.push(at.duration_since(sent).as_secs_f64() * 1e6);
                pace.held = command;
            }
            tally.hear(&heard);
            sim.step_with(pace.held);
            true
        },
    )?;
    parts.flood.stop();
    let switcher_starts = parts.switcher.starts;
    parts.switcher.stop();
    let service_report = link.close()?;
    parts.router.close()?;
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(FaultsBench {
        rate_hz: config.race.rate_hz,
        traffic: config.race.traffic.count,
        phase_s: config.phase_s,
        ego_delay_ms: config.ego_delay_ms,
        phases: figures,
        collisions: result.collisions,
        collisions_at_fault: result.collisions_at_fault,
        off_track_events: result.off_track_events,
        switcher_starts,
        service: service_report,
    })
}
