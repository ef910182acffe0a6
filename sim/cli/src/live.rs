//! Live mode: the planner runs as the real service over Zenoh (`planner_svc::service`) and the simulator is
//! its peer, publishing the ego state and the obstacles on the vehicle's keys and applying the control
//! commands it receives, as a CARLA bridge would.
//!
//! `race` steps in lockstep: the simulator publishes, waits for the command that answers this ego state
//! (its stamp), then steps, so a lap runs as fast as the service answers. `bench` steps in real time at
//! the race's rate, as a vehicle would, holding the last command when an answer misses its step, while a
//! rule switcher on its own Zenoh session is absent, comes up late, or leaves and rejoins: the control
//! loop's figures must not depend on which (ARCHITECTURE.md invariant 1).

use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use lap_planner::arbiter::{RuleConfig, RuleSwitcher};
use lap_planner::clock::monotonic_ns;
use lap_planner::track::Track;
use lap_proto::keys::key;
use lap_proto::{ControlCommand, DecisionSource, ModeDecision, ObstacleList, SceneSnapshot, Topic, VehicleId};
use lap_svc::settings::ZenohArgs;
use planner_svc::config::ServiceConfig;
use planner_svc::service::{self, Report};
use serde::Serialize;
use zenoh::Wait;

use lap_sim::race::{self, RaceResult};
use lap_sim::session::Session;
use lap_sim::setup::RaceConfig;

/// How long the first state may wait for the peers to connect, and how often it is sent again meanwhile.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
const RESEND: Duration = Duration::from_millis(100);

/// A live race's settings.
#[derive(Debug, Clone)]
pub struct LiveConfig {
    pub race: RaceConfig,
    pub service: ServiceConfig,
    pub reply_timeout: Duration,
}

/// What `lap race --live --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct LiveResult {
    pub race: RaceResult,
    pub service: Report,
    /// Ego state published to its control command received, us.
    pub latency_p50_us: f64,
    pub latency_p99_us: f64,
    pub replies: usize,
    /// Steps that got no command in time (the race ends at the first).
    pub timeouts: usize,
}

