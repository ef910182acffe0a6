//! One pilot in the service and the simulator: planner-svc on the vehicle's clock, fed over Zenoh what
//! the simulator's LAP pilot took in (its ego states, the cars it saw, the switcher's decisions as they
//! landed), sends the same scenes, applies the same decisions and plans the same trajectories, to the bit.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, channel};
use std::time::Duration;

use lap_planner::track::Track;
use lap_proto::keys::key;
use lap_proto::{ObstacleList, PlannerStatus, SceneSnapshot, Topic, Trajectory, VehicleId};
use lap_sim::session::{PilotStep, Session};
use lap_sim::setup::{self, PlannerKind, RaceConfig};
use lap_sim::switcher::{Switcher, SwitcherSetup};
use lap_sim::traffic::{TrafficConfig, TrafficDriver};
use lap_svc::settings::{ZenohArgs, ZenohMode, private_endpoint};
use planner_svc::config::{PlannerClock, ServiceConfig};
use zenoh::Wait;

use crate::switcher::runtime;

/// `steps` steps (100 Hz) of the simulator's LAP on the builtin circuit among 10 cars, its pilot recorded step
/// by step.
fn simulated(steps: usize) -> (Vec<PilotStep>, lap_sim::session::PlanCounts) {
    let track = Arc::new(Track::builtin());
    let mut race = RaceConfig::new(track.clone());
    race.planner = PlannerKind::Lap;
    race.traffic = TrafficConfig { count: 10, seed: 1, ..TrafficConfig::default() };
    race.switcher = Some(Arc::new(Switcher::new(&SwitcherSetup::default()).expect("the rag switcher")));
    let reference = Arc::new(setup::reference_speed(&track, &race.car, race.reference));
    let traffic = TrafficDriver::spawn(&race.traffic, track.length(), 0.0);
    let start = (0.0, 0.0, reference.speed_at(0.0));
    let mut sim = Session::new(&race, reference, start, traffic).expect("a session");
    assert!(sim.record_pilot(), "the lap planner's pilot records");
    for _ in 0..steps {
        sim.step();
    }
    (sim.take_pilot_log(), sim.plans())
}

/// What a subscription to `topic` of `vehicle` receives, decoded.
fn subscribe<M: lap_proto::Message + Send + 'static>(
    session: &zenoh::Session,
    vehicle: &VehicleId,
    topic: Topic,
) -> (zenoh::pubsub::Subscriber<()>, Receiver<M>) {
    let (tx, rx) = channel();
    let subscriber = session
        .declare_subscriber(key(vehicle, topic))
        .callback(move |sample| {
            if let Ok(message) = lap_proto::decode::<M>(&sample.payload().to_bytes()) {
                let _ = tx.send(message);
            }
        })
        .wait()
        .expect("subscribes");
    (subscriber, rx)
}

#[test]
fn planner_svc_on_the_vehicles_clock_plans_what_the_simulators_pilot_plans_to_the_bit() {
    let (log, counts) = simulated(3000);
    let offered = log.iter().filter(|s| s.offered.is_some()).count();
    let scenes: Vec<&SceneSnapshot> = log.iter().filter_map(|s| s.scene.as_ref()).collect();
    // The stretch exercises both modes and the switcher.
    assert!(counts.sa > 100 && counts.sa < counts.plans && offered >= 10 && scenes.len() >= 10, "{counts:?}");

    let runtime = runtime();
    let endpoint = private_endpoint("pilot").expect("a private endpoint");
    let zenoh = ZenohArgs { mode: ZenohMode::Peer, listen: vec![endpoint.clone()], ..ZenohArgs::default() };
    let config = ServiceConfig { clock: PlannerClock::Vehicle, zenoh, ..ServiceConfig::default() };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let service = runtime.spawn(planner_svc::service::run_on(config, None, async {
        let _ = stopped.await;
    }));
    let peer = ZenohArgs { mode: ZenohMode::Client, connect: vec![endpoint], ..ZenohArgs::default() };
    // Until the service listens.
    let session = (0..300)
        .find_map(|_| {
            let opened = zenoh::open(peer.to_config().expect("config")).wait().ok();
            opened.or_else(|| {
                std::thread::sleep(Duration::from_millis(100));
                None
            })
        })
        .expect("the simulator's session");
    let vehicle = VehicleId::new("ego").expect("an id");
    let (_trajectories, trajectories) = subscribe::<Trajectory>(&session, &vehicle, Topic::Trajectory);
    let (_scenes, sent_scenes) = subscribe::<SceneSnapshot>(&session, &vehicle, Topic::Scene);
    let (_statuses, statuses) = subscribe::<PlannerStatus>(&session, &vehicle, Topic::Status);
    let publisher = |topic| session.declare_publisher(key(&vehicle, topic)).wait().expect("a publisher");
    let (decisions, obstacles, egos) = (publisher(Topic::Decision), publisher(Topic::Obstacles), publisher(Topic::Ego));
    // Up on both sides before the first state: the service's subscriptions match these publishers, and a
    // status reaching this session's subscriptions (declared before it) says the service sees them.
    let matched = |p: &zenoh::pubsub::Publisher| p.matching_status().wait().is_ok_and(|m| m.matching());
    let up = (0..300).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        [&decisions, &obstacles, &egos].into_iter().all(matched) && statuses.try_recv().is_ok()
    });
    assert!(up, "planner-svc's subscriptions and this session's meet");

    // Step by step, as the simulator's pilot took them: the decision that landed, the cars, the state.
    let put = |publisher: &zenoh::pubsub::Publisher, bytes: Vec<u8>| publisher.put(bytes).wait().expect("a put");
    let mut differ = Vec::new();
    for (k, step) in log.iter().enumerate() {
        if let Some(decision) = &step.offered {
            put(&decisions, lap_proto::encode(decision).expect("encodes"));
        }
        let list = ObstacleList { stamp_ns: step.ego.stamp_ns, obstacles: step.obstacles.clone() };
        put(&obstacles, lap_proto::encode(&list).expect("encodes"));
        put(&egos, lap_proto::encode(&step.ego).expect("encodes"));
        let planned = trajectories.recv_timeout(Duration::from_secs(30)).expect("the step's trajectory");
        assert_eq!(planned.stamp_ns, step.ego.stamp_ns, "step {k}: the trajectory answers its state");
        let bytes = |t: &Trajectory| lap_proto::encode(t).expect("encodes");
        if bytes(&planned) != bytes(&step.trajectory) {
            differ.push(k);
        }
    }
    let _ = stop.send(());
    let report = runtime.block_on(service).expect("joins").expect("planner-svc ran");
    let first: Vec<_> = differ.iter().take(10).collect();
    assert!(differ.is_empty(), "{} of {} steps' trajectories differ, first {first:?}", differ.len(), log.len());
    assert_eq!((report.decisions_applied, report.decisions_dropped), (counts.decisions, counts.decisions_dropped));
    assert_eq!(report.planned as usize, log.len(), "every state planned once");
    // The same scenes, field for field.
    let sent: Vec<SceneSnapshot> = sent_scenes.try_iter().collect();
    let expected: Vec<Vec<u8>> = scenes.iter().map(|s| lap_proto::encode(*s).expect("encodes")).collect();
    let got: Vec<Vec<u8>> = sent.iter().map(|s| lap_proto::encode(s).expect("encodes")).collect();
    assert_eq!(got.len(), expected.len(), "as many scenes");
    assert!(got == expected, "the service's scenes are the simulator's");
}
