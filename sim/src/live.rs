//! Live mode: the planner runs as the real service over Zenoh (`planner_svc::service`) and the simulator is
//! its peer, publishing the ego state and the obstacles on the vehicle's keys and applying the control
//! commands it receives, as a CARLA bridge would.
//!
//! The simulator steps in lockstep: it publishes, waits for the command that answers this ego state (its
//! stamp), then steps. The service ticks on its own clock, so the race runs at the service's rate; once
//! connected, a command that does not come within `reply_timeout` ends the race.

use std::time::{Duration, Instant};

use lap_proto::keys::key;
use lap_proto::{ControlCommand, ObstacleList, Topic, VehicleId};
use planner_svc::config::{ServiceConfig, ZenohArgs};
use planner_svc::service::{self, Report};
use serde::Serialize;

use crate::race::{self, RaceConfig, RaceResult};

/// How long the first state may wait for the peers to connect, and how often it is sent again meanwhile.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
const RESEND: Duration = Duration::from_millis(100);

/// A live race's settings.
#[derive(Debug, Clone)]
pub struct LiveConfig {
    pub race: RaceConfig,
    pub service: ServiceConfig,
    /// Loopback port the service listens on and the simulator connects to.
    pub port: u16,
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

/// Runs the service and the simulator over Zenoh on loopback and races.
pub fn race(config: &LiveConfig) -> anyhow::Result<LiveResult> {
    anyhow::ensure!(config.race.track.name() == "builtin", "the live mode races the built-in circuit");
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let endpoint = format!("tcp/127.0.0.1:{}", config.port);
    let mut service_config = config.service.clone();
    service_config.zenoh = ZenohArgs { listen: vec![endpoint.clone()], ..service_config.zenoh };
    service_config.track = "builtin".into();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let service = runtime.spawn(service::run(service_config, async {
        let _ = stop_rx.await;
    }));

    let vehicle = VehicleId::new(config.service.vehicle.clone())?;
    let zenoh = ZenohArgs { connect: vec![endpoint], ..ZenohArgs::default() };
    let zenoh_config = zenoh.to_config()?;
    let session =
        runtime.block_on(async { zenoh::open(zenoh_config).await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<(ControlCommand, Instant)>(1024);
    let control_key = key(&vehicle, Topic::Control);
    let _controls = runtime
        .block_on(async {
            session
                .declare_subscriber(control_key)
                .callback(move |sample| {
                    if let Ok(c) = lap_proto::decode::<ControlCommand>(&sample.payload().to_bytes()) {
                        let _ = tx.try_send((c, Instant::now()));
                    }
                })
                .await
        })
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let (ego_key, obstacles_key) = (key(&vehicle, Topic::Ego), key(&vehicle, Topic::Obstacles));
    let mut latencies = Vec::new();
    let mut timeouts = 0;
    let (result, _) = race::run_with(
        &config.race,
        |_| {},
        |sim| {
            let (ego, obstacles) = sim.ego_view();
            let list = ObstacleList { stamp_ns: ego.stamp_ns, obstacles: obstacles.to_vec() };
            let (Ok(ego_bytes), Ok(list_bytes)) = (lap_proto::encode(&ego), lap_proto::encode(&list)) else {
                return false;
            };
            let publish = || {
                runtime.block_on(async {
                    session.put(&obstacles_key, list_bytes.clone()).await.is_ok()
                        && session.put(&ego_key, ego_bytes.clone()).await.is_ok()
                })
            };
            // Until the first reply the peers may still be finding each other: the state is published again
            // every `RESEND` for up to `CONNECT_TIMEOUT`.
            let connected = !latencies.is_empty();
            let wait = if connected { config.reply_timeout } else { CONNECT_TIMEOUT };
            let mut sent = Instant::now();
            if !publish() {
                return false;
            }
            let deadline = sent + wait;
            loop {
                let now = Instant::now();
                if now >= deadline {
                    timeouts += 1;
                    return false;
                }
                let left = if connected { deadline - now } else { RESEND.min(deadline - now) };
                match rx.recv_timeout(left) {
                    Ok((command, at)) if command.stamp_ns == ego.stamp_ns => {
                        latencies.push(at.duration_since(sent).as_secs_f64() * 1e6);
                        sim.step_with(command);
                        return true;
                    }
                    Ok(_) => continue,
                    Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return false,
                    Err(_) if !connected => {
                        sent = Instant::now();
                        if !publish() {
                            return false;
                        }
                    }
                    Err(_) => {}
                }
            }
        },
    )?;
    let _ = stop_tx.send(());
    let report = runtime.block_on(service)??;
    runtime.block_on(async { session.close().await }).map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    latencies.sort_by(f64::total_cmp);
    let at = |q: f64| latencies.get(((latencies.len() as f64 * q) as usize).min(latencies.len().saturating_sub(1)));
    Ok(LiveResult {
        race: result,
        service: report,
        latency_p50_us: at(0.5).copied().unwrap_or(0.0),
        latency_p99_us: at(0.99).copied().unwrap_or(0.0),
        replies: latencies.len(),
        timeouts,
    })
}
