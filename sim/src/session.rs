//! A session: one world, the ego with its planner, the background drivers, stepped together. Races,
//! overtaking runs and the planner bench all drive the world through it, so they cannot differ in how.

use std::sync::Arc;

use lap_planner::baseline::{CfPp, CfPpConfig};
use lap_planner::clock::monotonic_ns;
use lap_planner::fd::FdConfigError;
use lap_planner::planner::{Decision, PlanStats, Planner};
use lap_planner::reference::SpeedEnvelope;
use lap_proto::{ControlCommand, Obstacle};

use crate::race::{PlannerKind, RaceConfig, reference_speed};
use crate::traffic::TrafficDriver;
use crate::world::World;

/// The ego's planner, behind one call.
#[derive(Debug)]
// One per session, never moved in a loop: the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
enum Ego {
    CfPp(CfPp),
    /// LAP's planner; `blind` hides the obstacles from it (Optimistic).
    Lap {
        planner: Planner,
        blind: bool,
    },
}

impl Ego {
    /// The planner `config` asks for: CF-PP tracks `reference`, LAP's planners their own v* at
    /// `config.planning_grip`.
    fn new(config: &RaceConfig, reference: &Arc<SpeedEnvelope>) -> Result<Self, FdConfigError> {
        let (track, car) = (&config.track, &config.car);
        let lap = |blind| -> Result<Self, FdConfigError> {
            let planned = reference_speed(track, &car.with_grip_share(config.planning_grip), config.reference);
            let planner = Planner::new(track.clone(), Arc::new(planned), car.clone(), config.fd.clone(), monotonic_ns)?;
            Ok(Ego::Lap { planner, blind })
        };
        match config.planner {
            PlannerKind::CfPp => {
                Ok(Ego::CfPp(CfPp::new(track.clone(), reference.clone(), car.clone(), CfPpConfig::default())))
            }
            PlannerKind::Fd => lap(false),
            PlannerKind::Optimistic => lap(true),
        }
    }

    fn command(&mut self, world: &World, obstacles: &[Obstacle]) -> (ControlCommand, Option<PlanStats>) {
        let ego = world.ego_state(0);
        match self {
            Ego::CfPp(p) => (p.step(&ego, obstacles), None),
            Ego::Lap { planner, blind } => {
                let seen = if *blind { &[][..] } else { obstacles };
                let plan = planner.step(ego.stamp_ns, &ego, seen, Decision::default());
                (plan.control, Some(plan.stats))
            }
        }
    }
}

/// The world, its drivers and the buffers they reuse.
#[derive(Debug)]
pub struct Session {
    world: World,
    ego: Ego,
    drivers: Vec<TrafficDriver>,
    /// v* of the background cars (full grip: their speed fractions keep them well inside it).
    traffic_speed: Arc<SpeedEnvelope>,
    sensor_range: f64,
    commands: Vec<ControlCommand>,
    obstacles: Vec<Obstacle>,
    last_stats: Option<PlanStats>,
}

impl Session {
    /// The ego at `ego` = (arc length, offset, speed), each background car at its arc length;
    /// `reference` is the full-grip v* of `config` (CF-PP's and the traffic's).
    pub fn new(
        config: &RaceConfig,
        reference: Arc<SpeedEnvelope>,
        ego: (f64, f64, f64),
        traffic: Vec<(f64, TrafficDriver)>,
    ) -> Result<Self, FdConfigError> {
        let mut world = World::new(config.track.clone(), 1.0 / config.rate_hz);
        world.add_car(config.car.clone(), ego.0, ego.1, ego.2);
        let drivers = traffic
            .into_iter()
            .map(|(s, driver)| {
                world.add_car(config.car.clone(), s, driver.lane_d, driver.speed_fraction * reference.speed_at(s));
                driver
            })
            .collect::<Vec<_>>();
        Ok(Self {
            ego: Ego::new(config, &reference)?,
            commands: vec![ControlCommand::coast(0); drivers.len() + 1],
            obstacles: Vec::with_capacity(drivers.len()),
            drivers,
            traffic_speed: reference,
            sensor_range: config.sensor_range,
            last_stats: None,
            world,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The stats of the ego planner's last step (LAP's planners only).
    pub fn last_stats(&self) -> Option<&PlanStats> {
        self.last_stats.as_ref()
    }

    /// Plans for every car and advances the world by one step.
    pub fn step(&mut self) {
        self.world.obstacles_around(0, self.sensor_range, &mut self.obstacles);
        let (command, stats) = self.ego.command(&self.world, &self.obstacles);
        self.commands[0] = command;
        self.last_stats = stats;
        for (k, driver) in self.drivers.iter().enumerate() {
            self.commands[k + 1] = driver.command(&self.world, k + 1, &self.traffic_speed);
        }
        self.world.step(&self.commands);
    }
}
