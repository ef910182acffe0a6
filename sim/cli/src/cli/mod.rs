//! The `lap` command line: `args` holds the argument types, this module runs the commands they parse
//! into and prints their results. `main` only parses and reports.

mod args;

pub use args::*;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lap_planner::plan::Decision;
use lap_planner::track::Track;
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use lap_sim::experiments::Entrant;
use lap_sim::overtake::{self, OvertakeConfig};
use lap_sim::race;
use lap_sim::setup::{self, PlannerKind, RaceConfig, ReferenceKind};
use lap_sim::switcher::SwitcherSetup;
use lap_sim::{bench, plot};

/// Runs the parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Race(args) => race_cmd(args),
        Command::Overtake(args) => overtake_cmd(args),
        Command::Experiences(args) => experiences_cmd(args),
        Command::Commonroad(args) => commonroad_cmd(args),
        Command::Eval { command } => eval_cmd(command),
        Command::Track { command: TrackCommand::Info(args) } => track_info(args),
        Command::Bench { command: BenchCommand::Planner(args) } => {
            let mode = match args.mode {
                BenchMode::Fd => lap_proto::Mode::Fd,
                BenchMode::Sa => lap_proto::Mode::Sa,
            };
            let figures = bench::planner(args.track.load()?, mode, &args.obstacles, args.steps)?;
            print_json_or(&figures, args.json, || {
                let rows: Vec<String> = figures
                    .rows
                    .iter()
                    .map(|r| {
                        format!(
                            "  {:>3} obstacles: p50 {:.0} us, p99 {:.0} us, max {:.0} us, {:.1} iterations",
                            r.obstacles, r.p50_us, r.p99_us, r.max_us, r.mean_iterations
                        )
                    })
                    .collect();
                format!(
                    "{} step on {}, horizon {} x {} s, {} paths x {} speeds:\n{}",
                    figures.mode,
                    figures.track,
                    figures.horizon_steps,
                    figures.horizon_s / figures.horizon_steps as f64,
                    figures.paths,
                    figures.speed_levels,
                    rows.join("\n")
                )
            })
        }
        Command::Bench { command: BenchCommand::Live(args) } => {
            let race = RaceConfig { rate_hz: args.rate_hz, ..builtin_race(args.traffic, args.seed, &args.drivers) };
            let conditions =
                if args.switcher.is_empty() { crate::live::SwitcherCondition::ALL.to_vec() } else { args.switcher };
            let config = crate::live::BenchConfig {
                race,
                service: planner_svc::config::ServiceConfig {
                    rate_hz: args.rate_hz,
                    control_cpu: control_cpu(&args.control_cpu)?,
                    ..Default::default()
                },
                seconds: args.seconds,
                conditions,
            };
            let figures = crate::live::bench(&config)?;
            print_json_or(&figures, args.json, || {
                let rows: Vec<String> = figures
                    .conditions
                    .iter()
                    .map(|c| {
                        format!(
                            "  {:?}: {} ticks, {} deadline misses, {}/{} steps answered, latency p50 {:.0} us p99 {:.0} us, tick p50 {:.0} us p99 {:.0} us, {} decisions applied",
                            c.condition,
                            c.service.ticks,
                            c.service.deadline_misses,
                            c.answered,
                            c.steps,
                            c.latency_p50_us,
                            c.latency_p99_us,
                            c.service.tick_p50_us,
                            c.service.tick_p99_us,
                            c.service.decisions_applied
                        )
                    })
                    .collect();
                format!("live bench at {} Hz, {} cars:\n{}", figures.rate_hz, figures.traffic, rows.join("\n"))
            })
        }
        Command::Bench { command: BenchCommand::Switcher(args) } => {
            let config = crate::switcher_bench::SwitcherBenchConfig {
                experiences: args.experiences,
                queries: args.queries,
                decisions: args.decisions,
                models: args.models.as_deref().map(lap_switcher::embed::ModelFiles::unpacked_wheels),
                llm: args.llm,
                llm_decisions: args.llm_decisions.max(1),
            };
            let figures = crate::switcher_bench::bench(&config)?;
            print_json_or(&figures, args.json, || serde_json::to_string_pretty(&figures).unwrap_or_default())
        }
        Command::Bench { command: BenchCommand::SwitcherLoad(args) } => {
            let config = crate::switcher_bench::LoadConfig {
                vehicles: args.vehicles,
                seconds: args.seconds,
                reactive_share: args.reactive_share.clamp(0.0, 1.0),
            };
            let figures = crate::switcher_bench::load(&config)?;
            print_json_or(&figures, args.json, || serde_json::to_string_pretty(&figures).unwrap_or_default())
        }
        Command::Bench { command: BenchCommand::Faults(args) } => {
            let race = builtin_race(args.traffic, args.seed, &args.drivers);
            let faults = if args.faults.is_empty() { crate::faults::Fault::ALL.to_vec() } else { args.faults };
            let config = crate::faults::FaultsConfig {
                race,
                service: planner_svc::config::ServiceConfig::default(),
                phase_s: args.phase_seconds,
                plan: crate::faults::Plan::Faults(faults),
                ego_delay_ms: args.ego_delay_ms,
                llm_timeout_ms: args.llm_timeout_ms,
            };
            let figures = crate::faults::bench(&config)?;
            print_json_or(&figures, args.json, || serde_json::to_string_pretty(&figures).unwrap_or_default())
        }
        Command::Bench { command: BenchCommand::Soak(args) } => {
            let race = builtin_race(args.traffic, args.seed, &args.drivers);
            let config = crate::faults::FaultsConfig {
                race,
                service: planner_svc::config::ServiceConfig::default(),
                phase_s: 60.0,
                plan: crate::faults::Plan::Quiet(args.minutes),
                ego_delay_ms: 0.0,
                llm_timeout_ms: 1000,
            };
            let figures = crate::faults::bench(&config)?;
            print_json_or(&figures, args.json, || serde_json::to_string_pretty(&figures).unwrap_or_default())
        }
        Command::Bench { command: BenchCommand::Sim(args) } => {
            let figures = bench::sim(args.track.load()?, args.cars, args.runs)?;
            print_json_or(&figures, args.json, || {
                let rows: Vec<String> = figures
                    .models
                    .iter()
                    .map(|r| {
                        format!(
                            "  {:?}: {:.0} steps/s median ({:.0}..{:.0}), {} steps a lap",
                            r.traffic_model,
                            r.steps_per_s_median,
                            r.steps_per_s_min,
                            r.steps_per_s_max,
                            r.steps_per_run
                        )
                    })
                    .collect();
                format!(
                    "{} with {} background cars, {} runs of each model:\n{}",
                    figures.track,
                    figures.background_cars,
                    figures.runs,
                    rows.join("\n")
                )
            })
        }
    }
}

