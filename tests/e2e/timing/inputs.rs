//! planner-svc's inputs over a real Zenoh session: stamps it must not believe, a sender whose clock
//! resets, inputs that stop, and the status that says so.

use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use lap_planner::track::Track;
use lap_proto::keys::key;
use lap_proto::{ControlCommand, EgoState, ObstacleList, PlannerStatus, Trajectory, VehicleId};
use planner_svc::config::ServiceConfig;

use super::live::Running;

const MS: u64 = 1_000_000;

/// The service and what it publishes, as they arrive.
struct Probe {
    running: Running,
    vehicle: VehicleId,
    controls: Receiver<ControlCommand>,
    statuses: Receiver<PlannerStatus>,
    trajectories: Receiver<Trajectory>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn listen<M: lap_proto::Message + Send + 'static>(
    running: &Running,
    vehicle: &VehicleId,
) -> (Receiver<M>, zenoh::pubsub::Subscriber<()>) {
    let (tx, rx) = channel();
    let subscriber = running
        .runtime
        .block_on(async {
            running
                .session
                .declare_subscriber(key(vehicle, M::TOPIC))
                .callback(move |sample| {
                    if let Ok(m) = lap_proto::decode::<M>(&sample.payload().to_bytes()) {
                        let _ = tx.send(m);
                    }
                })
                .await
        })
        .expect("subscribes");
    (rx, subscriber)
}

impl Probe {
    fn start() -> Self {
        let running = Running::start(ServiceConfig::default());
        let vehicle = VehicleId::new("ego").expect("id");
        let (controls, a) = listen::<ControlCommand>(&running, &vehicle);
        let (statuses, b) = listen::<PlannerStatus>(&running, &vehicle);
        let (trajectories, c) = listen::<Trajectory>(&running, &vehicle);
        Self { running, vehicle, controls, statuses, trajectories, _subscribers: vec![a, b, c] }
    }

    /// The ego on the builtin track's straight at 20 m/s, stamped `stamp_ns`.
    fn ego(stamp_ns: u64) -> EgoState {
        crate::ego_on_builtin(stamp_ns, 100.0, 20.0)
    }

    fn put<M: lap_proto::Message>(&self, message: &M) {
        let bytes = lap_proto::encode(message).expect("encodes");
        let key = key(&self.vehicle, M::TOPIC);
        self.running.runtime.block_on(async { self.running.session.put(key, bytes).await }).expect("put");
    }

    /// Publishes an obstacle list (empty: a clear road) and the ego state, both stamped `stamp_ns`.
    fn sense(&self, stamp_ns: u64, obstacles: bool) {
        if obstacles {
            self.put(&ObstacleList { stamp_ns, obstacles: Vec::new() });
        }
        self.put(&Self::ego(stamp_ns));
    }

    /// Waits up to `within` for the command answering the state stamped `stamp_ns`.
    fn answer(&self, stamp_ns: u64, within: Duration) -> Option<ControlCommand> {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.controls.recv_timeout(left) {
                Ok(c) if c.stamp_ns == stamp_ns => return Some(c),
                Ok(_) => continue,
                Err(_) => return None,
            }
        }
    }

    /// Drives 100 Hz states from `from_ns` until one is answered (the peers found each other); returns
    /// the next stamp.
    fn connect(&self, from_ns: u64) -> u64 {
        let mut stamp = from_ns;
        let started = Instant::now();
        loop {
            self.sense(stamp, true);
            if self.answer(stamp, Duration::from_millis(100)).is_some() {
                return stamp + 10 * MS;
            }
            assert!(started.elapsed() < Duration::from_secs(10), "the service never answered");
            stamp += 10 * MS;
        }
    }

    /// Statuses that arrived by now.
    fn drain_statuses(&self) -> Vec<PlannerStatus> {
        self.statuses.try_iter().collect()
    }
}

/// One state stamped an hour ahead is refused as `future`, and the real state after it is planned on.
#[test]
fn a_future_stamp_does_not_lock_the_planner_out() {
    let probe = Probe::start();
    let mut stamp = probe.connect(5_000 * MS);
    probe.sense(stamp + 3_600_000 * MS, true);
    for _ in 0..5 {
        std::thread::sleep(Duration::from_millis(10));
        stamp += 10 * MS;
        probe.sense(stamp, true);
        assert!(probe.answer(stamp, Duration::from_secs(2)).is_some(), "the real state at {stamp} was not planned on");
    }
    let report = probe.running.stop();
    assert_eq!(report.rejected.get("future"), Some(&2), "the ego state and its obstacle list: {report:?}");
}

