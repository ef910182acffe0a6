//! The service's settings: built-in defaults, then a JSON file, then `LAP_*` environment overrides, checked
//! before anything starts. How it joins Zenoh, and the errors, are every LAP service's (`lap_svc::settings`).

use std::path::Path;

use lap_planner::arbiter::ArbiterConfig;
use lap_planner::pilot::PilotConfig;
use lap_svc::settings::{ConfigError, ZenohArgs, one_of, read_json};
use serde::{Deserialize, Serialize};

/// Everything the planner service needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The vehicle this planner drives: keys are `lap/<vehicle>/<topic>`.
    pub vehicle: String,
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// `builtin` or a track file (as `lap --track`).
    pub track: String,
    /// Total width for track files without widths, m.
    pub track_width: f64,
    /// Share of the tyres' grip the planner plans with.
    pub planning_grip: f64,
    /// Scene snapshots to the switcher every this many seconds (and on events).
    pub scene_period_s: f64,
    /// Status every this many seconds.
    pub status_period_s: f64,
    /// A new obstacle within this distance triggers a scene at once, m.
    pub detection_range_m: f64,
    /// Oldest switcher decision accepted (the age of the scene it answers), s. Raise it for a slow
    /// language model; a decision older than its scene's situation steers by a past scene.
    pub decision_max_age_s: f64,
    /// Oldest ego state the service plans from, s, by its own clock since the state arrived: with none
    /// newer, it stops planning (no commands; the vehicle's own watchdog takes over) and its status says
    /// `ego_stale` on every tick.
    pub ego_max_age_s: f64,
    /// Oldest obstacle list the service plans with, s, since it arrived: past it (or with none yet) it
    /// brakes to a stop in its lane, within the grip, around the last list it had (`obstacles_stale`).
    pub obstacles_max_age_s: f64,
    /// Largest lead of an input's stamp over what the sender's clock reads by the service's estimate, s:
    /// a stamp further ahead is refused as `future` (`stamps`).
    pub stamp_future_tolerance_s: f64,
    /// A stamp further back than this behind the last one taken, s, is a clock jump (the sender
    /// restarted): followed once confirmed, refused until then; a smaller step back is `out_of_order`.
    pub stamp_restart_gap_s: f64,
    /// A CPU for the control thread alone (the service's other threads kept off it), or none: the
    /// scheduler places every thread. On a machine shared with other work, it keeps a solve on the
    /// control thread from delaying the threads that carry its command out (`affinity`).
    pub control_cpu: Option<usize>,
    /// Where `/metrics` (Prometheus) and `/healthz` are served, e.g. `127.0.0.1:9464`; none: not served.
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// The clock the pilot plans on: the service's own (a vehicle in real time), or the vehicle's, for a
    /// simulator that waits for each plan.
    pub clock: PlannerClock,
    pub zenoh: ZenohArgs,
    pub carla: CarlaConfig,
}

/// The CARLA ROS bridge's keys, besides `lap/<vehicle>/*`: the service also reads `carla/<role>/odometry`
/// and `carla/<role>/objects` and writes `carla/<role>/vehicle_control_cmd` and `carla/<role>/ackermann_cmd`,
/// CDR-encoded (`lap_proto::ros`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CarlaConfig {
    /// The CARLA role name, e.g. `ego_vehicle`; empty: off.
    pub role: String,
    pub keys: CarlaKeys,
    /// The ROS domain of `rmw_zenoh` keys.
    pub domain_id: u32,
}

impl Default for CarlaConfig {
    fn default() -> Self {
        Self { role: String::new(), keys: CarlaKeys::Ros2dds, domain_id: 0 }
    }
}

/// The clock the pilot's ticks, decisions and scenes are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PlannerClock {
    /// The service's monotonic clock: decisions are taken as they arrive, and SA's solve keeps within a
    /// share of the control period.
    Monotonic,
    /// The vehicle's: a simulator in lockstep (CARLA's synchronous mode, say), which waits for each plan.
    /// A tick's time is its ego state's stamp, a decision is taken at the next ego state, stamps are held
    /// to their order only (a simulator may run faster than real time), and SA's solve has no time
    /// budget: the same inputs give the same plans, to the bit, whatever the machine's load.
    Vehicle,
}

/// Which bridge's keys the CARLA topics take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CarlaKeys {
    /// The topic name as the key, as zenoh-bridge-ros2dds carries it.
    Ros2dds,
    /// rmw_zenoh's key with the domain and type, and its attachment on what the service writes.
    #[value(name = "rmw_zenoh")]
    RmwZenoh,
}