/// A race on the built-in circuit with `traffic` background cars from `seed`: the live benches' race.
fn builtin_race(traffic: usize, seed: u64, drivers: &TrafficArgs) -> RaceConfig {
    let mut race = RaceConfig::new(Arc::new(Track::builtin()));
    drivers.apply(&mut race, traffic, seed);
    race
}

/// Prints the result as one JSON line or as text. A reader that went away (`lap ... | head`) is not an
/// error: the command's work is done.
fn print_json_or<T: Serialize>(value: &T, json: bool, text: impl FnOnce() -> String) -> Result<()> {
    use std::io::Write;
    let line = if json { serde_json::to_string(value)? } else { text() };
    match writeln!(std::io::stdout().lock(), "{line}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        written => Ok(written.context("writing the result to stdout")?),
    }
}

fn commonroad_cmd(args: CommonRoadArgs) -> Result<()> {
    use lap_sim::commonroad::{CommonRoadConfig, Scenario, bench, solution_xml, solve};
    if let Some(dir) = &args.all {
        let config =
            CommonRoadConfig { planner: args.planner, cost_function: args.cost_function, ..Default::default() };
        let solutions = args.out.clone().unwrap_or_else(|| PathBuf::from("commonroad-solutions"));
        let table = bench::run(dir, &config, &solutions, args.checker.as_deref(), |row| {
            eprintln!(
                "{}: {}",
                row.scenario,
                row.refused.as_deref().unwrap_or(if row.reached_goal { "goal reached" } else { "goal not reached" })
            )
        })?;
        return print_json_or(&table, args.json, || {
            format!("{}\nsolutions in {}", bench::markdown(&table), solutions.display())
        });
    }
    let Some(path) = &args.scenario else { anyhow::bail!("a scenario file or --all DIR") };
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let scenario = Scenario::parse_problem(&text, args.problem).with_context(|| format!("{}", path.display()))?;
    let config = CommonRoadConfig { planner: args.planner, cost_function: args.cost_function, ..Default::default() };
    let outcome = solve(&scenario, &config).with_context(|| format!("{}: planning", scenario.id))?;
    print_json_or(&outcome, args.json, || {
        format!(
            "{} ({:?}): goal {} at step {:?} of {}, min clearance {:.2} m, {} collisions, {} steps off the lanes, \
             planning {:.1} ms over {} steps",
            outcome.scenario,
            outcome.planner,
            if outcome.reached_goal { "reached" } else { "not reached" },
            outcome.goal_time_step,
            outcome.last_time_step,
            outcome.min_clearance_m.unwrap_or(f64::INFINITY),
            outcome.collisions,
            outcome.off_road_steps,
            outcome.planning_time_ms,
            outcome.steps,
        )
    })?;
    anyhow::ensure!(
        outcome.reached_goal,
        "{}: the goal was not reached by time step {} (the ego ended at ({:.2}, {:.2}))",
        scenario.id,
        outcome.last_time_step,
        outcome.states.last().map_or(f64::NAN, |s| s.x),
        outcome.states.last().map_or(f64::NAN, |s| s.y),
    );
    if let Some(out) = &args.out {
        std::fs::write(out, solution_xml(&scenario, &outcome, &config.cost_function))
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

fn race_cmd(args: RaceArgs) -> Result<()> {
    let track = args.track.load()?;
    let mut config = RaceConfig::new(track.clone());
    config.car = args.track.car.params();
    config.planner = args.planner;
    config.reference = args.reference;
    args.drivers.apply(&mut config, args.traffic, args.seed);
    config.laps = args.laps;
    config.rate_hz = args.rate_hz;
    config.record = !args.no_plot;
    config.dump_failures = dump_dir(args.dump_failures)?;
    config.switcher = args.switcher.build(args.planner)?;
    if args.live {
        let live = crate::live::LiveConfig {
            race: config,
            service: planner_svc::config::ServiceConfig { rate_hz: args.rate_hz, ..Default::default() },
            reply_timeout: std::time::Duration::from_secs(2),
        };
        let result = crate::live::race(&live)?;
        return print_json_or(&result, args.json, || {
            format!(
                "live race on builtin: lap {} s, {} collisions ({} at fault), {} deadline misses, control latency p50 {:.0} us p99 {:.0} us",
                result.race.lap_time_s.map_or("-".into(), |t| format!("{t:.2}")),
                result.race.collisions,
                result.race.collisions_at_fault,
                result.service.deadline_misses,
                result.latency_p50_us,
                result.latency_p99_us
            )
        });
    }

    let bar = (!args.json).then(|| {
        let bar = ProgressBar::new(1000);
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {percent}% {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_message(format!("racing {}", track.name()));
        bar
    });
    let (result, trace) = race::run(&config, |f| {
        if let Some(bar) = &bar {
            bar.set_position((f * 1000.0) as u64);
        }
    })?;
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    let plotted = (!args.no_plot).then_some(&args.plot);
    if let Some(path) = plotted {
        plot::race_plot(path, &track, &trace, &result)?;
    }
    print_json_or(&result, args.json, || match plotted {
        Some(path) => format!("{result}\n  plot          {}", path.display()),
        None => result.to_string(),
    })
}

/// The dump directory, made if missing.
fn dump_dir(dir: Option<PathBuf>) -> Result<Option<PathBuf>> {
    if let Some(dir) = &dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(dir)
}

fn overtake_cmd(args: OvertakeArgs) -> Result<()> {
    let mut config = OvertakeConfig::new(args.track.load()?, args.planner, args.opponents as usize);
    config.car = args.track.car.params();
    config.runs = args.runs as usize;
    config.seed = args.seed;
    config.distance_limit = args.distance_limit;
    config.traffic = args.drivers.traffic(0, args.seed);
    config.perception = args.drivers.perception();
    config.dump_failures = dump_dir(args.dump_failures)?;
    config.switcher = args.switcher.build(args.planner)?;
    let result = overtake::run(&config)?;
    print_json_or(&result, args.json, || {
        let time = result.mean_time_s.map_or("-".into(), |t| format!("{t:.1} s"));
        format!(
            "{} opponents on {}: success {:.0} % over {} runs, {} collisions ({} at fault), mean time to pass {time}",
            result.opponents,
            result.track,
            100.0 * result.success_rate,
            result.runs,
            result.collisions,
            result.collisions_at_fault
        )
    })
}

fn experiences_cmd(args: ExperiencesArgs) -> Result<()> {
    use std::io::Write as _;
    let mut race = RaceConfig::new(args.track.load()?);
    race.car = args.track.car.params();
    args.drivers.apply(&mut race, 0, args.seed);
    let config = args.oracle.config(race, args.samples as usize, args.seed);
    let mut kept = Vec::new();
    if args.resume && args.out.exists() {
        kept = lap_sim::eval::read(&args.out)?;
        let wanted = |e: &lap_switcher::experience::Experience| {
            e.outcomes.as_ref().is_some_and(|t| {
                (t.hold_s, t.tail_s, t.plan_hz, t.futures())
                    == (config.hold_s, config.tail_s, config.plan_hz, config.futures)
            })
        };
        if let Some(other) = kept.iter().find(|e| !wanted(e)) {
            anyhow::bail!(
                "{}: experience {} was made with other settings than these (hold, tail, plan rate, futures); \
                 resume with the same ones, or drop --resume to start again",
                args.out.display(),
                other.id
            );
        }
    }
    let done: Vec<u64> = kept.iter().map(|e| e.id).collect();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(args.resume)
        .truncate(!args.resume)
        .open(&args.out)
        .with_context(|| format!("opening {}", args.out.display()))?;
    let file = std::sync::Mutex::new(std::io::BufWriter::new(file));
    let bar = indicatif::ProgressBar::new(u64::from(args.samples)).with_position(done.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} situations, {elapsed} so far, ETA {eta}")
            .expect("a valid template"),
    );
    bar.reset_eta();
    let written = std::sync::Mutex::new(Ok::<(), std::io::Error>(()));
    let made = std::sync::Mutex::new(kept);
    lap_sim::outcomes::tables(&config, args.threads as usize, &done, |table, scene| {
        let e = lap_sim::experiences::experience(&config, table.clone(), scene);
        let mut out = file.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let line = serde_json::to_string(&e).map_err(std::io::Error::other);
        let result = line.and_then(|l| writeln!(out, "{l}")).and_then(|()| out.flush());
        if let Err(e) = result {
            *written.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Err(e);
        }
        made.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(e);
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    written
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let mut experiences = made.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner);
    experiences.sort_by_key(|e| e.id);
    let mut out = Vec::new();
    for e in &experiences {
        serde_json::to_writer(&mut out, e)?;
        out.push(b'\n');
    }
    let partial = args.out.with_extension("jsonl.sorting");
    std::fs::write(&partial, out).with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, &args.out)
        .with_context(|| format!("renaming {} over {}", partial.display(), args.out.display()))?;
    let count = |mode| experiences.iter().filter(|e| e.mode == mode).count();
    println!(
        "{} experiences in {} ({} made now): best command fd in {}, sa in {}",
        experiences.len(),
        args.out.display(),
        experiences.len() - done.len(),
        count(lap_proto::Mode::Fd),
        count(lap_proto::Mode::Sa)
    );
    Ok(())
}

/// What `lap track info --json` prints.
#[derive(Debug, Serialize)]
struct TrackInfo {
    name: String,
    length_m: f64,
    n_primitives: usize,
    n_straights: usize,
    envelope_lap_time_s: f64,
    max_envelope_speed_kmh: f64,
    pp_reference_lap_time_s: f64,
    min_width_m: f64,
}

fn track_info(args: TrackInfoArgs) -> Result<()> {
    let track = args.track.load()?;
    let car = args.track.car.params();
    let envelope = setup::reference_speed(&track, &car, ReferenceKind::Envelope);
    let pp = setup::reference_speed(&track, &car, ReferenceKind::Pp);
    let info = TrackInfo {
        name: track.name().to_string(),
        length_m: track.length(),
        n_primitives: track.segments().len(),
        n_straights: track.segments().iter().filter(|s| s.kind == lap_planner::track::SegmentKind::Straight).count(),
        envelope_lap_time_s: envelope.lap_time(),
        max_envelope_speed_kmh: 3.6 * envelope.max_speed(),
        pp_reference_lap_time_s: pp.lap_time(),
        min_width_m: track.points().iter().map(|p| p.width_left + p.width_right).fold(f64::INFINITY, f64::min),
    };
    print_json_or(&info, args.json, || {
        format!(
            "{}: {:.1} m, {} primitives ({} straights), narrowest {:.1} m\n  envelope lap {:.2} s, top {:.1} km/h; offline pure-pursuit lap {:.2} s",
            info.name,
            info.length_m,
            info.n_primitives,
            info.n_straights,
            info.min_width_m,
            info.envelope_lap_time_s,
            info.max_envelope_speed_kmh,
            info.pp_reference_lap_time_s
        )
    })
}

fn eval_cmd(command: EvalCommand) -> Result<()> {
    match command {
        EvalCommand::Headroom(args) => {
            let mut race = RaceConfig::new(args.track.load()?);
            race.car = args.track.car.params();
            args.drivers.apply(&mut race, 0, args.seed);
            let config = args.oracle.config(race, args.scenes as usize, args.seed);
            let bar = indicatif::ProgressBar::new(u64::from(args.scenes));
            let made = lap_sim::outcomes::tables(&config, args.threads as usize, &[], |_, _| bar.inc(1))?;
            bar.finish_and_clear();
            let tables: Vec<lap_sim::outcomes::Table> = made.into_iter().map(|(t, _)| t).collect();
            if let Some(path) = &args.tables {
                let mut out = Vec::new();
                for t in &tables {
                    serde_json::to_writer(&mut out, t)?;
                    out.push(b'\n');
                }
                std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))?;
            }
            let headroom = lap_sim::outcomes::headroom(&config, &tables);
            print_json_or(&headroom, args.json, || lap_sim::outcomes::headroom_line(&headroom))
        }
        EvalCommand::Switcher(args) => {
            let model = crate::llm::for_policy(args.llm.as_deref(), args.policy, false)?;
            let setup = SwitcherSetup {
                policy: args.policy,
                model,
                experiences: args.split.train.clone(),
                top_k: if args.no_rag { 0 } else { args.k as usize },
                ..SwitcherSetup::default()
            };
            let mut setups = vec![SwitcherSetup { policy: PolicyKind::Rule, ..setup.clone() }];
            if setup.policy != PolicyKind::Rule {
                setups.push(setup);
            }
            let judged = test_split(args.split.test.as_deref())?;
            let eval = lap_sim::eval::switcher_eval(&setups, &args.split.oracles()?, &judged)?;
            print_json_or(&eval, args.json, || lap_sim::eval::markdown(&eval))
        }
        EvalCommand::Retrieval(args) => {
            let (train, judged) = (args.split.train()?, test_split(args.split.test.as_deref())?);
            let models = args.models.as_deref().map(lap_switcher::embed::ModelFiles::unpacked_wheels);
            let value = lap_switcher::outcome::Valuation::default();
            let rows = lap_sim::eval::rag_figures(&train, &judged, args.k, &args.retrieval, models.as_ref(), &value)?;
            let eval = lap_sim::eval::SwitcherEval::new(&judged, rows);
            print_json_or(&eval, args.json, || lap_sim::eval::markdown(&eval))
        }
        EvalCommand::Race(args) => {
            let (table, _) = lap_sim::experiments::race_table(
                &race_base(&args.table, args.traffic, args.laps)?,
                &race_entrants(&args.table)?,
                args.table.threads as usize,
            )?;
            print_json_or(&table, args.json, || lap_sim::report::race_markdown(&table))
        }
        EvalCommand::Overtake(args) => {
            let table = lap_sim::experiments::overtake_table(
                &overtake_base(&args.table, args.runs)?,
                &overtake_entrants(&args.table)?,
                &args.opponents,
                args.table.threads as usize,
            )?;
            print_json_or(&table, args.json, || lap_sim::report::overtake_markdown(&table))
        }
        EvalCommand::All(args) => {
            let switcher = &args.table.switcher;
            let mut switchers = vec![switcher.with(PolicyKind::Rule)?, switcher.with(PolicyKind::Rag)?];
            if switcher.llm.is_some() {
                let llm = switcher.with(PolicyKind::Llm)?;
                switchers.extend([llm.clone(), SwitcherSetup { top_k: 0, ..llm }]);
            }
            let config = lap_sim::report::AllConfig {
                race: RaceConfig { record: true, ..race_base(&args.table, args.traffic, args.laps)? },
                race_entrants: race_entrants(&args.table)?,
                overtake: overtake_base(&args.table, args.runs)?,
                overtake_entrants: overtake_entrants(&args.table)?,
                opponents: args.opponents.clone(),
                switchers,
                oracles: args.split.oracles()?,
                test: test_split(args.split.test.as_deref())?,
                threads: args.table.threads as usize,
                commonroad: args.commonroad.clone(),
                checker: args.checker.clone(),
                command: std::iter::once("lap".to_string())
                    .chain(std::env::args().skip(1))
                    .collect::<Vec<_>>()
                    .join(" "),
                report: args.report.clone(),
            };
            let results = lap_sim::report::all(&config, &args.out)?;
            println!("wrote {} (results.json, report.md, plots) in {:.0} s", args.out.display(), results.wall_s);
            Ok(())
        }
    }
}

