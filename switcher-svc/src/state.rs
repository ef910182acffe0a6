//! What the switcher service and its admin endpoint share: the engine, the counters, the timings and the
//! latest decisions with what each planner made of them.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Mutex, PoisonError};

use lap_proto::PlannerStatus;
use serde::Serialize;

use lap_switcher::engine::{Engine, PlannerResponse, Record};

/// Counters by name, rendered for Prometheus by the admin endpoint.
#[derive(Debug, Default)]
pub struct Counters(Mutex<BTreeMap<String, u64>>);

impl Counters {
    pub fn add(&self, name: &str, by: u64) {
        *self.0.lock().unwrap_or_else(PoisonError::into_inner).entry(name.to_string()).or_default() += by;
    }

    pub fn snapshot(&self) -> BTreeMap<String, u64> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

/// What the service and its admin endpoint share.
#[derive(Debug)]
pub struct Shared {
    pub engine: Engine,
    /// `scenes`, `decisions_<source>`, `rejected_<reason>`, `fallback_<reason>`, `superseded`, ...
    pub counters: Counters,
    /// Sums for the means: decision latency and time to first token, ms.
    pub latency: Mutex<Sums>,
    decisions: Mutex<VecDeque<Record>>,
    history: usize,
    /// Each planner's (applied, dropped) decision counters from its last status.
    planners: Mutex<HashMap<String, (u64, u64)>>,
    /// The bearer token writes need; `None` refuses writes.
    pub token: Option<String>,
}

/// Running sums of the timings.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Sums {
    pub decisions: u64,
    pub latency_ms: f64,
    pub llm_answers: u64,
    pub ttft_ms: f64,
}

impl Shared {
    /// The state of a service deciding with `engine`, keeping the last `history` decisions, its writes
    /// guarded by `token`.
    pub(crate) fn new(engine: Engine, history: usize, token: Option<String>) -> Self {
        Self {
            engine,
            counters: Counters::default(),
            latency: Mutex::new(Sums::default()),
            decisions: Mutex::new(VecDeque::with_capacity(history)),
            history,
            planners: Mutex::default(),
            token,
        }
    }

    /// The latest decisions, newest first, at most `limit`.
    pub fn decisions(&self, limit: usize) -> Vec<Record> {
        self.decisions.lock().unwrap_or_else(PoisonError::into_inner).iter().rev().take(limit).cloned().collect()
    }

    /// The planner's (applied, dropped) decision counters from its last status.
    pub(crate) fn planner_counts(&self, vehicle: &str) -> Option<(u64, u64)> {
        self.planners.lock().unwrap_or_else(PoisonError::into_inner).get(vehicle).copied()
    }

    pub(crate) fn remember(&self, record: Record) {
        {
            let mut sums = self.latency.lock().unwrap_or_else(PoisonError::into_inner);
            sums.decisions += 1;
            sums.latency_ms += record.latency_ms;
            if let Some(ttft) = record.ttft_ms {
                sums.llm_answers += 1;
                sums.ttft_ms += ttft;
            }
        }
        let mut decisions = self.decisions.lock().unwrap_or_else(PoisonError::into_inner);
        if decisions.len() == self.history {
            decisions.pop_front();
        }
        decisions.push_back(record);
    }

    /// A planner's status: a decision to it still open is accepted when the planner's applied counter
    /// moved since it was sent, dropped when its dropped counter did.
    pub(crate) fn status(&self, status: &PlannerStatus) {
        let counts = (status.decisions_applied, status.decisions_dropped);
        self.planners.lock().unwrap_or_else(PoisonError::into_inner).insert(status.vehicle.clone(), counts);
        let mut decisions = self.decisions.lock().unwrap_or_else(PoisonError::into_inner);
        for record in decisions.iter_mut().rev().filter(|r| r.vehicle == status.vehicle) {
            if record.applied.is_some() {
                break;
            }
            let Some((applied, dropped)) = record.planner_counts else { continue };
            if counts.0 > applied || counts.1 > dropped {
                let accepted = counts.0 > applied;
                record.applied = Some(PlannerResponse { accepted, mode: status.mode, speed: status.speed });
            }
        }
    }
}