impl CarlaConfig {
    /// The Zenoh key of `topic`, or `None` when CARLA is off.
    pub fn key(&self, topic: lap_proto::ros::CarlaTopic) -> Result<Option<String>, ConfigError> {
        if self.role.is_empty() {
            return Ok(None);
        }
        let bad = |e: lap_proto::ros::BadRole| ConfigError::Invalid("carla.role", e.to_string());
        match self.keys {
            CarlaKeys::Ros2dds => topic.ros2dds_key(&self.role).map(Some).map_err(bad),
            CarlaKeys::RmwZenoh => topic
                .rmw_zenoh_key(self.domain_id, &self.role, &lap_proto::ros::TypeHash::NotSupported)
                .map(Some)
                .map_err(bad),
        }
    }
}

impl Default for ServiceConfig {
    fn default() -> Self {
        // The pilot's defaults are the simulator's too.
        let pilot = PilotConfig::default();
        Self {
            vehicle: "ego".into(),
            rate_hz: 100.0,
            track: "builtin".into(),
            track_width: 10.0,
            planning_grip: 0.92,
            scene_period_s: pilot.scene_period_s,
            status_period_s: 0.1,
            detection_range_m: pilot.detection_range_m,
            decision_max_age_s: pilot.arbiter.max_age_ns as f64 / 1e9,
            ego_max_age_s: 0.2,
            obstacles_max_age_s: 0.5,
            stamp_future_tolerance_s: 0.05,
            stamp_restart_gap_s: 1.0,
            control_cpu: None,
            metrics_listen: None,
            clock: PlannerClock::Monotonic,
            zenoh: ZenohArgs::default(),
            carla: CarlaConfig::default(),
        }
    }
}

impl ServiceConfig {
    /// The pilot's settings: when scenes go out, the oldest decision applied.
    pub fn pilot(&self) -> PilotConfig {
        let max_age_ns = (self.decision_max_age_s * 1e9) as u64;
        PilotConfig {
            scene_period_s: self.scene_period_s,
            detection_range_m: self.detection_range_m,
            arbiter: ArbiterConfig { max_age_ns, ..ArbiterConfig::default() },
        }
    }

    /// Defaults, then `file` (JSON, every field optional), then the `LAP_*` variables in `env`.
    pub fn load(file: Option<&Path>, env: impl IntoIterator<Item = (String, String)>) -> Result<Self, ConfigError> {
        let mut config: Self = read_json(file)?;
        for (name, value) in env {
            config.apply_env(&name, &value)?;
        }
        config.validate()?;
        Ok(config)
    }

