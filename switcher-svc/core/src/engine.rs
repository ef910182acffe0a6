//! One decision, start to end: describe the scene, retrieve the nearest experiences, ask the configured
//! policy, validate its answer and fall back when it is unusable (`llm` -> the `rag` vote -> the rules),
//! and keep a record of every step for the admin endpoint. The retrieval is CPU work of several ms (a text
//! embedding), apart in `recall` so that a service can run it off its I/O threads.

use std::sync::Arc;
use std::time::Instant;

use lap_planner::arbiter::RuleSwitcher;
use lap_planner::plan::Decision;
use lap_proto::{DecisionSource, Mode, ModeDecision, SceneSnapshot, SpeedCommand, Trigger};
use serde::Serialize;

use crate::memory::{Hit, Memory};
use crate::model::{Message, Model};
use crate::outcome::Valuation;
use crate::policy::{self, PolicyKind};
use crate::scene;

/// An experience as a decision record shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Retrieved {
    pub id: u64,
    pub similarity: f32,
    pub mode: Mode,
    pub speed: SpeedCommand,
    pub situation: String,
}

/// What the planner did with a decision: its first status whose counters moved after the decision was
/// sent says whether it accepted it (or dropped it, e.g. as stale) and what it then had in force.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannerResponse {
    pub accepted: bool,
    pub mode: Mode,
    pub speed: SpeedCommand,
}

/// Everything about one decision.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Record {
    /// The decision's sequence number (`ModeDecision::seq`); set when sent.
    pub seq: u64,
    pub vehicle: String,
    pub scene_seq: u64,
    pub trigger: Trigger,
    pub scene: String,
    pub retrieved: Vec<Retrieved>,
    /// The messages sent to the language model (`llm` only).
    pub prompt: Vec<Message>,
    pub reasoning: String,
    pub mode: Mode,
    pub speed: SpeedCommand,
    pub source: DecisionSource,
    /// Why the configured policy's answer was not used, as a counter code.
    pub fallback: Option<String>,
    /// Scene received to decision sent, ms.
    pub latency_ms: f64,
    /// The language model's time to first token, ms.
    pub ttft_ms: Option<f64>,
    pub applied: Option<PlannerResponse>,
    /// The planner's (applied, dropped) decision counters when this was sent, from its last status.
    #[serde(skip)]
    pub planner_counts: Option<(u64, u64)>,
}

impl Record {
    /// The decision this record sends for `scene` (its `seq` set), stamped on the planner's clock, which
    /// stamped the scene: the arbiter ages decisions by it.
    pub fn decision(&self, scene: &SceneSnapshot) -> ModeDecision {
        ModeDecision {
            seq: self.seq,
            scene_seq: scene.seq,
            stamp_ns: scene.stamp_ns.saturating_add((self.latency_ms * 1e6) as u64),
            mode: self.mode,
            speed: self.speed,
            source: self.source,
            latency_ms: self.latency_ms.min(lap_proto::MAX_LATENCY_MS),
            reasoning: self.reasoning[..self.reasoning.floor_char_boundary(lap_proto::MAX_TEXT_LEN)].to_string(),
        }
    }
}

/// What [`Engine::recall`] found for a scene.
#[derive(Debug, Clone)]
pub struct Recalled {
    pub description: scene::Description,
    pub hits: Result<Vec<Hit>, String>,
}

/// The decision maker behind the service and the simulator's switcher.
#[derive(Debug)]
pub struct Engine {
    pub policy: PolicyKind,
    pub top_k: usize,
    rules: RuleSwitcher,
    memory: Arc<Memory>,
    model: Option<Arc<dyn Model>>,
    /// What the `rag` policy values outcomes by.
    value: Valuation,
    /// The `fixed` policy's command.
    fixed: Option<Decision>,
}

impl Engine {
    /// `policy` `llm` needs `model`, `fixed` its command.
    pub fn new(
        policy: PolicyKind,
        top_k: usize,
        rules: RuleSwitcher,
        memory: Memory,
        model: Option<Arc<dyn Model>>,
        value: Valuation,
        fixed: Option<Decision>,
    ) -> Result<Self, String> {
        if policy == PolicyKind::Llm && model.is_none() {
            return Err("policy llm needs an llm section (a provider)".into());
        }
        if policy == PolicyKind::Fixed && fixed.is_none() {
            return Err("policy fixed needs its command (fixed, e.g. \"fd/acc\")".into());
        }
        Ok(Self { policy, top_k, rules, memory: Arc::new(memory), model, value, fixed })
    }

    /// The `fixed` policy's command.
    pub fn fixed(&self) -> Option<Decision> {
        self.fixed.filter(|_| self.policy == PolicyKind::Fixed)
    }

    pub fn memory(&self) -> &Arc<Memory> {
        &self.memory
    }

