//! planner-svc's HTTP endpoint, on an optional address: `/healthz` and `/metrics` in Prometheus' text
//! format. The control thread writes plain atomics once a tick (no lock, no allocation); the endpoint
//! reads them on the tokio runtime, so a scrape never waits on the control loop nor it on a scrape.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering::Relaxed};

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use lap_planner::arbiter::{Basis, Dropped};
use lap_planner::clock::monotonic_ns;
use lap_proto::{Mode, SpeedCommand};

/// The upper bounds of the histograms' buckets, s (Prometheus' `le`; a last bucket takes the rest).
const BOUNDS_S: [f64; 12] = [50e-6, 100e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 25e-3, 50e-3, 100e-3, 250e-3];

/// A Prometheus histogram of durations.
#[derive(Debug, Default)]
pub struct Histogram {
    /// Counts per bucket (not cumulative), the last one past every bound.
    buckets: [AtomicU64; BOUNDS_S.len() + 1],
    sum_ns: AtomicU64,
}

impl Histogram {
    pub fn record(&self, ns: u64) {
        let s = ns as f64 / 1e9;
        let k = BOUNDS_S.iter().position(|&le| s <= le).unwrap_or(BOUNDS_S.len());
        self.buckets[k].fetch_add(1, Relaxed);
        self.sum_ns.fetch_add(ns, Relaxed);
    }

    fn write(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        let mut seen = 0;
        for (k, bucket) in self.buckets.iter().enumerate() {
            seen += bucket.load(Relaxed);
            let le = BOUNDS_S.get(k).map_or("+Inf".to_string(), |le| le.to_string());
            let _ = writeln!(out, "{name}_bucket{{le=\"{le}\"}} {seen}");
        }
        let sum = self.sum_ns.load(Relaxed) as f64 / 1e9;
        let _ = writeln!(out, "{name}_sum {sum}\n{name}_count {seen}");
    }
}

/// The bases a status can report: the arbiter's, and the service's own when it cannot plan as usual.
pub const BASES: [&str; Basis::CODES.len() + 3] = {
    let mut all = [""; Basis::CODES.len() + 3];
    let mut k = 0;
    while k < Basis::CODES.len() {
        all[k] = Basis::CODES[k];
        k += 1;
    }
    all[k] = "no_ego";
    all[k + 1] = "ego_stale";
    all[k + 2] = "obstacles_stale";
    all
};

/// What the control loop has done, as it last wrote it.
#[derive(Debug)]
pub struct Metrics {
    ticks: AtomicU64,
    deadline_misses: AtomicU64,
    plans: AtomicU64,
    fallbacks: AtomicU64,
    decisions_applied: AtomicU64,
    decisions_dropped: [AtomicU64; Dropped::CODES.len()],
    /// The basis, mode and speed in force, as indices into `BASES`, `Mode::ALL`, `SpeedCommand::ALL`.
    basis: AtomicUsize,
    mode: AtomicUsize,
    speed: AtomicUsize,
    /// When the last tick to end began, by `monotonic_ns` (0: none yet).
    last_tick_ns: AtomicU64,
    /// A tick's work (planning, arbitration, publishing).
    pub tick: Histogram,
    /// From an ego state's arrival to its command in the outgoing queue.
    pub control_latency: Histogram,
    /// Healthy while a tick ended within this long, ns.
    healthy_within_ns: u64,
}

