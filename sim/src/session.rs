//! A session: one world, the ego with its planner, the background drivers, the ego's sensors and the
//! judge of its contacts, stepped together. Races, overtaking runs and the planner bench all drive the
//! world through it, so they cannot differ in how.

use std::path::PathBuf;
use std::sync::Arc;

use lap_planner::arbiter::ArbiterConfig;
use lap_planner::baseline::{CfPp, CfPpConfig};
use lap_planner::clock::monotonic_ns;
use lap_planner::pilot::{Pilot, PilotConfig};
use lap_planner::plan::ConfigError;
use lap_planner::plan::{Decision, PlanStats};
use lap_planner::planner::Planner;
use lap_planner::reference::SpeedEnvelope;
use lap_planner::sa::Recording;
use lap_planner::scene::snapshot;
use lap_proto::{
    ControlCommand, EgoState, Mode, ModeDecision, Obstacle, SceneSnapshot, SpeedCommand, Trajectory, Trigger,
};
use serde::Serialize;

use crate::fault::{Judge, RssParams};
use crate::perception::Perception;
use crate::setup::{PlannerKind, RDA_RATE_HZ, RaceConfig, reference_speed};
use crate::switcher::Switcher;
use crate::traffic::{Traffic, TrafficDriver};
use crate::world::World;

/// The ego's planner, behind one call.
#[derive(Debug)]
// One per session, never moved in a loop: the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
enum Ego {
    CfPp(CfPp),
    /// LAP's planner under a fixed `decision`, replanning every `every` ticks and holding its command in
    /// between; `blind` hides the obstacles from it (Optimistic).
    Lap {
        planner: Planner,
        decision: Decision,
        blind: bool,
        every: u64,
        tick: u64,
        held: Option<(ControlCommand, PlanStats)>,
    },
    /// LAP: the planner under the decision its arbiter has in force, from the switcher's answers.
    Switched(Box<Switched>),
}

/// LAP's pilot, as planner-svc runs it, on the simulator's clock: its scenes go to the switcher, at
/// most one in flight (a newer scene waiting replaces an older one), and each answer reaches the pilot
/// when its latency has passed.
#[derive(Debug)]
struct Switched {
    pilot: Pilot,
    switcher: Arc<Switcher>,
    decision_seq: u64,
    /// The decision on its way, and when it lands (simulator ns).
    in_flight: Option<(u64, ModeDecision)>,
    /// The newest scene triggered while a decision was in flight.
    waiting: Option<SceneSnapshot>,
    /// Decisions the policy could not make itself (e.g. an unusable LLM answer).
    fallbacks: u64,
    /// The engine's time over its decisions, ns.
    switcher_ns: u64,
    /// Each step's inputs and outputs, when recorded.
    log: Option<Vec<PilotStep>>,
}

/// One step of LAP's pilot: what planner-svc would take in for it and send out (`Session::record_pilot`).
#[derive(Debug, Clone, PartialEq)]
pub struct PilotStep {
    /// The switcher's decision that landed by this step, offered before its plan.
    pub offered: Option<ModeDecision>,
    pub ego: EgoState,
    pub obstacles: Vec<Obstacle>,
    pub control: ControlCommand,
    pub trajectory: Trajectory,
    /// The scene a trigger sent this step.
    pub scene: Option<SceneSnapshot>,
}

impl Switched {
    fn step(&mut self, ego: &EgoState, obstacles: &[Obstacle]) -> (ControlCommand, PlanStats) {
        let now = ego.stamp_ns;
        let mut offered = None;
        if let Some((_, decision)) = self.in_flight.take_if(|(lands, _)| *lands <= now) {
            // A refusal is counted by the arbiter.
            let _ = self.pilot.offer(now, &decision);
            offered = Some(decision);
            if let Some(scene) = self.waiting.take() {
                self.ask(scene, now);
            }
        }
        let tick = self.pilot.tick(now, ego, obstacles, || {});
        let plan = self.pilot.plan();
        let (control, stats) = (plan.control, plan.stats);
        if let Some(log) = &mut self.log {
            let (ego, obstacles, trajectory, scene) =
                (*ego, obstacles.to_vec(), plan.trajectory.clone(), tick.scene.clone());
            log.push(PilotStep { offered, ego, obstacles, control, trajectory, scene });
        }
        if let Some(scene) = tick.scene {
            match self.in_flight {
                None => self.ask(scene, now),
                Some(_) => self.waiting = Some(scene),
            }
        }
        (control, stats)
    }

