//! The planner service: a plain thread plans on each fresh ego state as it arrives, and wakes at the
//! control period when none has (a tick without input: status only); tokio owns the Zenoh I/O. Planning
//! on arrival keeps the command's latency to the planning time: a timer tick out of phase with the
//! vehicle's clock would add up to a period. When a step will solve SA, which takes milliseconds, the
//! command goes out before the solve, from the last plan the safety check passed, so SA's solve time is
//! not in the command's latency; `control_cpu` keeps the threads that carry it out off the solve's CPU.
//! A tick that ends after its start plus the period is a missed deadline. The thread and tokio meet only
//! in latest-value slots (ego, obstacles), a bounded queue of switcher decisions and a bounded queue of
//! outgoing messages, so the control loop never waits on the network or the switcher (ARCHITECTURE.md
//! invariant 1): a full queue is a counted drop, not a wait.
//!
//! Every input goes through `lap_proto::decode` (size cap, schema version, kind, every field), then its
//! stamp through a `StampGuard` (`future`, `out_of_order`, a sender's clock reset); a rejection is counted
//! by its reason code and shows in the status. Inputs age by the service's clock from their arrival: with
//! no ego state newer than `ego_max_age_s` nothing is planned and the status says `ego_stale` every tick;
//! with no obstacle list newer than `obstacles_max_age_s` the plan brakes to a stop in lane
//! (`obstacles_stale`). The status goes out at its period whatever arrives, with the reason as its basis;
//! the same figures, with histograms of tick time and control latency, go to the optional metrics
//! endpoint (`metrics`). With `clock: vehicle` the pilot runs on the ego states' stamps, as the
//! simulator's session runs it, and plans what the session plans from the same inputs.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TrySendError, sync_channel};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use lap_planner::clock::monotonic_ns;
use lap_planner::fd::FdConfig;
use lap_planner::pilot::Pilot;
use lap_planner::planner::Planner;
use lap_planner::reference::speed_envelope;
use lap_planner::sa::SaConfig;
use lap_planner::track::Track;
use lap_planner::vehicle::VehicleParams;
use lap_proto::keys::key;
use lap_proto::ros::{
    AckermannDrive, CarlaEgoVehicleControl, CarlaTopic, ObjectArray, Odometry, RmwAttachment, RosMessage,
};
use lap_proto::{
    AckermannCommand, ControlCommand, EgoState, Message, Mode, ModeDecision, Obstacle, ObstacleList, PlannerStatus,
    Topic, VehicleId,
};
use serde::Serialize;

use crate::config::{PlannerClock, ServiceConfig};
use crate::metrics::{Metrics, TickCounts};
use crate::stamps::{StampGuard, Verdict};
use lap_svc::settings::ZenohArgs;

/// Room for decisions between two ticks, and for outgoing messages between two publisher wake-ups.
const DECISION_QUEUE: usize = 16;
const OUTGOING_QUEUE: usize = 256;

/// What a finished service reports.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Wall time the control loop ran, s.
    pub run_s: f64,
    pub ticks: u64,
    pub planned: u64,
    /// Plans whose own choice the safety check replaced (by the other mode's plan or braking).
    pub fallbacks: u64,
    pub deadline_misses: u64,
    /// A tick's work (planning, arbitration, publishing), us: median, 99th percentile, worst.
    pub tick_p50_us: f64,
    pub tick_p99_us: f64,
    pub tick_max_us: f64,
    pub rejected: BTreeMap<String, u64>,
    pub decisions_applied: u64,
    pub decisions_dropped: u64,
    /// The CPU the control thread had to itself, if one was set.
    pub control_cpu: Option<usize>,
}

/// The input side the Zenoh callbacks write and the control thread reads.
#[derive(Debug)]
struct Inputs {
    ego: Option<EgoState>,
    /// Ego states taken so far: the control thread plans when it has grown.
    egos: u64,
    /// When the last ego state and obstacle list were taken, by `monotonic_ns`.
    ego_at: Option<u64>,
    obstacles_at: Option<u64>,
    obstacles: Option<ObstacleList>,
    ego_stamps: StampGuard,
    obstacle_stamps: StampGuard,
    /// Inputs refused, and sender clock resets followed, by reason.
    rejected: BTreeMap<String, u64>,
}

