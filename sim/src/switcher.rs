//! LAP's mode switcher in the simulator: switcher-svc's own engine (scene description, retrieval from
//! the experience database, the `rule`, `rag` or `llm` policy and its fallbacks) in process, asked on
//! the simulator's clock.
//!
//! A decision lands in the simulation as long after its scene as the engine took to make it, so a slow
//! language model costs the ego what it would cost a car on the road; the simulation waits for the
//! engine meanwhile. `rule` and `rag` answer in well under a tick, so their runs stay repeatable; a
//! model's latency depends on the machine's load, so `latency_s` charges every decision a fixed figure
//! instead, and the run repeats wherever it runs.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lap_planner::plan::Decision;
use lap_proto::SceneSnapshot;
use switcher_svc::config::SwitcherConfig;
use switcher_svc::engine::{Engine, Record};
use switcher_svc::llm::{GatewayConfig, Provider};
use switcher_svc::policy::PolicyKind;

/// How the simulator's switcher is set up.
#[derive(Debug, Clone)]
pub struct SwitcherSetup {
    pub policy: PolicyKind,
    /// The `fixed` policy's command.
    pub fixed: Option<Decision>,
    /// An OpenAI-compatible base URL (`llm`).
    pub llm: Option<String>,
    /// The experience database (JSONL, as `lap experiences` writes); the shipped seed set without it.
    pub experiences: Option<PathBuf>,
    pub top_k: usize,
    /// Oldest decision the planner accepts, s (planner-svc's `decision_max_age_s`).
    pub decision_max_age_s: f64,
    /// Simulated time charged for every decision, s; without it, the time the engine took.
    pub latency_s: Option<f64>,
}

impl Default for SwitcherSetup {
    fn default() -> Self {
        Self {
            policy: PolicyKind::Rag,
            fixed: None,
            llm: None,
            experiences: None,
            top_k: 5,
            decision_max_age_s: 2.0,
            latency_s: None,
        }
    }
}

/// The engine and the runtime it runs on.
#[derive(Debug)]
pub struct Switcher {
    runtime: tokio::runtime::Runtime,
    engine: Engine,
    max_age_ns: u64,
    latency_ns: Option<u64>,
}

impl Switcher {
    /// Loads the database and, for `llm`, sets up the gateway (the server is first asked with the
    /// first scene).
    pub fn new(setup: &SwitcherSetup) -> anyhow::Result<Self> {
        anyhow::ensure!(
            setup.decision_max_age_s.is_finite() && setup.decision_max_age_s > 0.0,
            "the decision max age must be a positive number of seconds, got {}",
            setup.decision_max_age_s
        );
        if let Some(latency) = setup.latency_s {
            anyhow::ensure!(
                latency.is_finite() && latency >= 0.0,
                "the decision latency must be a non-negative number of seconds, got {latency}"
            );
        }
        let llm = match (setup.policy, &setup.llm) {
            (PolicyKind::Llm, None) => anyhow::bail!("the llm switcher needs a server (--llm URL)"),
            (_, url) => url.as_ref().map(|url| GatewayConfig {
                providers: vec![Provider { base_url: url.clone(), model: "local".into(), api_key_env: None }],
                timeout_ms: 120_000,
                // A fixed latency asks for a run that repeats: the server must answer the same prompt alike.
                cache_prompt: setup.latency_s.map(|_| false),
                ..GatewayConfig::default()
            }),
        };
        // The engine keeps its database in a log: a fresh one in the temporary folder, filled from the
        // experiences (the given file, or the shipped seed) and removed once loaded: the simulator only
        // reads them.
        let seed = match &setup.experiences {
            Some(path) => std::fs::read_to_string(path)
                .with_context(|| format!("reading the experiences at {}", path.display()))?,
            None => switcher_svc::seed::SEED.to_owned(),
        };
        let name = format!("lap-sim-experiences-{}-{}.jsonl", std::process::id(), lap_planner::clock::monotonic_ns());
        let experiences = std::env::temp_dir().join(name);
        let config = SwitcherConfig {
            policy: setup.policy,
            fixed: setup.fixed,
            top_k: setup.top_k,
            experiences,
            llm,
            ..SwitcherConfig::default()
        };
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let engine = runtime.block_on(switcher_svc::service::engine(&config, seed));
        let _ = std::fs::remove_file(&config.experiences);
        let (engine, opened) = engine.context("the switcher")?;
        if let Some(path) = &setup.experiences {
            anyhow::ensure!(
                opened.seed_refused.is_empty() && opened.seeded > 0,
                "{}: {} experiences read, {} lines refused: {:?}",
                path.display(),
                opened.seeded,
                opened.seed_refused.len(),
                opened.seed_refused.iter().take(3).collect::<Vec<_>>()
            );
        }
        let (max_age_ns, latency_ns) =
            ((setup.decision_max_age_s * 1e9) as u64, setup.latency_s.map(|s| (s * 1e9).round() as u64));
        Ok(Self { runtime, engine, max_age_ns, latency_ns })
    }

    /// The engine's decision on `scene`, and how long after the scene it lands in the simulation, ns: the
    /// fixed latency if one is set, else the time the engine took.
    pub fn decide(&self, scene: &SceneSnapshot) -> (Record, u64) {
        let record = self.runtime.block_on(self.engine.decide(scene, Instant::now()));
        let lands_after = self.latency_ns.unwrap_or((record.latency_ms * 1e6) as u64);
        (record, lands_after)
    }

    pub fn policy(&self) -> PolicyKind {
        self.engine.policy
    }

    /// The `fixed` policy's command.
    pub fn fixed(&self) -> Option<Decision> {
        self.engine.fixed()
    }

    /// Oldest decision the planner accepts, ns.
    pub fn max_age_ns(&self) -> u64 {
        self.max_age_ns
    }
}