    /// Decides on a validated `scene` received at `received`.
    pub async fn decide(&self, scene: &SceneSnapshot, received: Instant) -> Record {
        self.decide_recalled(scene, self.recall(scene), received).await
    }

    /// The scene's description and the experiences nearest it (or why none could be retrieved, as a
    /// counter code): the first part of [`Engine::decide`].
    pub fn recall(&self, scene: &SceneSnapshot) -> Recalled {
        let description = scene::describe(scene);
        let hits =
            self.memory.retrieve(&description.text, &description.features, self.top_k).map_err(|e| e.code().into());
        Recalled { description, hits }
    }

    /// Decides on `scene` from what [`Engine::recall`] found for it.
    pub async fn decide_recalled(&self, scene: &SceneSnapshot, recalled: Recalled, received: Instant) -> Record {
        let Recalled { description, hits } = recalled;
        let (hits, mut fallback) = match hits {
            Ok(hits) => (hits, None),
            Err(code) => (Vec::new(), Some(code)),
        };
        let mut record = Record {
            seq: 0,
            vehicle: scene.vehicle.clone(),
            scene_seq: scene.seq,
            trigger: scene.trigger,
            scene: description.text.clone(),
            retrieved: hits
                .iter()
                .map(|h| Retrieved {
                    id: h.experience.id,
                    similarity: h.similarity,
                    mode: h.experience.mode,
                    speed: h.experience.speed,
                    situation: h.experience.situation.clone(),
                })
                .collect(),
            prompt: Vec::new(),
            reasoning: String::new(),
            mode: Mode::Sa,
            speed: SpeedCommand::Keep,
            source: DecisionSource::Fallback,
            fallback: None,
            latency_ms: 0.0,
            ttft_ms: None,
            applied: None,
            planner_counts: None,
        };
        if let (PolicyKind::Llm, Some(model)) = (self.policy, &self.model) {
            let retrieved: Vec<_> = hits.iter().map(|h| (&h.experience, h.similarity)).collect();
            record.prompt = policy::prompt(&description, &retrieved);
            let answer = model.complete(&record.prompt, "decision", &policy::answer_schema()).await;
            match answer {
                Ok(completion) => {
                    record.ttft_ms = Some(completion.ttft_ms);
                    match policy::parse(&completion.content) {
                        Ok(a) => {
                            (record.mode, record.speed, record.reasoning) = (a.mode, a.speed, a.reasoning);
                            record.source = DecisionSource::Llm;
                        }
                        Err(why) => {
                            fallback = Some("llm_invalid_answer".into());
                            record.reasoning = why;
                        }
                    }
                }
                Err(e) => {
                    fallback = Some(e.code().into());
                    record.reasoning = e.to_string();
                }
            }
        }
        if let (PolicyKind::Fixed, Some(fixed)) = (self.policy, self.fixed) {
            (record.mode, record.speed) = (fixed.mode, fixed.speed);
            record.source = DecisionSource::Fixed;
            record.reasoning = format!("always {fixed}");
        } else if self.policy == PolicyKind::Random {
            (record.mode, record.speed) = policy::random(scene);
            record.source = DecisionSource::Random;
            record.reasoning = "a uniformly random command".into();
        } else if record.source != DecisionSource::Llm {
            self.without_llm(scene, &description, &hits, &mut record, &mut fallback);
        }
        record.fallback = fallback;
        record.latency_ms = received.elapsed().as_secs_f64() * 1e3;
        record
    }

    /// The `rag` vote, or the rules when nothing votes (or the policy is `rule`). A fallback from the
    /// configured policy is marked as such.
    fn without_llm(
        &self,
        scene: &SceneSnapshot,
        description: &scene::Description,
        hits: &[Hit],
        record: &mut Record,
        fallback: &mut Option<String>,
    ) {
        let before = std::mem::take(&mut record.reasoning);
        let note = |text: String| if before.is_empty() { text } else { format!("{before}; {text}") };
        let vote = (self.policy != PolicyKind::Rule)
            .then(|| policy::rag(hits.iter().map(|h| (&h.experience, h.similarity)), &self.value))
            .flatten();
        match vote {
            Some(vote) => {
                (record.mode, record.speed) = (vote.mode, vote.speed);
                record.source = DecisionSource::Rag;
                record.reasoning = note(vote.reasoning());
            }
            None => {
                let rule = policy::rule(&self.rules, scene, description);
                (record.mode, record.speed) = (rule.mode, rule.speed);
                record.source = DecisionSource::Rule;
                record.reasoning = note(format!("rules: {}, {}", rule.mode_reason, rule.speed_reason));
                if self.policy == PolicyKind::Rag && fallback.is_none() {
                    *fallback = Some("no_experience".into());
                }
            }
        }
        if fallback.is_some() {
            record.source = DecisionSource::Fallback;
        }
    }
}