impl Inputs {
    fn new(config: &ServiceConfig) -> Self {
        let ns = |s: f64| (s * 1e9) as u64;
        // On the vehicle's clock, stamps need not keep pace with the service's: only their order counts.
        let future = match config.clock {
            PlannerClock::Monotonic => ns(config.stamp_future_tolerance_s),
            PlannerClock::Vehicle => u64::MAX,
        };
        let guard = StampGuard::new(future, ns(config.stamp_restart_gap_s));
        Self {
            ego: None,
            egos: 0,
            ego_at: None,
            obstacles_at: None,
            obstacles: None,
            ego_stamps: guard.clone(),
            obstacle_stamps: guard,
            rejected: BTreeMap::new(),
        }
    }

    fn count(&mut self, code: &str) {
        *self.rejected.entry(code.to_string()).or_default() += 1;
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

fn count(inputs: &Mutex<Inputs>, code: &str) {
    lock(inputs).count(code);
}

/// Subscribes to `M`'s key for `vehicle`: what decodes goes to `take`, what does not is counted by its reason.
async fn subscribe<M: Message + 'static>(
    session: &zenoh::Session,
    vehicle: &VehicleId,
    inputs: &Arc<Mutex<Inputs>>,
    take: impl Fn(&Mutex<Inputs>, M) + Send + Sync + 'static,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let inputs = inputs.clone();
    session
        .declare_subscriber(key(vehicle, M::TOPIC))
        .callback(move |sample| match lap_proto::decode::<M>(&sample.payload().to_bytes()) {
            Ok(message) => take(&inputs, message),
            Err(e) => count(&inputs, e.code()),
        })
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// Whether `verdict` takes its message (counting a clock reset it follows, or the refusal).
fn taken(slot: &mut Inputs, verdict: Verdict) -> bool {
    match verdict {
        Verdict::Take => true,
        Verdict::Reset => {
            slot.count("peer_clock_reset");
            true
        }
        Verdict::Refuse(code) => {
            slot.count(code);
            false
        }
    }
}

/// Takes an ego state whose stamp the guard believes, and wakes the control thread.
fn take_ego(inputs: &Mutex<Inputs>, fresh: &Condvar, ego: EgoState) {
    let now = monotonic_ns();
    let mut slot = lock(inputs);
    let verdict = slot.ego_stamps.check(ego.stamp_ns, now);
    if taken(&mut slot, verdict) {
        slot.ego = Some(ego);
        slot.ego_at = Some(now);
        slot.egos += 1;
        fresh.notify_one();
    }
}

/// Takes an obstacle list whose stamp the guard believes.
fn take_obstacles(inputs: &Mutex<Inputs>, list: ObstacleList) {
    let now = monotonic_ns();
    let mut slot = lock(inputs);
    let verdict = slot.obstacle_stamps.check(list.stamp_ns, now);
    if taken(&mut slot, verdict) {
        slot.obstacles = Some(list);
        slot.obstacles_at = Some(now);
    }
}

/// Subscribes to a CARLA bridge key carrying `R` in CDR: what decodes and converts to `M` goes to `take`;
/// what does not is counted as `cdr_<reason>` or `invalid_<reason>`.
async fn subscribe_ros<R, M>(
    session: &zenoh::Session,
    key: String,
    inputs: &Arc<Mutex<Inputs>>,
    take: impl Fn(&Mutex<Inputs>, M) + Send + Sync + 'static,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>>
where
    R: RosMessage + 'static,
    M: for<'a> TryFrom<&'a R, Error = lap_proto::ValidationError> + 'static,
{
    let inputs = inputs.clone();
    session
        .declare_subscriber(key)
        .callback(move |sample| match R::decode(&sample.payload().to_bytes()) {
            Ok(ros) => match M::try_from(&ros) {
                Ok(message) => take(&inputs, message),
                Err(e) => count(&inputs, &format!("invalid_{}", e.reason.code())),
            },
            Err(e) => count(&inputs, &format!("cdr_{}", e.code())),
        })
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// Where an outgoing message goes: our key for the vehicle, or a CARLA bridge key.
#[derive(Debug, Clone, Copy)]
enum Out {
    Lap(Topic),
    Carla(CarlaTopic),
}

/// An encoded message for the publisher task. The buffers go round: the control thread encodes into one
/// it takes from the pool, the publisher copies it into Zenoh and hands it back, so the tick allocates
/// nothing for control and trajectory (status and scenes, at their lower rates, are built afresh).
type Outgoing = (Out, Vec<u8>);

/// Buffers in the pool, and each one's first capacity (a trajectory encodes to about 2 KB).
const BUFFERS: usize = OUTGOING_QUEUE;
const BUFFER_BYTES: usize = 8 << 10;

/// Runs the service until `shutdown` resolves, its metrics endpoint bound to `config.metrics_listen` (if
/// set; port 0: one the OS picks, printed); returns what it did.
pub async fn run(config: ServiceConfig, shutdown: impl std::future::Future<Output = ()>) -> anyhow::Result<Report> {
    config.validate()?;
    let endpoint = match config.metrics_listen {
        Some(address) => {
            let listener = std::net::TcpListener::bind(address)
                .map_err(|e| anyhow::anyhow!("binding the metrics endpoint to {address}: {e}"))?;
            eprintln!("planner-svc: metrics on http://{}/metrics", listener.local_addr()?);
            Some(listener)
        }
        None => None,
    };
    run_on(config, endpoint, shutdown).await
}

/// As `run`, the metrics endpoint served on `endpoint`, a listener the caller bound (`config.metrics_listen`
/// is not used), or not at all: whoever binds port 0 knows the address before the service starts.
pub async fn run_on(
    config: ServiceConfig,
    endpoint: Option<std::net::TcpListener>,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<Report> {
    config.validate()?;
    let vehicle = VehicleId::new(config.vehicle.clone())?;
    let track = Arc::new(if config.track == "builtin" {
        Track::builtin()
    } else {
        Track::load(std::path::Path::new(&config.track), config.track_width)?
    });
    // Before the session opens, so its threads start off the control CPU.
    let _kept_off = config.control_cpu.map(crate::affinity::KeptOff::new).transpose()?;
    let session = zenoh::open(config.zenoh.to_config()?).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let inputs = Arc::new(Mutex::new(Inputs::new(&config)));
    let fresh = Arc::new(Condvar::new());
    let (decisions_tx, decisions_rx) = sync_channel::<ModeDecision>(DECISION_QUEUE);
    let (out_tx, mut out_rx) = tokio::sync::mpsc::channel::<Outgoing>(OUTGOING_QUEUE);
    let (recycle, pool) = sync_channel::<Vec<u8>>(BUFFERS);
    for _ in 0..BUFFERS {
        let _ = recycle.try_send(Vec::with_capacity(BUFFER_BYTES));
    }

    let ego_sub = {
        let fresh = fresh.clone();
        subscribe::<EgoState>(&session, &vehicle, &inputs, move |inputs, ego| take_ego(inputs, &fresh, ego)).await?
    };
    let obstacles_sub = subscribe::<ObstacleList>(&session, &vehicle, &inputs, take_obstacles).await?;
    let mut carla_subs = Vec::new();
    if let Some(key) = config.carla.key(CarlaTopic::Odometry)? {
        let fresh = fresh.clone();
        carla_subs.push(
            subscribe_ros::<Odometry, EgoState>(&session, key, &inputs, move |inputs, ego| {
                take_ego(inputs, &fresh, ego)
            })
            .await?,
        );
    }
    if let Some(key) = config.carla.key(CarlaTopic::Objects)? {
        carla_subs.push(subscribe_ros::<ObjectArray, ObstacleList>(&session, key, &inputs, take_obstacles).await?);
    }
    let decision_sub = subscribe::<ModeDecision>(&session, &vehicle, &inputs, move |inputs, d| {
        if let Err(TrySendError::Full(_)) = decisions_tx.try_send(d) {
            count(inputs, "decision_queue_full");
        }
    })
    .await?;

    let publisher = {
        let session = session.clone();
        let vehicle = vehicle.clone();
        let carla_keys = [CarlaTopic::VehicleControlCmd, CarlaTopic::AckermannCmd]
            .map(|topic| config.carla.key(topic).map(|k| (topic, k)))
            .into_iter()
            .collect::<Result<Vec<_>, _>>()?;
        let rmw_zenoh = config.carla.keys == crate::config::CarlaKeys::RmwZenoh;
        tokio::spawn(async move {
            let mut sequence = 0i64;
            let gid = *b"lap-planner-svc\0";
            while let Some((out, buf)) = out_rx.recv().await {
                // A lost put is the network's to report; the next tick publishes afresh.
                match out {
                    Out::Lap(topic) => {
                        let _ = session.put(key(&vehicle, topic), buf.as_slice()).await;
                    }
                    Out::Carla(topic) => {
                        if let Some((_, Some(k))) = carla_keys.iter().find(|(t, _)| *t == topic) {
                            let put = session.put(k, buf.as_slice());
                            let _ = if rmw_zenoh {
                                sequence += 1;
                                let stamp = std::time::SystemTime::now()
                                    .duration_since(std::time::UNIX_EPOCH)
                                    .map_or(0, |d| d.as_nanos() as i64);
                                let attachment = RmwAttachment {
                                    sequence_number: sequence,
                                    source_timestamp_ns: stamp,
                                    source_gid: gid,
                                };
                                put.attachment(attachment.encode().to_vec()).await
                            } else {
                                put.await
                            };
                        }
                    }
                }
                let _ = recycle.try_send(buf);
            }
        })
    };

    let period_ns = (1e9 / config.rate_hz) as u64;
    let metrics = Arc::new(Metrics::new(period_ns));
    let server = match endpoint {
        Some(listener) => {
            listener.set_nonblocking(true)?;
            let listener = tokio::net::TcpListener::from_std(listener)?;
            let inputs = inputs.clone();
            let refused: crate::metrics::Refused = Arc::new(move || lock(&inputs).rejected.clone());
            let app = crate::metrics::router(metrics.clone(), refused);
            Some(tokio::spawn(async move { axum::serve(listener, app).await }))
        }
        None => None,
    };

    let stop = Arc::new(AtomicBool::new(false));
    let control = {
        let (stop, inputs) = (stop.clone(), inputs.clone());
        let car = VehicleParams::metagrandprix();
        let speed = Arc::new(speed_envelope(&track, &car.with_grip_share(config.planning_grip)));
        let budget_ns = (config.clock == PlannerClock::Monotonic).then_some(period_ns * 6 / 10);
        let sa = SaConfig { budget_ns, ..SaConfig::default() };
        let planner = Planner::new(track.clone(), speed.clone(), car.clone(), FdConfig::default(), sa, monotonic_ns)?;
        let pilot = Pilot::new(planner, track, speed, vehicle.as_str(), &config.pilot())?;
        let loop_state = ControlLoop {
            config: config.clone(),
            car,
            pilot,
            decisions: decisions_rx,
            outbox: Outbox { out: out_tx, pool, spare: Vec::with_capacity(BUFFERS), inputs: inputs.clone() },
            inputs,
            fresh,
            tick_times: TickTimes::default(),
            metrics: metrics.clone(),
            report: Report { control_cpu: config.control_cpu, ..Report::default() },
            status: PlannerStatus {
                stamp_ns: 0,
                vehicle: vehicle.as_str().to_string(),
                mode: Mode::Fd,
                speed: lap_proto::SpeedCommand::Keep,
                ticks: 0,
                deadline_misses: 0,
                last_solve_us: 0.0,
                feasible: true,
                fallbacks: 0,
                decisions_applied: 0,
                decisions_dropped: 0,
                basis: String::with_capacity(32),
                rejected: BTreeMap::new(),
            },
        };
        let (pinned, pinning) = tokio::sync::oneshot::channel();
        let control_cpu = config.control_cpu;
        let thread = std::thread::Builder::new().name("lap-control".into()).spawn(move || {
            let pin = control_cpu.map_or(Ok(()), crate::affinity::pin_here);
            let run = pin.is_ok();
            let _ = pinned.send(pin);
            if run { loop_state.run(&stop) } else { Report::default() }
        })?;
        pinning.await??;
        thread
    };

    shutdown.await;
    stop.store(true, Ordering::SeqCst);
    let report = tokio::task::spawn_blocking(move || control.join())
        .await?
        .map_err(|_| anyhow::anyhow!("the control thread panicked"))?;
    publisher.abort();
    if let Some(server) = server {
        server.abort();
    }
    drop((ego_sub, obstacles_sub, decision_sub, carla_subs));
    session.close().await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    Ok(report)
}

/// Waits up to `within` for a status of `config.vehicle` on Zenoh: whether its planner service is up
/// (a container's healthcheck). It joins as the settings say but listens on nothing: where the service
/// listens and connects nowhere, the probe connects to those endpoints (on loopback for 0.0.0.0).
pub async fn probe(config: &ServiceConfig, within: Duration) -> anyhow::Result<()> {
    let vehicle = VehicleId::new(config.vehicle.clone())?;
    let session =
        zenoh::open(probe_args(&config.zenoh).to_config()?).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let heard = async {
        let statuses = session.declare_subscriber(key(&vehicle, Topic::Status)).await?;
        loop {
            let sample = statuses.recv_async().await?;
            if lap_proto::decode::<PlannerStatus>(&sample.payload().to_bytes()).is_ok() {
                return Ok::<(), zenoh::Error>(());
            }
        }
    };
    let heard = tokio::time::timeout(within, heard).await;
    session.close().await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    match heard {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(anyhow::anyhow!("zenoh: {e}")),
        Err(_) => Err(anyhow::anyhow!("no status of {vehicle} within {} s", within.as_secs_f64())),
    }
}

/// How the probe joins: where the service connects, or else where it listens (all interfaces reached on
/// loopback), listening on nothing itself.
fn probe_args(service: &ZenohArgs) -> ZenohArgs {
    let mut zenoh = service.clone();
    if zenoh.connect.is_empty() {
        zenoh.connect = zenoh.listen.iter().map(|e| e.replace("0.0.0.0", "127.0.0.1")).collect();
    }
    zenoh.listen.clear();
    zenoh
}

/// The control thread's side of the outgoing queue and its buffer pool.
struct Outbox {
    out: tokio::sync::mpsc::Sender<Outgoing>,
    pool: Receiver<Vec<u8>>,
    /// Buffers this side holds (the ones a failed send gave back).
    spare: Vec<Vec<u8>>,
    inputs: Arc<Mutex<Inputs>>,
}

impl Outbox {
    /// Encodes `message` into a pooled buffer and queues it. An empty pool, a full queue or a message that
    /// fails its own validation is a counted drop, and the buffer stays in the pool.
    fn publish<M: Message>(&mut self, message: &M) {
        self.send(Out::Lap(M::TOPIC), |buf| lap_proto::encode_into(message, buf).is_ok());
    }

    /// As `publish`, for a CARLA bridge key in CDR.
    fn publish_ros<R: RosMessage>(&mut self, topic: CarlaTopic, message: Result<R, lap_proto::ValidationError>) {
        match message {
            Ok(message) => self.send(Out::Carla(topic), |buf| {
                message.encode_into(buf);
                true
            }),
            Err(_) => self.count("invalid_output"),
        }
    }

    fn send(&mut self, out: Out, encode: impl FnOnce(&mut Vec<u8>) -> bool) {
        let Some(mut buf) = self.spare.pop().or_else(|| self.pool.try_recv().ok()) else {
            return self.count("outgoing_queue_full");
        };
        if !encode(&mut buf) {
            self.spare.push(buf);
            return self.count("invalid_output");
        }
        if let Err(e) = self.out.try_send((out, buf)) {
            use tokio::sync::mpsc::error::TrySendError as Refused;
            let (Refused::Full((_, buf)) | Refused::Closed((_, buf))) = e;
            self.spare.push(buf);
            self.count("outgoing_queue_full");
        }
    }

    fn count(&self, code: &str) {
        count(&self.inputs, code);
    }
}

/// Publishes a plan's command and its first action as an Ackermann command (for simulators that take
/// steering angle and acceleration), and with CARLA on, both as the bridge's.
fn publish_command(outbox: &mut Outbox, carla: bool, command: &ControlCommand, ackermann: &AckermannCommand) {
    outbox.publish(command);
    outbox.publish(ackermann);
    if carla {
        outbox.publish_ros(CarlaTopic::VehicleControlCmd, CarlaEgoVehicleControl::try_from(command));
        outbox.publish_ros(CarlaTopic::AckermannCmd, AckermannDrive::try_from(ackermann));
    }
}

/// Nanoseconds from `at` (by `monotonic_ns`) to now; 0 without one.
fn since(at: Option<u64>) -> u64 {
    at.map_or(0, |at| monotonic_ns().saturating_sub(at))
}

/// The control thread's state.
struct ControlLoop {
    config: ServiceConfig,
    car: VehicleParams,
    pilot: Pilot,
    inputs: Arc<Mutex<Inputs>>,
    /// Signalled with each ego state taken.
    fresh: Arc<Condvar>,
    decisions: Receiver<ModeDecision>,
    outbox: Outbox,
    tick_times: TickTimes,
    /// What the metrics endpoint serves, written at the end of each tick.
    metrics: Arc<Metrics>,
    report: Report,
    /// The status message, filled in place each time it goes out (every tick while an input is stale), so
    /// the tick does not allocate for it.
    status: PlannerStatus,
}

/// A histogram of tick work times in 10 us buckets up to 100 ms (the last one holds everything longer),
/// sized once so the tick does not allocate.
struct TickTimes {
    buckets: Vec<u64>,
    max_us: f64,
}

const TICK_BUCKET_US: f64 = 10.0;
const TICK_BUCKETS: usize = 10_000;

impl Default for TickTimes {
    fn default() -> Self {
        Self { buckets: vec![0; TICK_BUCKETS], max_us: 0.0 }
    }
}

impl TickTimes {
    fn record(&mut self, work: Duration) {
        let us = work.as_secs_f64() * 1e6;
        self.max_us = self.max_us.max(us);
        self.buckets[((us / TICK_BUCKET_US) as usize).min(TICK_BUCKETS - 1)] += 1;
    }

    /// The upper edge of the bucket holding quantile `q`, us (0 with no ticks).
    fn quantile_us(&self, q: f64) -> f64 {
        let total: u64 = self.buckets.iter().sum();
        let rank = (q * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (k, n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return ((k + 1) as f64 * TICK_BUCKET_US).min(self.max_us);
            }
        }
        0.0
    }
}

/// A tick that cannot plan as usual: the status's basis then.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Degraded {
    /// No ego state yet.
    NoEgo,
    /// No ego state newer than `ego_max_age_s`: nothing is planned.
    EgoStale,
    /// No obstacle list newer than `obstacles_max_age_s`: the plan brakes to a stop in lane.
    ObstaclesStale,
}

impl Degraded {
    fn code(self) -> &'static str {
        match self {
            Self::NoEgo => "no_ego",
            Self::EgoStale => "ego_stale",
            Self::ObstaclesStale => "obstacles_stale",
        }
    }
}

impl ControlLoop {
    fn run(mut self, stop: &AtomicBool) -> Report {
        let period = Duration::from_secs_f64(1.0 / self.config.rate_hz);
        let period_ns = period.as_nanos() as u64;
        let ns = |s: f64| (s * 1e9) as u64;
        let (ego_max_ns, obstacles_max_ns) = (ns(self.config.ego_max_age_s), ns(self.config.obstacles_max_age_s));
        let status_ns = ns(self.config.status_period_s);
        let began = Instant::now();
        let mut deadline = began + period;
        let mut obstacles: Vec<Obstacle> = Vec::with_capacity(lap_proto::validate::MAX_OBSTACLES);
        let (mut last_status, mut planned_egos) = (None::<u64>, 0u64);
        // The decision in force and its basis, as the last planned tick applied them.
        let mut in_force = (Mode::Fd, lap_proto::SpeedCommand::Keep, "rules");
        while !stop.load(Ordering::SeqCst) {
            // A fresh ego state, or the period's end without one.
            let (ego, ego_at, obstacles_at) = {
                let inputs = lock(&self.inputs);
                let wait = deadline.saturating_duration_since(Instant::now());
                let (inputs, _) = self
                    .fresh
                    .wait_timeout_while(inputs, wait, |i| i.egos == planned_egos)
                    .unwrap_or_else(PoisonError::into_inner);
                obstacles.clear();
                if let Some(list) = &inputs.obstacles {
                    obstacles.extend_from_slice(&list.obstacles);
                }
                let fresh = inputs.egos != planned_egos;
                planned_egos = inputs.egos;
                (inputs.ego.filter(|_| fresh), inputs.ego_at, inputs.obstacles_at)
            };
            let started = Instant::now();
            self.report.ticks += 1;
            let now_ns = monotonic_ns();
            // The pilot's time: on the vehicle's clock it moves with the ego states, and a decision waits
            // for the next one.
            let pilot_ns = match self.config.clock {
                PlannerClock::Monotonic => Some(now_ns),
                PlannerClock::Vehicle => ego.as_ref().map(|e| e.stamp_ns),
            };
            while let Some(at) = pilot_ns
                && let Ok(d) = self.decisions.try_recv()
            {
                if self.pilot.offer(at, &d).is_err() {
                    self.report.decisions_dropped += 1;
                } else {
                    self.report.decisions_applied += 1;
                }
            }
            let older = |at: Option<u64>, max_ns: u64| at.is_none_or(|t| now_ns.saturating_sub(t) > max_ns);
            let degraded = match ego {
                Some(ego) if older(obstacles_at, obstacles_max_ns) => {
                    self.stop_in_lane(ego_at, &ego, &obstacles);
                    Some(Degraded::ObstaclesStale)
                }
                Some(ego) => {
                    in_force = self.plan_tick(pilot_ns.unwrap_or(now_ns), period_ns, ego_at, &ego, &obstacles);
                    None
                }
                None if ego_at.is_none() => Some(Degraded::NoEgo),
                None if older(ego_at, ego_max_ns) => Some(Degraded::EgoStale),
                None => None,
            };
            // At its period whatever the inputs, and on every tick while an input is stale.
            let stale = matches!(degraded, Some(Degraded::EgoStale | Degraded::ObstaclesStale));
            let (mode, speed, basis) = in_force;
            let basis = degraded.map_or(basis, Degraded::code);
            if stale || last_status.is_none_or(|t| now_ns.saturating_sub(t) >= status_ns) {
                last_status = Some(now_ns);
                self.fill_status(now_ns, mode, speed, basis);
                self.outbox.publish(&self.status);
            }
            deadline = started + period;
            let after = Instant::now();
            self.tick_times.record(after - started);
            self.metrics.tick.record((after - started).as_nanos() as u64);
            if after > deadline {
                self.report.deadline_misses += 1;
            }
            self.metrics.tick_ended(
                now_ns,
                &TickCounts {
                    ticks: self.report.ticks,
                    deadline_misses: self.report.deadline_misses,
                    plans: self.report.planned,
                    fallbacks: self.report.fallbacks,
                    decisions_applied: self.report.decisions_applied,
                    decisions_dropped: self.pilot.arbiter().counters().dropped.by_code(),
                    basis,
                    mode,
                    speed,
                },
            );
        }
        self.report.run_s = began.elapsed().as_secs_f64();
        self.report.rejected = lock(&self.inputs).rejected.clone();
        self.report.tick_p50_us = self.tick_times.quantile_us(0.5);
        self.report.tick_p99_us = self.tick_times.quantile_us(0.99);
        self.report.tick_max_us = self.tick_times.max_us;
        self.report
    }

    /// One tick's planning for a fresh ego state, through the pilot: its command and trajectory go out,
    /// and its scene when a trigger fires; returns the decision applied and its basis. `ego_at` is when the
    /// state arrived, the start of the command's latency.
    fn plan_tick(
        &mut self,
        now_ns: u64,
        period_ns: u64,
        ego_at: Option<u64>,
        ego: &EgoState,
        obstacles: &[Obstacle],
    ) -> (Mode, lap_proto::SpeedCommand, &'static str) {
        // SA's solve takes milliseconds: when the step will solve SA (under an SA decision, or when FD's
        // plan fails the safety check), the command goes out first, from the last plan (the one that passed
        // the safety check, or the braking fallback) when it was made from the previous state, and the
        // solve after it readies the next one. FD plans in well under a millisecond, and its command goes
        // out from this state's plan.
        let last = self.pilot.plan();
        let recent = ego.stamp_ns.checked_sub(last.trajectory.stamp_ns).is_some_and(|age| age <= 2 * period_ns);
        let mut early = recent.then(|| (last.control_at(&self.car, ego), last.ackermann_at(ego)));
        let carla = !self.config.carla.role.is_empty();
        let outbox = &mut self.outbox;
        let latency = &self.metrics.control_latency;
        let mut answered = false;
        let answer_early = || {
            if let Some((command, ackermann)) = early.take() {
                publish_command(outbox, carla, &command, &ackermann);
                latency.record(since(ego_at));
                answered = true;
            }
        };
        let tick = self.pilot.tick(now_ns, ego, obstacles, answer_early);
        let plan = self.pilot.plan();
        let feasible = plan.stats.feasible;
        self.report.planned += 1;
        self.report.fallbacks += u64::from(plan.stats.replaced || !feasible);
        if !answered {
            publish_command(&mut self.outbox, carla, &plan.control, &plan.ackermann_at(ego));
            self.metrics.control_latency.record(since(ego_at));
        }
        self.outbox.publish(&plan.trajectory);
        if let Some(scene) = &tick.scene {
            self.outbox.publish(scene);
        }
        (tick.applied.decision.mode, tick.applied.decision.speed, tick.applied.reason.basis.code())
    }

    /// The minimal-risk plan for a fresh ego state when the obstacle list is stale: braking to a stop in
    /// the lane the car is in, around the last obstacles known; its command and trajectory go out.
    fn stop_in_lane(&mut self, ego_at: Option<u64>, ego: &EgoState, obstacles: &[Obstacle]) {
        let plan = self.pilot.stop_in_lane(ego, obstacles);
        self.report.planned += 1;
        self.report.fallbacks += u64::from(!plan.stats.feasible);
        let carla = !self.config.carla.role.is_empty();
        let (command, ackermann) = (plan.control, plan.ackermann_at(ego));
        publish_command(&mut self.outbox, carla, &command, &ackermann);
        self.metrics.control_latency.record(since(ego_at));
        self.outbox.publish(&self.pilot.plan().trajectory);
    }

    /// Brings `self.status` up to now. Rejection counts only grow, so the map gains a node only for a
    /// reason not seen before.
    fn fill_status(&mut self, now_ns: u64, mode: Mode, speed: lap_proto::SpeedCommand, basis: &str) {
        let plan = self.pilot.plan();
        let status = &mut self.status;
        status.stamp_ns = now_ns;
        (status.mode, status.speed) = (mode, speed);
        status.ticks = self.report.ticks;
        status.deadline_misses = self.report.deadline_misses;
        status.last_solve_us = (plan.stats.solve_ns as f64 / 1e3).min(lap_proto::validate::MAX_SOLVE_US);
        status.feasible = plan.stats.feasible;
        status.fallbacks = self.report.fallbacks;
        status.decisions_applied = self.report.decisions_applied;
        status.decisions_dropped = self.report.decisions_dropped;
        status.basis.clear();
        status.basis.push_str(basis);
        let inputs = lock(&self.inputs);
        for (reason, &count) in inputs.rejected.iter().filter(|(k, _)| lap_proto::validate::is_identifier(k)) {
            match status.rejected.get_mut(reason) {
                Some(held) => *held = count,
                None => {
                    status.rejected.insert(reason.clone(), count);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_probe_connects_where_the_service_listens_or_connects() {
        let listening = ZenohArgs {
            listen: vec!["tcp/0.0.0.0:7447".into(), "unixsock-stream//tmp/a.sock".into()],
            ..ZenohArgs::default()
        };
        let probe = probe_args(&listening);
        assert_eq!(probe.connect, ["tcp/127.0.0.1:7447", "unixsock-stream//tmp/a.sock"]);
        assert!(probe.listen.is_empty());
        let connecting = ZenohArgs { connect: vec!["tcp/router:7447".into()], ..listening };
        assert_eq!(probe_args(&connecting).connect, ["tcp/router:7447"]);
        assert!(probe_args(&connecting).listen.is_empty());
    }
}
