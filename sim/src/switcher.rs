//! LAP's mode switcher in the simulator: the engine switcher-svc serves (`lap_switcher::engine`: scene
//! description, retrieval from the experience database, the `rule`, `rag` or `llm` policy and its
//! fallbacks) in process, asked on the simulator's clock.
//!
//! A decision lands in the simulation as long after its scene as the engine took to make it, so a slow
//! language model costs the ego what it would cost a car on the road; the simulation waits for the
//! engine meanwhile. `rule` and `rag` answer in well under a tick, so their runs stay repeatable; a
//! model's latency depends on the machine's load, so `latency_s` charges every decision a fixed figure
//! instead, and the run repeats wherever it runs.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use lap_planner::arbiter::{RuleConfig, RuleSwitcher};
use lap_planner::plan::Decision;
use lap_proto::SceneSnapshot;
use lap_switcher::engine::{Engine, Record};
use lap_switcher::memory::{Backend, Memory, Retrieval};
use lap_switcher::model::Model;
use lap_switcher::outcome::Valuation;
use lap_switcher::policy::PolicyKind;

/// How the simulator's switcher is set up.
#[derive(Debug, Clone)]
pub struct SwitcherSetup {
    pub policy: PolicyKind,
    /// The `fixed` policy's command.
    pub fixed: Option<Decision>,
    /// The language model the `llm` policy asks (the `lap` command's is a server over HTTP).
    pub model: Option<Arc<dyn Model>>,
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
            model: None,
            experiences: None,
            top_k: 5,
            decision_max_age_s: 2.0,
            latency_s: None,
        }
    }
}

/// The engine, asked on the simulator's thread.
#[derive(Debug)]
pub struct Switcher {
    engine: Engine,
    max_age_ns: u64,
    latency_ns: Option<u64>,
}

impl Switcher {
    /// Loads the database (for `llm`, the model is first asked with the first scene).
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
        anyhow::ensure!(
            setup.policy != PolicyKind::Llm || setup.model.is_some(),
            "the llm switcher needs a server (--llm URL)"
        );
        // The engine keeps its database in a log: a fresh one in the temporary folder, filled from the
        // experiences (the given file, or the shipped seed) and removed once loaded: the simulator only
        // reads them.
        let seed = match &setup.experiences {
            Some(path) => std::fs::read_to_string(path)
                .with_context(|| format!("reading the experiences at {}", path.display()))?,
            None => lap_switcher::seed::SEED.to_owned(),
        };
        let name = format!("lap-sim-experiences-{}-{}.jsonl", std::process::id(), lap_planner::clock::monotonic_ns());
        let experiences = std::env::temp_dir().join(name);
        let memory = Memory::open(&experiences, Retrieval::Features, None, Backend::Flat, &seed);
        let _ = std::fs::remove_file(&experiences);
        let (memory, opened) = memory.context("the switcher's experiences")?;
        let rules = RuleSwitcher::new(RuleConfig::default())?;
        let engine = Engine::new(
            setup.policy,
            setup.top_k,
            rules,
            memory,
            setup.model.clone(),
            Valuation::default(),
            setup.fixed,
        )
        .map_err(anyhow::Error::msg)?;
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
        Ok(Self { engine, max_age_ns, latency_ns })
    }

    /// The engine's decision on `scene`, and how long after the scene it lands in the simulation, ns: the
    /// fixed latency if one is set, else the time the engine took.
    pub fn decide(&self, scene: &SceneSnapshot) -> (Record, u64) {
        let record = futures_executor::block_on(self.engine.decide(scene, Instant::now()));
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