    /// Asks the switcher about `scene` at `now`; the answer lands after the time it took.
    fn ask(&mut self, scene: SceneSnapshot, now: u64) {
        let (mut record, lands_after) = self.switcher.decide(&scene);
        self.fallbacks += u64::from(record.fallback.is_some());
        self.switcher_ns += (record.latency_ms * 1e6) as u64;
        let lands = now.saturating_add(lands_after);
        // From the scene: a scene that waited for the one before it has aged meanwhile.
        record.latency_ms = lands.saturating_sub(scene.stamp_ns) as f64 / 1e6;
        self.decision_seq += 1;
        record.seq = self.decision_seq;
        self.in_flight = Some((lands, record.decision(&scene)));
    }
}

/// LAP's planner for `config`, and the v* it tracks (at `config.planning_grip`).
fn lap_planner(config: &RaceConfig) -> Result<(Planner, Arc<SpeedEnvelope>), ConfigError> {
    let (track, car) = (&config.track, &config.car);
    let planned = Arc::new(reference_speed(track, &car.with_grip_share(config.planning_grip), config.reference));
    let (fd, sa) = (config.fd.clone(), config.sa.clone());
    let planner = Planner::new(track.clone(), planned.clone(), car.clone(), fd, sa, monotonic_ns)?;
    Ok((planner, planned))
}

impl Ego {
    /// The planner `config` asks for: CF-PP tracks `reference`, LAP's planners their own v* at
    /// `config.planning_grip`.
    fn new(config: &RaceConfig, reference: &Arc<SpeedEnvelope>) -> Result<Self, ConfigError> {
        let (track, car) = (&config.track, &config.car);
        let lap = |mode, blind, rate_hz: f64| {
            Self::lap(config, Decision { mode, speed: SpeedCommand::Keep }, blind, rate_hz, false)
        };
        let alone = |mode| Self::lap(config, Decision { mode, speed: SpeedCommand::Keep }, false, config.rate_hz, true);
        match config.planner {
            PlannerKind::CfPp => {
                Ok(Ego::CfPp(CfPp::new(track.clone(), reference.clone(), car.clone(), CfPpConfig::default())))
            }
            PlannerKind::Fd => lap(Mode::Fd, false, config.rate_hz),
            PlannerKind::Sa => lap(Mode::Sa, false, config.rate_hz),
            PlannerKind::FdAlone => alone(Mode::Fd),
            PlannerKind::SaAlone => alone(Mode::Sa),
            PlannerKind::Rda => lap(Mode::Sa, false, RDA_RATE_HZ),
            PlannerKind::Optimistic => lap(Mode::Fd, true, config.rate_hz),
            PlannerKind::Lap => {
                let switcher = config.switcher.clone().ok_or(ConfigError::Unset("the lap planner's switcher"))?;
                let (planner, speed) = lap_planner(config)?;
                let arbiter = ArbiterConfig { max_age_ns: switcher.max_age_ns(), ..ArbiterConfig::default() };
                let pilot = Pilot::new(
                    planner,
                    track.clone(),
                    speed,
                    "ego",
                    &PilotConfig { arbiter, ..PilotConfig::default() },
                )?;
                Ok(Ego::Switched(Box::new(Switched {
                    pilot,
                    switcher,
                    decision_seq: 0,
                    in_flight: None,
                    waiting: None,
                    fallbacks: 0,
                    switcher_ns: 0,
                    log: None,
                })))
            }
        }
    }

    fn planner(&mut self) -> Option<&mut Planner> {
        match self {
            Ego::Lap { planner, .. } => Some(planner),
            Ego::Switched(lap) => Some(lap.pilot.planner_mut()),
            Ego::CfPp(_) => None,
        }
    }