/// A sender that restarts with its clock back at zero is followed once its new clock is confirmed.
#[test]
fn a_peer_restart_with_a_reset_clock_is_followed() {
    let probe = Probe::start();
    probe.connect(90_000 * MS);
    let confirmations = planner_svc::stamps::CONFIRMATIONS as u64;
    for k in 0..confirmations + 5 {
        std::thread::sleep(Duration::from_millis(10));
        let stamp = 100 * MS + k * 10 * MS;
        probe.sense(stamp, true);
        let answered = probe.answer(stamp, Duration::from_millis(if k + 1 < confirmations { 300 } else { 2_000 }));
        assert_eq!(answered.is_some(), k + 1 >= confirmations, "state {k} after the restart");
    }
    let report = probe.running.stop();
    let count = |code: &str| report.rejected.get(code).copied().unwrap_or(0);
    assert_eq!((count("peer_clock_reset"), count("clock_jump")), (2, 2 * (confirmations - 1)), "{report:?}");
}

/// With the obstacle feed stopped, the planner brakes to a stop in its lane once the last list is older
/// than `obstacles_max_age_s`, and every status says why; with the ego states stopped too, it plans
/// nothing and says `ego_stale` on every tick.
#[test]
fn a_stopped_feed_is_a_driving_state_the_status_names() {
    let probe = Probe::start();
    let max_age = ServiceConfig::default().obstacles_max_age_s;
    let mut stamp = probe.connect(1_000 * MS);
    let track = Track::builtin();
    let lane = track.project(Probe::ego(0).pose.x, Probe::ego(0).pose.y, None).d;
    // Obstacles stop; ego states go on at 100 Hz.
    let stopped = Instant::now();
    let mut braking = None;
    while stopped.elapsed() < Duration::from_secs_f64(max_age + 1.0) {
        std::thread::sleep(Duration::from_millis(10));
        stamp += 10 * MS;
        probe.sense(stamp, false);
        let Some(command) = probe.answer(stamp, Duration::from_secs(2)) else { continue };
        if command.brake > 0.0 && command.throttle == 0.0 && braking.is_none() {
            braking = Some(stopped.elapsed().as_secs_f64());
        }
    }
    let braking = braking.expect("the planner never braked");
    assert!(braking >= 0.8 * max_age, "braked {braking} s after the feed stopped, before the list aged {max_age} s");
    let statuses = probe.drain_statuses();
    let last = statuses.last().expect("statuses");
    assert_eq!(last.basis, "obstacles_stale", "{last:?}");
    let trajectory = probe.trajectories.try_iter().last().expect("trajectories");
    let end = trajectory.points.last().expect("points");
    assert!(end.v < 0.5 * trajectory.points[0].v, "slowing to a stop: {trajectory:?}");
    for p in &trajectory.points {
        let d = track.project(p.x, p.y, None).d;
        assert!((d - lane).abs() < 0.5, "left its lane: d {d} vs {lane}");
    }
    // Ego states stop too: no command, a status each tick.
    let silent = Instant::now();
    std::thread::sleep(Duration::from_secs(1));
    let commands = probe.controls.try_iter().count();
    let stale: Vec<_> = probe.drain_statuses().into_iter().filter(|s| s.basis == "ego_stale").collect();
    let elapsed = silent.elapsed().as_secs_f64();
    let report = probe.running.stop();
    assert!(commands <= 2, "{commands} commands after the ego states stopped");
    // Every tick once the last state aged past ego_max_age_s (0.2 s): 100 Hz over the rest.
    let expected = 100.0 * (elapsed - ServiceConfig::default().ego_max_age_s);
    assert!(stale.len() as f64 > 0.8 * expected, "{} ego_stale statuses, {expected} ticks: {report:?}", stale.len());
}

/// A service that has never had an ego state still publishes its status at its period, saying so.
#[test]
fn the_status_goes_out_with_no_ego_state() {
    let probe = Probe::start();
    std::thread::sleep(Duration::from_secs(2));
    let statuses = probe.drain_statuses();
    let report = probe.running.stop();
    assert!(statuses.iter().all(|s| s.basis == "no_ego"), "{statuses:?}");
    // 10 Hz for the second after Zenoh's peers meet (well under 2 s on loopback).
    assert!(statuses.len() >= 10, "{} statuses in 2 s: {report:?}", statuses.len());
    assert_eq!(report.planned, 0, "{report:?}");
}

/// `planner-svc --probe` (the container's healthcheck) hears a running service's status, with no ego
/// state yet, and says so when none is there.
#[test]
fn the_probe_hears_a_running_service_and_not_an_absent_one() {
    use lap_svc::settings::ZenohArgs;

    let probe = Probe::start();
    let at = |endpoint: String| ServiceConfig {
        zenoh: ZenohArgs { listen: vec![endpoint], ..ZenohArgs::default() },
        ..ServiceConfig::default()
    };
    let runtime = &probe.running.runtime;
    let heard =
        runtime.block_on(planner_svc::service::probe(&at(probe.running.endpoint.clone()), Duration::from_secs(5)));
    assert!(heard.is_ok(), "{heard:?}");
    let nobody = lap_svc::settings::private_endpoint("nobody").expect("an endpoint");
    let absent = runtime.block_on(planner_svc::service::probe(&at(nobody), Duration::from_secs(1)));
    assert!(absent.is_err(), "nothing listens there: {absent:?}");
    probe.running.stop();
}