fn race_base(table: &TableArgs, traffic: usize, laps: u32) -> Result<RaceConfig> {
    let mut config = RaceConfig::new(table.track.load()?);
    config.car = table.track.car.params();
    table.drivers.apply(&mut config, traffic, table.seed);
    config.laps = laps;
    Ok(config)
}

/// The paper's table: CF-PP, RDA, FD and SA (each with the other as its fallback, and each by itself), LAP
/// with each policy and with a switcher that always answers fd/acc or sa/acc, Optimistic.
fn race_entrants(table: &TableArgs) -> Result<Vec<Entrant>> {
    let fixed = |planners: &[PlannerKind]| planners.iter().map(|&p| Entrant::fixed(p)).collect::<Vec<_>>();
    let mut entrants = fixed(&[
        PlannerKind::CfPp,
        PlannerKind::Rda,
        PlannerKind::Fd,
        PlannerKind::Sa,
        PlannerKind::FdAlone,
        PlannerKind::SaAlone,
    ]);
    entrants.extend(table.lap_entrants()?);
    for command in ["fd/acc", "sa/acc"] {
        let command = command.parse::<Decision>().expect("a command");
        entrants.push(Entrant::lap(SwitcherSetup { fixed: Some(command), ..table.switcher.with(PolicyKind::Fixed)? }));
    }
    entrants.extend(fixed(&[PlannerKind::Optimistic]));
    Ok(entrants)
}