    fn apply_env(&mut self, name: &str, value: &str) -> Result<(), ConfigError> {
        let number = |v: &str| v.parse::<f64>().map_err(|e| ConfigError::Env(name.into(), e.to_string()));
        match name {
            "LAP_VEHICLE" => self.vehicle = value.into(),
            "LAP_RATE_HZ" => self.rate_hz = number(value)?,
            "LAP_TRACK" => self.track = value.into(),
            "LAP_CARLA_ROLE" => self.carla.role = value.into(),
            "LAP_CARLA_KEYS" => self.carla.keys = one_of(value).map_err(|e| ConfigError::Env(name.into(), e))?,
            "LAP_CLOCK" => self.clock = one_of(value).map_err(|e| ConfigError::Env(name.into(), e))?,
            "LAP_CONTROL_CPU" => {
                self.control_cpu = match value {
                    "" | "none" => None,
                    cpu => Some(
                        cpu.parse()
                            .map_err(|e: std::num::ParseIntError| ConfigError::Env(name.into(), e.to_string()))?,
                    ),
                }
            }
            "LAP_METRICS_LISTEN" => {
                self.metrics_listen = match value {
                    "" | "none" => None,
                    address => Some(
                        address
                            .parse()
                            .map_err(|e: std::net::AddrParseError| ConfigError::Env(name.into(), e.to_string()))?,
                    ),
                }
            }
            _ => self.zenoh.apply_env(name, value)?,
        }
        Ok(())
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        lap_proto::VehicleId::new(self.vehicle.clone()).map_err(|e| ConfigError::Invalid("vehicle", e.to_string()))?;
        let ranges = [
            ("rate_hz", self.rate_hz, 1.0, 2000.0),
            ("track_width", self.track_width, 2.0, 100.0),
            ("planning_grip", self.planning_grip, 0.3, 1.0),
            ("scene_period_s", self.scene_period_s, 0.01, 60.0),
            ("status_period_s", self.status_period_s, 0.001, 60.0),
            ("detection_range_m", self.detection_range_m, 0.0, 1000.0),
            ("decision_max_age_s", self.decision_max_age_s, 0.01, 600.0),
            ("ego_max_age_s", self.ego_max_age_s, 0.001, 10.0),
            ("obstacles_max_age_s", self.obstacles_max_age_s, 0.001, 10.0),
            ("stamp_future_tolerance_s", self.stamp_future_tolerance_s, 0.0, 10.0),
            ("stamp_restart_gap_s", self.stamp_restart_gap_s, 0.01, 3600.0),
        ];
        if let Some((name, v, lo, hi)) = ranges.iter().find(|(_, v, lo, hi)| !(v.is_finite() && v >= lo && v <= hi)) {
            return Err(ConfigError::Invalid(name, format!("must be within [{lo}, {hi}], got {v}")));
        }
        let period = 1.0 / self.rate_hz;
        for (name, age) in [("ego_max_age_s", self.ego_max_age_s), ("obstacles_max_age_s", self.obstacles_max_age_s)] {
            if age < period {
                return Err(ConfigError::Invalid(
                    name,
                    format!("must be at least the control period ({period} s), got {age}"),
                ));
            }
        }
        if let Some(cpu) = self.control_cpu {
            crate::affinity::check(cpu).map_err(|e| ConfigError::Invalid("control_cpu", e.to_string()))?;
        }
        self.carla.key(lap_proto::ros::CarlaTopic::Odometry)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use lap_svc::settings::{ZenohFlags, ZenohMode};

    use super::*;

    #[test]
    fn defaults_then_file_then_environment() {
        let dir = std::env::temp_dir().join(format!("lap-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let file = dir.join("planner.json");
        std::fs::write(&file, r#"{"vehicle": "car7", "rate_hz": 50, "zenoh": {"connect": ["tcp/127.0.0.1:7447"]}}"#)
            .expect("written");
        let env = [("LAP_RATE_HZ".to_string(), "200".to_string()), ("HOME".into(), "/root".into())];
        let config = ServiceConfig::load(Some(&file), env).expect("valid");
        assert_eq!((config.vehicle.as_str(), config.rate_hz), ("car7", 200.0));
        assert_eq!(config.zenoh.connect, vec!["tcp/127.0.0.1:7447".to_string()]);
        assert_eq!(config.scene_period_s, 1.0);
        assert!(config.zenoh.to_config().is_ok());
    }

    #[test]
    fn zenoh_flags_override_the_settings() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            zenoh: ZenohFlags,
        }
        use clap::Parser;
        let cli = Cli::parse_from([
            "svc",
            "--zenoh-mode",
            "client",
            "--zenoh-connect",
            "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447",
        ]);
        let mut args = ZenohArgs { listen: vec!["tcp/0.0.0.0:7447".into()], ..ZenohArgs::default() };
        cli.zenoh.apply(&mut args);
        assert_eq!((args.mode, args.connect.len()), (ZenohMode::Client, 2));
        assert_eq!(args.listen, vec!["tcp/0.0.0.0:7447".to_string()], "a flag not given keeps the setting");
        assert!(Cli::try_parse_from(["svc", "--zenoh-multicast", "maybe"]).is_err());
    }

    #[test]
    fn carla_keys_follow_the_bridge() {
        use lap_proto::ros::CarlaTopic;
        let off = CarlaConfig::default();
        assert_eq!(off.key(CarlaTopic::Odometry).expect("valid"), None);
        let dds = CarlaConfig { role: "hero".into(), ..CarlaConfig::default() };
        assert_eq!(dds.key(CarlaTopic::Odometry).expect("valid").as_deref(), Some("carla/hero/odometry"));
        let rmw = CarlaConfig { keys: CarlaKeys::RmwZenoh, domain_id: 3, ..dds };
        let key = rmw.key(CarlaTopic::VehicleControlCmd).expect("valid").expect("on");
        assert!(key.starts_with("3/carla/hero/vehicle_control_cmd/") && key.ends_with("TypeHashNotSupported"), "{key}");
    }

    #[test]
    fn bad_settings_are_refused_with_their_name() {
        let bad = [
            r#"{"rate_hz": 0}"#,
            r#"{"vehicle": "no spaces"}"#,
            r#"{"zenoh": {"mode": "satellite"}}"#,
            r#"{"carla": {"role": "ego vehicle"}}"#,
            r#"{"carla": {"role": "ego_vehicle", "keys": "dds"}}"#,
            r#"{"unknown_field": 1}"#,
            r#"{"control_cpu": 100000}"#,
            r#"{"ego_max_age_s": 0.005}"#,
            r#"{"obstacles_max_age_s": -1}"#,
            r#"{"stamp_restart_gap_s": 0}"#,
            r#"{"metrics_listen": "localhost"}"#,
            r#"{"clock": "sundial"}"#,
        ];
        let dir = std::env::temp_dir().join(format!("lap-config-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        for (k, text) in bad.iter().enumerate() {
            let file = dir.join(format!("{k}.json"));
            std::fs::write(&file, text).expect("written");
            assert!(ServiceConfig::load(Some(&file), []).is_err(), "{text}");
        }
        for (name, value) in [
            ("LAP_RATE_HZ", "fast"),
            ("LAP_ZENOH_MODE", "satellite"),
            ("LAP_CARLA_KEYS", "dds"),
            ("LAP_METRICS_LISTEN", ":9464"),
            ("LAP_CLOCK", "sundial"),
        ] {
            let err = ServiceConfig::load(None, [(name.to_string(), value.to_string())]).expect_err(value);
            assert!(matches!(err, ConfigError::Env(..)) && err.to_string().contains(name), "{err}");
        }
    }
}