/// The service on its own tasks and the simulator's Zenoh session connected to it.
pub(crate) struct Link {
    pub(crate) runtime: tokio::runtime::Runtime,
    service: tokio::task::JoinHandle<anyhow::Result<Report>>,
    stop: tokio::sync::oneshot::Sender<()>,
    pub(crate) session: zenoh::Session,
    pub(crate) endpoint: String,
    pub(crate) vehicle: VehicleId,
    controls: Receiver<(ControlCommand, Instant)>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Link {
    /// The service listening on a private endpoint (`config::private_endpoint`), the simulator connected.
    pub(crate) fn open(service: &ServiceConfig) -> anyhow::Result<Self> {
        let vehicle = VehicleId::new(service.vehicle.clone())?;
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
        let endpoint = lap_svc::settings::private_endpoint("planner")?;
        let mut config = service.clone();
        config.zenoh = ZenohArgs { listen: vec![endpoint.clone()], ..config.zenoh };
        config.track = "builtin".into();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = runtime.spawn(service::run(config, async {
            let _ = stopped.await;
        }));
        let session = open_session(&runtime, &endpoint)?;
        let (tx, controls) = std::sync::mpsc::sync_channel::<(ControlCommand, Instant)>(1024);
        let subscriber = runtime
            .block_on(async {
                session
                    .declare_subscriber(key(&vehicle, Topic::Control))
                    .callback(move |sample| {
                        if let Ok(c) = lap_proto::decode::<ControlCommand>(&sample.payload().to_bytes()) {
                            let _ = tx.try_send((c, Instant::now()));
                        }
                    })
                    .await
            })
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        Ok(Self { runtime, service, stop, session, endpoint, vehicle, controls, _subscriber: subscriber })
    }

    /// Publishes what the ego's sensors give now; returns its stamp, or `None` if a put failed.
    fn publish(&self, sim: &mut Session) -> Option<u64> {
        let (stamp, ego, obstacles) = self.capture(sim)?;
        self.put(&ego, &obstacles).then_some(stamp)
    }

    /// What the ego's sensors give now, encoded: its stamp, the ego state and the obstacle list.
    pub(crate) fn capture(&self, sim: &mut Session) -> Option<(u64, Vec<u8>, Vec<u8>)> {
        self.capture_stamped(sim, |stamp| stamp)
    }

    /// As `capture`, with the stamps on a sender clock `clock` gives from the simulator's.
    pub(crate) fn capture_stamped(
        &self,
        sim: &mut Session,
        clock: impl Fn(u64) -> u64,
    ) -> Option<(u64, Vec<u8>, Vec<u8>)> {
        let (ego, obstacles) = sim.ego_view();
        let ego = lap_proto::EgoState { stamp_ns: clock(ego.stamp_ns), ..ego };
        let list = ObstacleList { stamp_ns: ego.stamp_ns, obstacles: obstacles.to_vec() };
        Some((ego.stamp_ns, lap_proto::encode(&ego).ok()?, lap_proto::encode(&list).ok()?))
    }

    /// Publishes an encoded ego state and obstacle list (the obstacles first, none if empty); whether the
    /// puts went out.
    pub(crate) fn put(&self, ego: &[u8], obstacles: &[u8]) -> bool {
        let put = |topic, bytes: &[u8]| self.session.put(key(&self.vehicle, topic), bytes).wait().is_ok();
        (obstacles.is_empty() || put(Topic::Obstacles, obstacles)) && put(Topic::Ego, ego)
    }

    /// Waits until `deadline` for the command answering the state stamped `stamp`.
    pub(crate) fn answer(&self, stamp: u64, deadline: Instant) -> Result<(ControlCommand, Instant), RecvTimeoutError> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.controls.recv_timeout(left) {
                Ok((command, at)) if command.stamp_ns == stamp => return Ok((command, at)),
                Ok(_) => continue,
                Err(e) => return Err(e),
            }
        }
    }

    /// Publishes the first state until the service answers it (the peers may still be finding each other).
    pub(crate) fn connect(&self, sim: &mut Session) -> anyhow::Result<ControlCommand> {
        let started = Instant::now();
        while started.elapsed() < CONNECT_TIMEOUT {
            let stamp = self.publish(sim).ok_or_else(|| anyhow::anyhow!("publishing the first state failed"))?;
            match self.answer(stamp, Instant::now() + RESEND) {
                Ok((command, _)) => return Ok(command),
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        anyhow::bail!("the service did not answer within {CONNECT_TIMEOUT:?}")
    }

    /// The first step of a real-time run: connects, drives the command that answers, and starts the
    /// vehicle's clock at `rate_hz`; `None` (with the reason in `failure`) if the service never answered.
    pub(crate) fn first_step(
        &self,
        sim: &mut Session,
        rate_hz: f64,
        failure: &mut Option<anyhow::Error>,
    ) -> Option<Pace> {
        match self.connect(sim) {
            Ok(command) => {
                sim.step_with(command);
                let (now, period) = (Instant::now(), Duration::from_secs_f64(1.0 / rate_hz));
                Some(Pace { period, started: now, next: now + period, held: command })
            }
            Err(e) => {
                *failure = Some(e);
                None
            }
        }
    }

    /// Stops the service and closes the session; returns the service's report.
    pub(crate) fn close(self) -> anyhow::Result<Report> {
        let _ = self.stop.send(());
        let report = self.runtime.block_on(self.service)??;
        self.runtime.block_on(async { self.session.close().await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        Ok(report)
    }
}

/// A vehicle stepping in real time: when its run began, its next step, and the command it holds (the one
/// it drives on when an answer misses its step).
pub(crate) struct Pace {
    period: Duration,
    pub(crate) started: Instant,
    next: Instant,
    pub(crate) held: ControlCommand,
}

impl Pace {
    /// Sleeps until the next step begins; returns that step's deadline (the one after it).
    pub(crate) fn wait(&mut self) -> Instant {
        std::thread::sleep(self.next.saturating_duration_since(Instant::now()));
        self.next += self.period;
        self.next
    }
}

fn open_session(runtime: &tokio::runtime::Runtime, endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let config = ZenohArgs { connect: vec![endpoint.to_string()], ..ZenohArgs::default() }.to_config()?;
    runtime.block_on(async { zenoh::open(config).await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// p50 and p99 of `values` (sorted here), zeros when empty.
fn quantiles(values: &mut [f64]) -> (f64, f64) {
    values.sort_by(f64::total_cmp);
    (quantile(values, 0.5), quantile(values, 0.99))
}

/// The `q` quantile of sorted `values` (the value at rank floor(n q), the last for q = 1), 0 when empty.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted.get(((sorted.len() as f64 * q) as usize).min(sorted.len().saturating_sub(1))).copied().unwrap_or(0.0)
}

/// Runs the service and the simulator over Zenoh on loopback and races in lockstep.
pub fn race(config: &LiveConfig) -> anyhow::Result<LiveResult> {
    anyhow::ensure!(config.race.track.name() == "builtin", "the live mode races the built-in circuit");
    let link = Link::open(&config.service)?;
    let mut latencies = Vec::new();
    let (mut connected, mut timeouts) = (false, 0);
    let mut failure = None;
    let (result, _) = race::run_with(
        &config.race,
        |_| {},
        |sim| {
            // The first reply's wait includes connecting: it is not a latency.
            if !connected {
                return match link.connect(sim) {
                    Ok(command) => {
                        connected = true;
                        sim.step_with(command);
                        true
                    }
                    Err(e) => {
                        failure = Some(e);
                        false
                    }
                };
            }
            let Some(stamp) = link.publish(sim) else { return false };
            let sent = Instant::now();
            match link.answer(stamp, sent + config.reply_timeout) {
                Ok((command, at)) => {
                    latencies.push(at.duration_since(sent).as_secs_f64() * 1e6);
                    sim.step_with(command);
                    true
                }
                Err(_) => {
                    timeouts += 1;
                    false
                }
            }
        },
    )?;
    let service = link.close()?;
    if let Some(e) = failure {
        return Err(e);
    }
    let replies = latencies.len() + usize::from(connected);
    let (latency_p50_us, latency_p99_us) = quantiles(&mut latencies);
    Ok(LiveResult { race: result, service, latency_p50_us, latency_p99_us, replies, timeouts })
}

/// What the switcher does during a live bench.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum SwitcherCondition {
    /// No switcher: the arbiter's staleness fallback and local rules decide throughout.
    Absent,
    /// The switcher joins 5 s in and answers every scene from then on.
    AnsweringAfter5s,
    /// The switcher joins 5 s in, then leaves for 5 s after every 10 s up (its session closed, its
    /// decisions gone) and rejoins.
    CrashingAndRestarting,
}

impl SwitcherCondition {
    pub const ALL: [Self; 3] = [Self::Absent, Self::AnsweringAfter5s, Self::CrashingAndRestarting];

    /// Whether the switcher is up `t` into the run.
    fn up(self, t: Duration) -> bool {
        let t = t.as_secs_f64();
        match self {
            Self::Absent => false,
            Self::AnsweringAfter5s => t >= 5.0,
            Self::CrashingAndRestarting => t >= 5.0 && (t - 5.0) % 15.0 < 10.0,
        }
    }
}

/// A live bench's settings.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub race: RaceConfig,
    pub service: ServiceConfig,
    pub seconds: f64,
    pub conditions: Vec<SwitcherCondition>,
}

/// One condition's figures.
#[derive(Debug, Clone, Serialize)]
pub struct ConditionFigures {
    pub condition: SwitcherCondition,
    pub seconds: f64,
    /// Steps the vehicle took in real time, and how many got their command within the step.
    pub steps: u64,
    pub answered: u64,
    /// Ego state published to its control command received, us.
    pub latency_p50_us: f64,
    pub latency_p99_us: f64,
    pub latency_max_us: f64,
    /// Scenes the switcher answered, and how many times it (re)joined.
    pub switcher_decisions: u64,
    pub switcher_starts: u64,
    /// The ego's contacts, and those that were its fault.
    pub collisions: u64,
    pub collisions_at_fault: u64,
    pub off_track_events: u64,
    pub service: Report,
}

/// What `lap bench live --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct BenchFigures {
    pub rate_hz: f64,
    pub traffic: usize,
    pub conditions: Vec<ConditionFigures>,
}

/// Runs the live bench: each condition on a fresh service for `seconds` of real time.
pub fn bench(config: &BenchConfig) -> anyhow::Result<BenchFigures> {
    anyhow::ensure!(config.race.track.name() == "builtin", "the live mode races the built-in circuit");
    anyhow::ensure!(config.seconds.is_finite() && config.seconds >= 1.0, "--seconds must be at least 1");
    let conditions =
        config.conditions.iter().map(|&condition| bench_one(config, condition)).collect::<anyhow::Result<Vec<_>>>()?;
    Ok(BenchFigures { rate_hz: config.race.rate_hz, traffic: config.race.traffic.count, conditions })
}

fn bench_one(config: &BenchConfig, condition: SwitcherCondition) -> anyhow::Result<ConditionFigures> {
    let link = Link::open(&config.service)?;
    let duration = Duration::from_secs_f64(config.seconds);
    let mut latencies = Vec::with_capacity((config.seconds * config.race.rate_hz) as usize + 1);
    let mut steps = 0u64;
    let mut pace: Option<Pace> = None;
    let mut switcher = RuleSwitcherPeer::new(condition)?;
    let mut failure = None;
    let (result, _) = race::run_with(
        &config.race,
        |_| {},
        |sim| {
            let Some(pace) = &mut pace else {
                pace = link.first_step(sim, config.race.rate_hz, &mut failure);
                return pace.is_some();
            };
            let elapsed = pace.started.elapsed();
            if elapsed >= duration {
                return false;
            }
            if let Err(e) = switcher.follow(&link, elapsed) {
                failure = Some(e);
                return false;
            }
            let deadline = pace.wait();
            let Some(stamp) = link.publish(sim) else { return false };
            let sent = Instant::now();
            steps += 1;
            // The vehicle's next step is its deadline: an answer after it is late, and the car drives on
            // the command it holds.
            if let Ok((command, at)) = link.answer(stamp, deadline) {
                latencies.push(at.duration_since(sent).as_secs_f64() * 1e6);
                pace.held = command;
            }
            sim.step_with(pace.held);
            true
        },
    )?;
    let (switcher_decisions, switcher_starts) = switcher.stop(&link)?;
    let service = link.close()?;
    if let Some(e) = failure {
        return Err(e);
    }
    let answered = latencies.len() as u64;
    let latency_max_us = latencies.iter().copied().fold(0.0, f64::max);
    let (latency_p50_us, latency_p99_us) = quantiles(&mut latencies);
    Ok(ConditionFigures {
        condition,
        seconds: config.seconds,
        steps,
        answered,
        latency_p50_us,
        latency_p99_us,
        latency_max_us,
        switcher_decisions,
        switcher_starts,
        collisions: result.collisions,
        collisions_at_fault: result.collisions_at_fault,
        off_track_events: result.off_track_events,
        service,
    })
}

/// The bench's switcher: the paper's rule baseline on its own Zenoh session, answering every scene.
struct RuleSwitcherPeer {
    condition: SwitcherCondition,
    session: Option<(zenoh::Session, zenoh::pubsub::Subscriber<()>)>,
    rules: Arc<Mutex<(RuleSwitcher, u64)>>,
    track: Arc<Track>,
    starts: u64,
}

impl RuleSwitcherPeer {
    fn new(condition: SwitcherCondition) -> anyhow::Result<Self> {
        let rules = RuleSwitcher::new(RuleConfig::default())?;
        Ok(Self {
            condition,
            session: None,
            rules: Arc::new(Mutex::new((rules, 0))),
            track: Arc::new(Track::builtin()),
            starts: 0,
        })
    }

    /// Joins or leaves as the condition says for `t` into the run.
    fn follow(&mut self, link: &Link, t: Duration) -> anyhow::Result<()> {
        match (self.condition.up(t), self.session.is_some()) {
            (true, false) => {
                let session = open_session(&link.runtime, &link.endpoint)?;
                let decisions = key(&link.vehicle, Topic::Decision);
                let (rules, track, answering) = (self.rules.clone(), self.track.clone(), session.clone());
                let subscriber = link
                    .runtime
                    .block_on(async {
                        session
                            .declare_subscriber(key(&link.vehicle, Topic::Scene))
                            .callback(move |sample| {
                                let received = Instant::now();
                                let Ok(scene) = lap_proto::decode::<SceneSnapshot>(&sample.payload().to_bytes()) else {
                                    return;
                                };
                                let mut guard = rules.lock().unwrap_or_else(PoisonError::into_inner);
                                let (rules, seq) = &mut *guard;
                                let rule = rules.decide(&scene.ego, &scene.obstacles, &track);
                                *seq += 1;
                                let decision = ModeDecision {
                                    seq: *seq,
                                    scene_seq: scene.seq,
                                    stamp_ns: monotonic_ns(),
                                    mode: rule.mode,
                                    speed: rule.speed,
                                    source: DecisionSource::Rule,
                                    latency_ms: received.elapsed().as_secs_f64() * 1e3,
                                    reasoning: format!("{}, {}", rule.mode_reason, rule.speed_reason),
                                };
                                if let Ok(bytes) = lap_proto::encode(&decision) {
                                    let _ = answering.put(&decisions, bytes).wait();
                                }
                            })
                            .await
                    })
                    .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
                self.session = Some((session, subscriber));
                self.starts += 1;
            }
            (false, true) => self.leave(link)?,
            _ => {}
        }
        Ok(())
    }

    fn leave(&mut self, link: &Link) -> anyhow::Result<()> {
        if let Some((session, subscriber)) = self.session.take() {
            drop(subscriber);
            link.runtime.block_on(async { session.close().await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        }
        Ok(())
    }

    /// Leaves; returns the decisions sent and the starts.
    fn stop(mut self, link: &Link) -> anyhow::Result<(u64, u64)> {
        self.leave(link)?;
        let sent = self.rules.lock().unwrap_or_else(PoisonError::into_inner).1;
        Ok((sent, self.starts))
    }
}