/// The counters a tick hands over.
#[derive(Debug, Clone, Copy)]
pub struct TickCounts<'a> {
    pub ticks: u64,
    pub deadline_misses: u64,
    pub plans: u64,
    pub fallbacks: u64,
    pub decisions_applied: u64,
    pub decisions_dropped: [(&'static str, u64); Dropped::CODES.len()],
    pub basis: &'a str,
    pub mode: Mode,
    pub speed: SpeedCommand,
}

impl Metrics {
    /// Metrics of a loop ticking every `period_ns` (healthy while a tick ended within ten periods).
    pub fn new(period_ns: u64) -> Self {
        Self {
            ticks: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            plans: AtomicU64::new(0),
            fallbacks: AtomicU64::new(0),
            decisions_applied: AtomicU64::new(0),
            decisions_dropped: Default::default(),
            basis: AtomicUsize::new(BASES.iter().position(|b| *b == "no_ego").unwrap_or(0)),
            mode: AtomicUsize::new(0),
            speed: AtomicUsize::new(0),
            last_tick_ns: AtomicU64::new(0),
            tick: Histogram::default(),
            control_latency: Histogram::default(),
            healthy_within_ns: period_ns.saturating_mul(10),
        }
    }

    /// The end of the tick that began at `now_ns` (by `monotonic_ns`): its counts (running totals) and what
    /// is in force.
    pub fn tick_ended(&self, now_ns: u64, counts: &TickCounts<'_>) {
        self.ticks.store(counts.ticks, Relaxed);
        self.deadline_misses.store(counts.deadline_misses, Relaxed);
        self.plans.store(counts.plans, Relaxed);
        self.fallbacks.store(counts.fallbacks, Relaxed);
        self.decisions_applied.store(counts.decisions_applied, Relaxed);
        for (slot, (_, n)) in self.decisions_dropped.iter().zip(counts.decisions_dropped) {
            slot.store(n, Relaxed);
        }
        if let Some(k) = BASES.iter().position(|b| *b == counts.basis) {
            self.basis.store(k, Relaxed);
        }
        self.mode.store(Mode::ALL.iter().position(|m| *m == counts.mode).unwrap_or(0), Relaxed);
        self.speed.store(SpeedCommand::ALL.iter().position(|s| *s == counts.speed).unwrap_or(0), Relaxed);
        self.last_tick_ns.store(now_ns, Relaxed);
    }

    /// The Prometheus text exposition of everything here and of the inputs `refused` by reason.
    pub fn render(&self, refused: &BTreeMap<String, u64>) -> String {
        let mut out = String::with_capacity(4096);
        let counters = [
            ("lap_planner_ticks_total", "Control loop ticks.", &self.ticks),
            ("lap_planner_deadline_misses_total", "Ticks that ended after their period.", &self.deadline_misses),
            ("lap_planner_plans_total", "Plans made (one per fresh ego state).", &self.plans),
            ("lap_planner_fallbacks_total", "Plans whose own choice the safety check replaced.", &self.fallbacks),
            ("lap_planner_decisions_applied_total", "Switcher decisions accepted.", &self.decisions_applied),
        ];
        for (name, help, value) in counters {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}", value.load(Relaxed));
        }
        let name = "lap_planner_decisions_dropped_total";
        let _ = writeln!(out, "# HELP {name} Switcher decisions dropped, by reason.\n# TYPE {name} counter");
        for (reason, value) in Dropped::CODES.iter().zip(&self.decisions_dropped) {
            let _ = writeln!(out, "{name}{{reason=\"{reason}\"}} {}", value.load(Relaxed));
        }
        let name = "lap_planner_inputs_refused_total";
        let _ = writeln!(out, "# HELP {name} Inputs refused (and sender clock resets followed), by reason.");
        let _ = writeln!(out, "# TYPE {name} counter");
        for (reason, value) in refused.iter().filter(|(r, _)| lap_proto::validate::is_identifier(r)) {
            let _ = writeln!(out, "{name}{{reason=\"{reason}\"}} {value}");
        }
        self.tick.write(&mut out, "lap_planner_tick_seconds", "A tick's work: planning, arbitration, publishing.");
        self.control_latency.write(
            &mut out,
            "lap_planner_control_latency_seconds",
            "From an ego state's arrival to its command in the outgoing queue.",
        );
        let modes: Vec<&str> = Mode::ALL.iter().map(|m| m.as_str()).collect();
        let speeds: Vec<&str> = SpeedCommand::ALL.iter().map(|s| s.as_str()).collect();
        let in_force = [
            (
                "lap_planner_basis",
                "basis",
                "Where the decision in force came from (1: in force).",
                &BASES[..],
                &self.basis,
            ),
            ("lap_planner_mode", "mode", "The mode in force (1: in force).", &modes[..], &self.mode),
            ("lap_planner_speed", "speed", "The speed command in force (1: in force).", &speeds[..], &self.speed),
        ];
        for (name, label, help, values, current) in in_force {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge");
            let current = current.load(Relaxed);
            for (k, value) in values.iter().enumerate() {
                let _ = writeln!(out, "{name}{{{label}=\"{value}\"}} {}", u8::from(k == current));
            }
        }
        out
    }

    /// Whether the control loop ended a tick lately.
    fn healthy(&self) -> bool {
        let last = self.last_tick_ns.load(Relaxed);
        last != 0 && monotonic_ns().saturating_sub(last) <= self.healthy_within_ns
    }
}