fn overtake_base(table: &TableArgs, runs: u32) -> Result<OvertakeConfig> {
    let mut config = OvertakeConfig::new(table.track.load()?, PlannerKind::Fd, 1);
    config.car = table.track.car.params();
    config.runs = runs as usize;
    config.seed = table.seed;
    config.traffic = table.drivers.traffic(0, table.seed);
    config.perception = table.drivers.perception();
    Ok(config)
}

/// The paper's figure: FD and SA (with and without the other as fallback) and LAP with `rag` (and `llm`
/// when a server is given).
fn overtake_entrants(table: &TableArgs) -> Result<Vec<Entrant>> {
    let mut entrants: Vec<Entrant> = [PlannerKind::Fd, PlannerKind::Sa, PlannerKind::FdAlone, PlannerKind::SaAlone]
        .into_iter()
        .map(Entrant::fixed)
        .collect();
    entrants.extend(
        table.lap_entrants()?.into_iter().filter(|e| e.switcher.as_ref().is_some_and(|s| s.policy != PolicyKind::Rule)),
    );
    Ok(entrants)
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[test]
    fn the_main_job_races_lap_itself_in_traffic_and_plots_it() {
        let Ok(Cli { command: Command::Race(args) }) = Cli::try_parse_from(["lap", "race"]) else {
            panic!("`lap race` parses as a race");
        };
        assert_eq!((args.planner, args.traffic, args.switcher.policy), (PlannerKind::Lap, 10, PolicyKind::Rag));
        assert_eq!((args.plot, args.no_plot), (PathBuf::from("lap-race.png"), false));
    }

    #[test]
    fn flags_out_of_their_range_are_refused_before_anything_runs() {
        let refused = [
            &["lap", "race", "--rate-hz", "5"][..],
            &["lap", "race", "--width", "0"],
            &["lap", "overtake", "--distance-limit=-1"],
            &["lap", "eval", "overtake", "--opponents", "2,0"],
            &["lap", "eval", "all", "--out", "x", "--opponents", "21"],
            &["lap", "bench", "planner", "--obstacles", "5,33"],
            &["lap", "bench", "planner", "--steps", "99"],
            &["lap", "bench", "switcher", "--decisions", "1"],
            &["lap", "bench", "soak", "--minutes", "0"],
            &["lap", "bench", "sim", "--runs", "0"],
        ];
        for args in refused {
            let err = Cli::try_parse_from(args).expect_err("out of range");
            assert_eq!(err.kind(), clap::error::ErrorKind::ValueValidation, "{args:?}: {err}");
        }
        for args in [
            &["lap", "race", "--rate-hz", "20", "--width", "0.5"][..],
            &["lap", "bench", "planner", "--obstacles", "32"],
        ] {
            Cli::try_parse_from(args).unwrap_or_else(|e| panic!("{args:?}: {e}"));
        }
    }
}