    /// LAP's planner under `decision`, replanning at `rate_hz`, each mode by itself when `alone`.
    fn lap(
        config: &RaceConfig,
        decision: Decision,
        blind: bool,
        rate_hz: f64,
        alone: bool,
    ) -> Result<Self, ConfigError> {
        let (planner, _) = lap_planner(config)?;
        let planner = if alone { planner.alone() } else { planner };
        let every = (config.rate_hz / rate_hz).round().max(1.0) as u64;
        Ok(Ego::Lap { planner, decision, blind, every, tick: 0, held: None })
    }

    /// The command for this step, the stats of the plan in force, and whether it was made this step.
    fn command(&mut self, world: &World, obstacles: &[Obstacle]) -> (ControlCommand, Option<PlanStats>, bool) {
        let ego = world.ego_state(0);
        match self {
            Ego::CfPp(p) => (p.step(&ego, obstacles), None, false),
            Ego::Switched(lap) => {
                let (command, stats) = lap.step(&ego, obstacles);
                (command, Some(stats), true)
            }
            Ego::Lap { planner, decision, blind, every, tick, held } => {
                let due = *tick % *every == 0;
                *tick += 1;
                if let Some((command, stats)) = held.filter(|_| !due) {
                    return (ControlCommand { stamp_ns: ego.stamp_ns, ..command }, Some(stats), false);
                }
                let seen = if *blind { &[][..] } else { obstacles };
                let plan = planner.step(ego.stamp_ns, &ego, seen, *decision);
                *held = Some((plan.control, plan.stats));
                (plan.control, Some(plan.stats), true)
            }
        }
    }
}

/// The world, its drivers and the buffers they reuse.
#[derive(Debug)]
pub struct Session {
    world: World,
    ego: Ego,
    traffic: Traffic,
    /// v* of the background cars (full grip: their speed fractions keep them well inside it).
    traffic_speed: Arc<SpeedEnvelope>,
    /// What the ego's sensors report of the other cars.
    perception: Perception,
    judge: Judge,
    sensor_range: f64,
    commands: Vec<ControlCommand>,
    obstacles: Vec<Obstacle>,
    last_stats: Option<PlanStats>,
    /// Whether `last_stats` is of a plan made in the last step.
    planned: bool,
    plans: PlanCounts,
    /// The planner's time over the plans made, ns.
    planner_ns: u64,
    /// Where subproblems SA failed on are written.
    dump_failures: Option<PathBuf>,
}

/// What LAP's planner did over a session, step by step (zero for CF-PP).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct PlanCounts {
    pub plans: u64,
    /// Plans published by SA.
    pub sa: u64,
    /// Plans that replaced the chosen mode's after it failed the safety check.
    pub replaced: u64,
    /// Plans that failed the safety check (every alternative did too).
    pub unsafe_plans: u64,
    /// Primal solves SA's solver gave up on.
    pub sa_failed_solves: u64,
    /// LAP only: switcher decisions the arbiter accepted, and dropped (stale, out of order).
    pub decisions: u64,
    pub decisions_dropped: u64,
    /// LAP only: decisions the switcher's policy could not make itself (it fell back to the next one).
    pub decision_fallbacks: u64,
    /// LAP only: episodes of the arbiter's safety override to SA.
    pub overrides: u64,
}

/// The time the ego's planning took, ns: the planner's over the plans made (a held plan counted once),
/// LAP's switcher's over its decisions (the engine's own time, whatever latency the run charges). Kept
/// apart from [`PlanCounts`], which a run repeats exactly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Compute {
    pub planner_ns: u64,
    pub switcher_ns: u64,
}

impl Compute {
    /// Both together, s.
    pub fn total_s(&self) -> f64 {
        (self.planner_ns + self.switcher_ns) as f64 / 1e9
    }
}