/// The inputs refused so far, by reason (read from the service at each scrape).
pub type Refused = Arc<dyn Fn() -> BTreeMap<String, u64> + Send + Sync>;

/// The endpoint's routes.
pub fn router(metrics: Arc<Metrics>, refused: Refused) -> Router {
    Router::new().route("/healthz", get(healthz)).route("/metrics", get(render)).with_state((metrics, refused))
}

async fn healthz(State((metrics, _)): State<(Arc<Metrics>, Refused)>) -> Response {
    if metrics.healthy() {
        (StatusCode::OK, "ok\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "the control loop has not ticked lately\n").into_response()
    }
}

async fn render(State((metrics, refused)): State<(Arc<Metrics>, Refused)>) -> Response {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], metrics.render(&refused())).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exposition_holds_every_series_with_cumulative_buckets() {
        let metrics = Metrics::new(10_000_000);
        assert!(!metrics.healthy(), "no tick yet");
        for us in [40, 400, 400, 4_000, 400_000] {
            metrics.tick.record(us * 1000);
        }
        metrics.control_latency.record(120_000);
        let mut dropped = Dropped::CODES.map(|c| (c, 0));
        dropped[0].1 = 2;
        metrics.tick_ended(
            monotonic_ns(),
            &TickCounts {
                ticks: 7,
                deadline_misses: 1,
                plans: 5,
                fallbacks: 0,
                decisions_applied: 4,
                decisions_dropped: dropped,
                basis: "switcher_rag",
                mode: Mode::Sa,
                speed: SpeedCommand::Dec,
            },
        );
        assert!(metrics.healthy());
        let text = metrics.render(&[("cdr_truncated".to_string(), 3)].into_iter().collect());
        for line in [
            "lap_planner_ticks_total 7",
            "lap_planner_deadline_misses_total 1",
            "lap_planner_plans_total 5",
            "lap_planner_decisions_applied_total 4",
            "lap_planner_decisions_dropped_total{reason=\"decision_stale\"} 2",
            "lap_planner_decisions_dropped_total{reason=\"decision_invalid\"} 0",
            "lap_planner_inputs_refused_total{reason=\"cdr_truncated\"} 3",
            "lap_planner_tick_seconds_bucket{le=\"0.00005\"} 1",
            "lap_planner_tick_seconds_bucket{le=\"0.0005\"} 3",
            "lap_planner_tick_seconds_bucket{le=\"0.25\"} 4",
            "lap_planner_tick_seconds_bucket{le=\"+Inf\"} 5",
            "lap_planner_tick_seconds_count 5",
            "lap_planner_control_latency_seconds_bucket{le=\"0.00025\"} 1",
            "lap_planner_basis{basis=\"switcher_rag\"} 1",
            "lap_planner_basis{basis=\"rules\"} 0",
            "lap_planner_basis{basis=\"obstacles_stale\"} 0",
            "lap_planner_mode{mode=\"sa\"} 1",
            "lap_planner_mode{mode=\"fd\"} 0",
            "lap_planner_speed{speed=\"dec\"} 1",
        ] {
            assert!(text.lines().any(|l| l == line), "{line} missing from\n{text}");
        }
        let sum: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix("lap_planner_tick_seconds_sum "))
            .expect("a sum")
            .parse()
            .expect("a number");
        assert!((sum - 0.40484).abs() < 1e-9, "{sum}");
    }
}
