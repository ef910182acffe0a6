//! The paper's experiments (sec. IV) as tables: the race (best of K laps among sparse traffic, one row
//! per planner, the paper's table) and overtaking (success against dense groups of 1..5 cars, the
//! paper's figure). Each row is an independent simulation, so rows run on worker threads.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use anyhow::Context;
use serde::Serialize;

use crate::overtake::{self, OvertakeConfig, OvertakeResult};
use crate::race::{self, RaceResult, RaceTrace};
use crate::setup::{self, PlannerKind, RaceConfig};
use crate::switcher::{Switcher, SwitcherSetup};

/// A planner in a table: the `lap` planner with its switcher, or a fixed one.
#[derive(Debug, Clone)]
pub struct Entrant {
    pub planner: PlannerKind,
    pub switcher: Option<SwitcherSetup>,
}

impl Entrant {
    pub fn fixed(planner: PlannerKind) -> Self {
        Self { planner, switcher: None }
    }

    pub fn lap(setup: SwitcherSetup) -> Self {
        Self { planner: PlannerKind::Lap, switcher: Some(setup) }
    }

    /// The planner's name in reports, e.g. `lap (rag)`.
    pub fn name(&self) -> String {
        setup::planner_name(
            self.planner,
            self.switcher.as_ref().map(|s| s.policy),
            self.switcher.as_ref().and_then(|s| s.fixed),
        )
    }

    fn switcher(&self) -> anyhow::Result<Option<Arc<Switcher>>> {
        self.switcher.as_ref().map(|setup| Ok(Arc::new(Switcher::new(setup)?))).transpose()
    }
}

/// The race table: one best-of-K race per entrant, in the entrants' order.
#[derive(Debug, Clone, Serialize)]
pub struct RaceTable {
    pub track: String,
    pub traffic: usize,
    pub laps: u32,
    pub rows: Vec<RaceRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RaceRow {
    pub name: String,
    /// The row's best lap over the optimistic row's (null without both).
    pub lap_time_vs_optimistic: Option<f64>,
    pub race: RaceResult,
}

/// Races each entrant on `base` (its planner and switcher replaced; Optimistic without the traffic),
/// `threads` at a time. The traces are recorded when `base.record` is set.
pub fn race_table(
    base: &RaceConfig,
    entrants: &[Entrant],
    threads: usize,
) -> anyhow::Result<(RaceTable, Vec<RaceTrace>)> {
    let runs = parallel(entrants, threads, |entrant| {
        let mut config = RaceConfig { planner: entrant.planner, switcher: entrant.switcher()?, ..base.clone() };
        if entrant.planner == PlannerKind::Optimistic {
            // The paper's bound: the lap without obstacles.
            config.traffic.count = 0;
        }
        race::run(&config, |_| {}).with_context(|| format!("racing {}", entrant.name()))
    })?;
    let optimistic = runs.iter().find(|(r, _)| r.planner == PlannerKind::Optimistic).and_then(|(r, _)| r.lap_time_s);
    let (rows, traces) = entrants
        .iter()
        .zip(runs)
        .map(|(entrant, (race, trace))| {
            let ratio = race.lap_time_s.zip(optimistic).map(|(lap, bound)| lap / bound);
            (RaceRow { name: entrant.name(), lap_time_vs_optimistic: ratio, race }, trace)
        })
        .unzip();
    Ok((RaceTable { track: base.track.name().to_string(), traffic: base.traffic.count, laps: base.laps, rows }, traces))
}

/// The overtaking table: each entrant against each group size.
#[derive(Debug, Clone, Serialize)]
pub struct OvertakeTable {
    pub track: String,
    pub runs: usize,
    pub rows: Vec<OvertakeRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct OvertakeRow {
    pub name: String,
    pub result: OvertakeResult,
}

/// Runs `base` (its planner, switcher and group size replaced) for each entrant and each of
/// `opponents`, `threads` at a time; rows by entrant, then group size.
pub fn overtake_table(
    base: &OvertakeConfig,
    entrants: &[Entrant],
    opponents: &[usize],
    threads: usize,
) -> anyhow::Result<OvertakeTable> {
    let jobs: Vec<(&Entrant, usize)> = entrants.iter().flat_map(|e| opponents.iter().map(move |&n| (e, n))).collect();
    let rows = parallel(&jobs, threads, |&(entrant, n)| {
        let config =
            OvertakeConfig { planner: entrant.planner, switcher: entrant.switcher()?, opponents: n, ..base.clone() };
        let result = overtake::run(&config).with_context(|| format!("overtaking {n} cars with {}", entrant.name()))?;
        Ok(OvertakeRow { name: entrant.name(), result })
    })?;
    Ok(OvertakeTable { track: base.track.name().to_string(), runs: base.runs, rows })
}

/// `job` on each of `items`, `threads` at a time (the next item to whichever thread is free); the
/// results in the items' order, or the first error.
fn parallel<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    job: impl Fn(&T) -> anyhow::Result<R> + Sync,
) -> anyhow::Result<Vec<R>> {
    let next = AtomicUsize::new(0);
    let results: Vec<Mutex<Option<anyhow::Result<R>>>> = items.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(k) else { break };
                    let result = job(item);
                    *results[k].lock().unwrap_or_else(PoisonError::into_inner) = Some(result);
                }
            });
        }
    });
    results
        .into_iter()
        .map(|r| r.into_inner().unwrap_or_else(PoisonError::into_inner).expect("every item ran"))
        .collect()
}