impl Session {
    /// The ego at `ego` = (arc length, offset, speed), each background car at its arc length;
    /// `reference` is the full-grip v* of `config` (CF-PP's and the traffic's).
    pub fn new(
        config: &RaceConfig,
        reference: Arc<SpeedEnvelope>,
        ego: (f64, f64, f64),
        traffic: Vec<(f64, TrafficDriver)>,
    ) -> Result<Self, ConfigError> {
        config.traffic.validate().map_err(ConfigError::Invalid)?;
        config.perception.validate().map_err(ConfigError::Invalid)?;
        let mut world = World::new(config.track.clone(), 1.0 / config.rate_hz);
        world.add_car(config.car.clone(), ego.0, ego.1, ego.2);
        let (starts, drivers): (Vec<f64>, Vec<TrafficDriver>) = traffic.into_iter().unzip();
        let traffic = Traffic::new(drivers, &config.traffic, &reference);
        for (&s, driver) in starts.iter().zip(traffic.drivers()) {
            world.add_car(config.car.clone(), s, driver.lane_d, driver.desired_speed(s, &reference));
        }
        let mut ego = Ego::new(config, &reference)?;
        if let (Some(planner), Some(_)) = (ego.planner(), &config.dump_failures) {
            planner.sa().record(Recording::Failures);
        }
        Ok(Self {
            ego,
            plans: PlanCounts::default(),
            planner_ns: 0,
            dump_failures: config.dump_failures.clone(),
            commands: vec![ControlCommand::coast(0); starts.len() + 1],
            obstacles: Vec::with_capacity(starts.len()),
            traffic,
            traffic_speed: reference,
            perception: Perception::new(config.perception, config.traffic.seed),
            judge: Judge::new(RssParams::for_grip(config.car.grip_long)),
            sensor_range: config.sensor_range,
            last_stats: None,
            planned: false,
            world,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// A copy of this session from now on, its ego driven by LAP's planner (fresh, at `config`'s rate)
    /// under `decision`: the oracle's rollouts of each command from the same moment.
    pub fn branch(&self, config: &RaceConfig, decision: Decision) -> Result<Self, ConfigError> {
        self.branch_planning_at(config, decision, config.rate_hz)
    }

    /// [`Session::branch`] with the planner replanning at `plan_hz` (its command held in between).
    pub fn branch_planning_at(
        &self,
        config: &RaceConfig,
        decision: Decision,
        plan_hz: f64,
    ) -> Result<Self, ConfigError> {
        Ok(Self {
            world: self.world.clone(),
            ego: Ego::lap(config, decision, false, plan_hz, false)?,
            traffic: self.traffic.clone(),
            traffic_speed: self.traffic_speed.clone(),
            perception: self.perception.clone(),
            judge: self.judge.clone(),
            sensor_range: self.sensor_range,
            commands: self.commands.clone(),
            obstacles: Vec::with_capacity(self.obstacles.capacity()),
            last_stats: None,
            planned: false,
            plans: PlanCounts::default(),
            planner_ns: 0,
            dump_failures: None,
        })
    }

    /// Another future of this session from now: the other drivers' hidden characters and surprise
    /// schedules and the ego's perception errors drawn again from `seed`; what can be seen stays.
    pub fn redraw_future(&mut self, config: &RaceConfig, seed: u64) {
        self.traffic.redraw(&config.traffic, self.world.time(), seed, &self.traffic_speed);
        self.perception = Perception::new(config.perception, seed);
    }

    /// Gives LAP's planner under a fixed decision another one (no effect on the other planners).
    pub fn set_decision(&mut self, decision: Decision) {
        if let Ego::Lap { decision: held, .. } = &mut self.ego {
            *held = decision;
        }
    }

    /// The ego's SA planner (LAP's planners only), e.g. to record its subproblems.
    pub fn sa_planner(&mut self) -> Option<&mut lap_planner::sa::SaPlanner> {
        self.ego.planner().map(Planner::sa)
    }

    /// What LAP's planner did so far.
    pub fn plans(&self) -> PlanCounts {
        match &self.ego {
            Ego::Switched(lap) => {
                let arbiter = lap.pilot.arbiter().counters();
                PlanCounts {
                    decisions: arbiter.applied,
                    decisions_dropped: arbiter.dropped.total(),
                    decision_fallbacks: lap.fallbacks,
                    overrides: arbiter.overrides,
                    ..self.plans
                }
            }
            _ => self.plans,
        }
    }

    /// The time the ego's planning took so far.
    pub fn compute(&self) -> Compute {
        let switcher_ns = match &self.ego {
            Ego::Switched(lap) => lap.switcher_ns,
            _ => 0,
        };
        Compute { planner_ns: self.planner_ns, switcher_ns }
    }

    /// The stats of the plan the ego drove by in the last step (LAP's planners only).
    pub fn last_stats(&self) -> Option<&PlanStats> {
        self.last_stats.as_ref()
    }

    /// The stats of the plan made in the last step; none when the step held an earlier plan's command.
    pub fn planned(&self) -> Option<&PlanStats> {
        self.last_stats.as_ref().filter(|_| self.planned)
    }

    /// What the background drivers did.
    pub fn traffic_counts(&self) -> crate::traffic::TrafficCounts {
        self.traffic.counts()
    }

    /// Records each step of LAP's pilot from now on (for `take_pilot_log`); false for another planner.
    pub fn record_pilot(&mut self) -> bool {
        match &mut self.ego {
            Ego::Switched(lap) => {
                lap.log.get_or_insert_default();
                true
            }
            _ => false,
        }
    }

    /// The pilot's steps recorded so far.
    pub fn take_pilot_log(&mut self) -> Vec<PilotStep> {
        match &mut self.ego {
            Ego::Switched(lap) => lap.log.as_mut().map(std::mem::take).unwrap_or_default(),
            _ => Vec::new(),
        }
    }

    /// The judge of the ego's contacts.
    pub fn judge(&self) -> &Judge {
        &self.judge
    }

    /// What the ego's sensors report now: the other cars in range, with the perception's errors.
    fn sense(&mut self) {
        self.world.obstacles_around(0, self.sensor_range, &mut self.obstacles);
        self.perception.sense(self.world.time(), self.world.cars().len(), &mut self.obstacles);
    }

    /// Plans for every car and advances the world by one step.
    pub fn step(&mut self) {
        self.sense();
        let (command, stats, fresh) = self.ego.command(&self.world, &self.obstacles);
        self.last_stats = stats;
        self.planned = fresh;
        if let Some(stats) = stats {
            self.count(&stats, fresh);
        }
        self.step_with(command);
    }

    /// The scene planner-svc would send for the ego now (periodic, under `decision`), with `planned` as
    /// the planner's v*.
    pub fn scene(&mut self, seq: u64, planned: &SpeedEnvelope, decision: Decision) -> SceneSnapshot {
        let stamp_ns = self.world.stamp_ns();
        let track = self.world.track().clone();
        let (ego, obstacles) = self.ego_view();
        snapshot(seq, stamp_ns, "ego", Trigger::Periodic, &ego, obstacles, &track, planned, decision)
    }

    /// What the ego's sensors give a planner now: its state and the cars in range.
    pub fn ego_view(&mut self) -> (lap_proto::EgoState, &[Obstacle]) {
        self.sense();
        (self.world.ego_state(0), &self.obstacles)
    }

    /// Advances the world by one step with the ego driven by `ego_command` (a planner elsewhere: the live
    /// mode), the background drivers by their own.
    pub fn step_with(&mut self, ego_command: ControlCommand) {
        self.commands[0] = ego_command;
        self.traffic.commands(&self.world, &self.traffic_speed, &mut self.commands);
        self.world.step(&self.commands);
        self.judge.observe(&self.world);
    }

    /// Counts the plan in force, its time if it was `fresh`ly made.
    fn count(&mut self, stats: &PlanStats, fresh: bool) {
        self.planner_ns += if fresh { stats.solve_ns } else { 0 };
        let p = &mut self.plans;
        p.plans += 1;
        p.sa += u64::from(stats.mode == Mode::Sa);
        p.replaced += u64::from(stats.replaced);
        p.unsafe_plans += u64::from(!stats.passed_check());
        p.sa_failed_solves += stats.failed_solves as u64;
        if let (Some(dir), Some(planner)) = (&self.dump_failures, self.ego.planner()) {
            for (k, failed) in planner.sa().take_recorded().into_iter().enumerate() {
                let path = dir.join(format!("sa-failure-{}-{k}.json", self.world.ego_state(0).stamp_ns));
                let written = serde_json::to_vec_pretty(&failed)
                    .map_err(std::io::Error::other)
                    .and_then(|b| std::fs::write(&path, b));
                if let Err(e) = written {
                    eprintln!("could not write {}: {e}", path.display());
                }
            }
        }
    }
}
