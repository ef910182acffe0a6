//! How well the switcher decides, judged by regret against the outcome tables of a held-out test split:
//! each policy (`rule`, `rag`, `llm`, with or without retrieval) through switcher-svc's engine, beside the
//! oracle, the six constant commands and uniform random; and the `rag` policy by what scenes are
//! retrieved by: the feature vector (by cosine, as the service retrieves, or by Euclidean distance after
//! standardising each feature), the text's embedding, or both (the mean of the two cosines).

use std::path::Path;
use std::sync::Arc;

use lap_planner::reference::SpeedEnvelope;
use lap_planner::track::Track;
use lap_switcher::embed::{Embedder, ModelFiles};
use lap_switcher::experience::Experience;
use lap_switcher::index::Flat;
use lap_switcher::outcome::{Valuation, command_index};
use lap_switcher::policy::PolicyKind;
use serde::Serialize;

use crate::experiences::track_of;
use crate::outcomes::{DECISIVE, PolicyFigures, Scored, baselines, best_constant, figures, only_best, score};
use crate::setup::reference_speed;
use crate::situations::OracleConfig;
use crate::switcher::{Switcher, SwitcherSetup};

/// The shipped test split: stratified situations of the built-in circuit (seeds from 100001) and of
/// Macau (seeds from 200001) with their outcome tables (docs/measurements.md gives the `lap experiences` commands).
pub const TEST_SPLIT: &str = include_str!("../data/switcher-test.jsonl");

/// What a test scene is compared by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalKind {
    /// The cosine of the feature vectors (the service's retrieval).
    Features,
    /// The Euclidean distance `d` between feature vectors with each feature standardised by the training
    /// set's mean and standard deviation; similarity `1 / (1 + d)`.
    Standardised,
    Text,
    /// The mean of the feature and text similarities.
    Both,
}

/// Reads a JSONL file of experiences; an unreadable line is an error naming it.
pub fn read(path: &Path) -> anyhow::Result<Vec<Experience>> {
    parse(&std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// Experiences from JSONL text.
pub fn parse(text: &str) -> anyhow::Result<Vec<Experience>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(k, l)| serde_json::from_str(l).map_err(|e| anyhow::anyhow!("line {}: {e}", k + 1)))
        .collect()
}

/// A test split scored: the scenes with a clean command (each with its score), and how many had none.
#[derive(Debug, Clone)]
pub struct Judged {
    pub scenes: Vec<(Experience, Scored)>,
    pub no_clean_command: usize,
}

impl Judged {
    /// Scores each of `test` (each needs its outcome table) by `value`, ties within `tie_share`.
    pub fn new(test: Vec<Experience>, value: &Valuation, tie_share: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(!test.is_empty(), "the test set must not be empty");
        let mut judged = Self { scenes: Vec::with_capacity(test.len()), no_clean_command: 0 };
        for e in test {
            let table = e.outcomes.as_ref().ok_or_else(|| {
                anyhow::anyhow!("test experience {} has no outcome table: write the split with `lap experiences`", e.id)
            })?;
            let scored = score(value, tie_share, table);
            if scored.no_clean_command() {
                judged.no_clean_command += 1;
            } else {
                judged.scenes.push((e, scored));
            }
        }
        Ok(judged)
    }

    fn scored(&self) -> Vec<&Scored> {
        self.scenes.iter().map(|(_, s)| s).collect()
    }

    /// The oracle, the constants and uniform random on these scenes.
    pub fn baselines(&self) -> Vec<PolicyFigures> {
        baselines(&self.scored(), &self.scenes.iter().map(|(e, _)| e.id).collect::<Vec<_>>())
    }

    /// Scenes whose tie set holds at most [`DECISIVE`] commands.
    pub fn decisive(&self) -> usize {
        self.scenes.iter().filter(|(_, s)| s.ties.len() <= DECISIVE).count()
    }
}

/// The oracles a test split's situations are drawn again by, one per track, each with its planner's v*.
#[derive(Debug, Clone)]
pub struct Oracles(Vec<(OracleConfig, SpeedEnvelope)>);

impl Oracles {
    /// The shipped split's: the built-in circuit, and Macau when its file is given.
    pub fn shipped(macau: Option<Arc<Track>>) -> Self {
        let tracks = std::iter::once(Arc::new(Track::builtin())).chain(macau);
        Self(
            tracks
                .map(|track| {
                    let oracle = OracleConfig::shipped(track);
                    let race = &oracle.race;
                    let planned =
                        reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
                    (oracle, planned)
                })
                .collect(),
        )
    }

    /// The oracle of `e`'s track and its planner's v*.
    pub fn of(&self, e: &Experience) -> anyhow::Result<(&OracleConfig, &SpeedEnvelope)> {
        let track = track_of(e).ok_or_else(|| anyhow::anyhow!("experience {} is not the oracle's", e.id))?;
        let found = self.0.iter().find(|(o, _)| o.race.track.name() == track);
        found.map(|(o, planned)| (o, planned)).ok_or_else(|| {
            anyhow::anyhow!("test experience {} is on track {track}, which is not loaded (--macau for Macau)", e.id)
        })
    }
}

/// Asks `setup`'s policy about the scene of each judged test experience (its situation drawn again) and
/// scores its choices.
pub fn policy_figures(setup: &SwitcherSetup, oracles: &Oracles, judged: &Judged) -> anyhow::Result<PolicyFigures> {
    let switcher = Switcher::new(setup)?;
    let (mut choices, mut times, mut fallbacks) = (Vec::with_capacity(judged.scenes.len()), Vec::new(), 0);
    for (e, _) in &judged.scenes {
        let (oracle, planned) = oracles.of(e)?;
        let race = &oracle.race;
        let (_, scene) = crate::situations::situation(oracle, planned, e.id)?;
        anyhow::ensure!(
            lap_switcher::scene::describe(&scene).text == e.situation,
            "test experience {} is not situation {} of `lap experiences` on {}",
            e.id,
            e.id,
            race.track.name()
        );
        let (record, _) = switcher.decide(&scene);
        choices.push(command_index(record.mode, record.speed));
        times.push(record.latency_ms);
        fallbacks += usize::from(record.fallback.is_some());
    }
    Ok(PolicyFigures { fallbacks, ..figures(&setup_name(setup), &judged.scored(), &choices, median(&mut times)) })
}

/// E.g. `rag (k 5)`, `llm (no retrieval)`, `rule`.
pub fn setup_name(setup: &SwitcherSetup) -> String {
    let policy = serde_json::json!(setup.policy).as_str().unwrap_or_default().to_string();
    match (setup.policy, setup.top_k) {
        (PolicyKind::Fixed, _) => setup.fixed.map_or(policy, |command| format!("fixed {command}")),
        (PolicyKind::Rule | PolicyKind::Random, _) => policy,
        (_, 0) => format!("{policy} (no retrieval)"),
        (_, k) => format!("{policy} (k {k})"),
    }
}

/// The switcher's judgement on a test split.
#[derive(Debug, Clone, Serialize)]
pub struct SwitcherEval {
    pub test: usize,
    /// Scenes where every command met trouble in some future: counted, left out of the rest.
    pub no_clean_command: usize,
    pub decisive: usize,
    /// Whether switching can pay on this split at all: the shares of scenes where only FD's commands, or
    /// only SA's, are in the tie set (how often the best constant is in it is its row's `accuracy`).
    pub only_fd_best: f64,
    pub only_sa_best: f64,
    /// The oracle, the six constants and random, then each policy asked.
    pub rows: Vec<PolicyFigures>,
}

impl SwitcherEval {
    /// The baselines on `judged`, then `policies`.
    pub fn new(judged: &Judged, policies: Vec<PolicyFigures>) -> Self {
        let mut rows = judged.baselines();
        rows.extend(policies);
        let scored = judged.scored();
        Self {
            test: judged.scenes.len() + judged.no_clean_command,
            no_clean_command: judged.no_clean_command,
            decisive: judged.decisive(),
            only_fd_best: only_best(&scored, lap_proto::Mode::Fd),
            only_sa_best: only_best(&scored, lap_proto::Mode::Sa),
            rows,
        }
    }
}

/// The baselines and each of `setups` on `judged`.
pub fn switcher_eval(setups: &[SwitcherSetup], oracles: &Oracles, judged: &Judged) -> anyhow::Result<SwitcherEval> {
    let policies = setups.iter().map(|setup| policy_figures(setup, oracles, judged)).collect::<anyhow::Result<_>>()?;
    Ok(SwitcherEval::new(judged, policies))
}

fn embed_all(embedder: &mut Embedder, experiences: &[&Experience]) -> anyhow::Result<Vec<Vec<f32>>> {
    experiences.iter().map(|e| Ok(embedder.embed(&e.situation)?)).collect()
}

/// The `rag` policy's figures on `judged` with `train` as the database, retrieving `k` by each of
/// `kinds`; `model` is needed for text retrieval. Where no experience has a say, the choice is the best
/// constant's.
pub fn rag_figures(
    train: &[Experience],
    judged: &Judged,
    k: usize,
    kinds: &[RetrievalKind],
    model: Option<&ModelFiles>,
    value: &Valuation,
) -> anyhow::Result<Vec<PolicyFigures>> {
    anyhow::ensure!(!train.is_empty(), "the training set must not be empty");
    let test: Vec<&Experience> = judged.scenes.iter().map(|(e, _)| e).collect();
    let needs_text = kinds.iter().any(|k| matches!(k, RetrievalKind::Text | RetrievalKind::Both));
    let embedded = match (needs_text, model) {
        (false, _) => None,
        (true, Some(files)) => {
            let mut embedder = Embedder::load(files)?;
            Some((embed_all(&mut embedder, &train.iter().collect::<Vec<_>>())?, embed_all(&mut embedder, &test)?))
        }
        (true, None) => anyhow::bail!("text retrieval needs the embedding model (--models)"),
    };
    let mut features = Flat::new(lap_switcher::scene::FEATURES);
    let mut texts = Flat::new(lap_switcher::embed::DIMENSION);
    for (i, e) in train.iter().enumerate() {
        features.insert(i as u64, &e.features)?;
        if let Some((train_vectors, _)) = &embedded {
            texts.insert(i as u64, &train_vectors[i])?;
        }
    }
    let standardised = Standardised::new(train);
    let fallback = best_constant(&judged.baselines()).policy.clone();
    let fallback =
        lap_switcher::outcome::COMMANDS.iter().position(|c| crate::outcomes::label(*c) == fallback).unwrap_or(0);
    kinds
        .iter()
        .map(|&kind| {
            let mut choices = Vec::with_capacity(test.len());
            for (j, e) in test.iter().enumerate() {
                let by_features = || features.search(&e.features, train.len());
                let by_text = || texts.search(embedded.as_ref().map_or(&[][..], |(_, t)| &t[j]), train.len());
                let mut hits = match kind {
                    RetrievalKind::Features => by_features()?,
                    RetrievalKind::Standardised => standardised.nearest(&e.features),
                    RetrievalKind::Text => by_text()?,
                    RetrievalKind::Both => {
                        let text: std::collections::HashMap<u64, f32> = by_text()?.into_iter().collect();
                        by_features()?.into_iter().map(|(id, s)| (id, 0.5 * (s + text[&id]))).collect()
                    }
                };
                hits.sort_by(|a, b| b.1.total_cmp(&a.1));
                hits.truncate(k);
                let vote = lap_switcher::policy::rag(hits.iter().map(|&(id, s)| (&train[id as usize], s)), value);
                choices.push(vote.map_or(fallback, |v| command_index(v.mode, v.speed)));
            }
            let name = format!("rag by {} (k {k})", serde_json::json!(kind).as_str().unwrap_or_default());
            Ok(figures(&name, &judged.scored(), &choices, None))
        })
        .collect()
}

/// The training set's features, each standardised by its mean and standard deviation over the set (a
/// feature that never varies is left unscaled).
struct Standardised {
    mean: Vec<f64>,
    scale: Vec<f64>,
    rows: Vec<Vec<f64>>,
}

impl Standardised {
    fn new(train: &[Experience]) -> Self {
        let n = train.len().max(1) as f64;
        let dimension = lap_switcher::scene::FEATURES;
        let column = |i: usize| train.iter().map(move |e| f64::from(e.features.get(i).copied().unwrap_or(0.0)));
        let mean: Vec<f64> = (0..dimension).map(|i| column(i).sum::<f64>() / n).collect();
        let scale = (0..dimension)
            .map(|i| {
                let sd = (column(i).map(|x| (x - mean[i]).powi(2)).sum::<f64>() / n).sqrt();
                if sd > 1e-6 { sd } else { 1.0 }
            })
            .collect();
        let mut standardised = Self { mean, scale, rows: Vec::new() };
        standardised.rows = train.iter().map(|e| standardised.of(&e.features)).collect();
        standardised
    }

    fn of(&self, features: &[f32]) -> Vec<f64> {
        (0..self.mean.len())
            .map(|i| (f64::from(features.get(i).copied().unwrap_or(0.0)) - self.mean[i]) / self.scale[i])
            .collect()
    }

    /// Every training row's id (its index) and similarity `1 / (1 + d)` to `features`.
    fn nearest(&self, features: &[f32]) -> Vec<(u64, f32)> {
        let query = self.of(features);
        self.rows
            .iter()
            .enumerate()
            .map(|(i, row)| {
                let d = row.iter().zip(&query).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
                (i as u64, (1.0 / (1.0 + d)) as f32)
            })
            .collect()
    }
}

fn median(values: &mut [f64]) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied()
}

/// The figures as a markdown table.
pub fn markdown(eval: &SwitcherEval) -> String {
    use std::fmt::Write as _;
    let best = best_constant(&eval.rows);
    let mut md = format!(
        "headroom: the best constant, {}, is in the tie set in {:.0} % of scenes and gives away {:.2} % against the \
         per-scene best; only FD is best in {:.0} %, only SA in {:.0} %\n\n",
        best.policy,
        100.0 * best.accuracy,
        100.0 * best.regret.mean,
        100.0 * eval.only_fd_best,
        100.0 * eval.only_sa_best
    );
    md += &format!(
        "{} test scenes ({} with no clean command left out, {} decisive):\n\n\
         | policy | regret (95 % CI) | unsafe | in tie set | decisive right | FD share | decision (ms) | fallbacks |\n\
         |---|---|---|---|---|---|---|---|\n",
        eval.test, eval.no_clean_command, eval.decisive
    );
    for r in &eval.rows {
        let _ = writeln!(
            md,
            "| {} | {:.2} % ({:.2}-{:.2}) | {:.1} % | {:.0} % | {:.0} % | {:.0} % | {} | {} |",
            r.policy,
            100.0 * r.regret.mean,
            100.0 * r.regret.low,
            100.0 * r.regret.high,
            100.0 * r.unsafe_rate,
            100.0 * r.accuracy,
            100.0 * r.decisive_accuracy,
            100.0 * r.fd_share,
            r.decision_ms.map_or("-".into(), |t| format!("{t:.2}")),
            r.fallbacks
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardised_retrieval_weighs_each_feature_by_its_spread() {
        let mut train = parse(TEST_SPLIT).expect("the test split").into_iter().take(3).collect::<Vec<_>>();
        let rows: [[f32; 2]; 3] = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.1]];
        for (e, row) in train.iter_mut().zip(rows) {
            e.features = [row[0], row[1]].into_iter().chain([0.5; lap_switcher::scene::FEATURES - 2]).collect();
        }
        let standardised = Standardised::new(&train);
        let mut query = train[0].features.clone();
        query[0] = 0.3;
        // Feature 1 spreads ten times less than feature 0 (0.1 x sqrt(2) / 3 against sqrt(2) / 3): row 2's
        // 0.1 of it is farther than row 1's whole step of feature 0, and the constant features count for
        // nothing. Unscaled, row 2 would come second.
        let mut hits = standardised.nearest(&query);
        hits.sort_by(|a, b| b.1.total_cmp(&a.1));
        assert_eq!(hits.iter().map(|h| h.0).collect::<Vec<_>>(), [0, 1, 2], "{hits:?}");
        assert!((hits[0].1 - 1.0 / (1.0 + 0.3 / (2.0f32.sqrt() / 3.0))).abs() < 1e-5, "{hits:?}");
    }

    #[test]
    fn a_database_of_ones_own_is_retrieved_from_and_a_file_that_is_not_one_is_refused() {
        let test = parse(TEST_SPLIT).expect("the test split").into_iter().take(4).collect::<Vec<_>>();
        let dir = std::env::temp_dir().join(format!("lap-eval-database-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let own = dir.join("experiences.jsonl");
        let text = test.iter().map(|e| serde_json::to_string(e).expect("json") + "\n").collect::<String>();
        std::fs::write(&own, &text).expect("written");
        let judged = Judged::new(test, &Valuation::default(), crate::outcomes::TIE_SHARE).expect("tables");
        // Each test scene finds itself in the database: its own table predicts its best command.
        let setup = SwitcherSetup { experiences: Some(own.clone()), top_k: 1, ..SwitcherSetup::default() };
        let row = policy_figures(&setup, &Oracles::shipped(None), &judged).expect("scored");
        assert_eq!((row.regret.mean, row.accuracy, row.scenes), (0.0, 1.0, judged.scenes.len()), "{row:?}");
        assert_eq!(std::fs::read_to_string(&own).expect("read"), text, "the database is only read");

        let wrong = dir.join("not-experiences.jsonl");
        std::fs::write(&wrong, "{\"op\":\"delete\",\"id\":1}\n").expect("written");
        let setup = SwitcherSetup { experiences: Some(wrong.clone()), ..SwitcherSetup::default() };
        let error = format!("{:#}", Switcher::new(&setup).expect_err("refused"));
        assert!(error.contains("not-experiences.jsonl") && error.contains("1 lines refused"), "{error}");

        let old = dir.join("schema-1.jsonl");
        let line = r#"{"id":3,"situation":"s","features":[0,0,0,0,0,0,0,0,0,0,0,0,0],"mode":"fd","speed":"keep","rationale":"","outcome":"","provenance":""}"#;
        std::fs::write(&old, format!("{line}\n")).expect("written");
        let error = format!("{:#}", read(&old).expect_err("refused"));
        assert!(error.contains("schema 1") && error.contains("lap experiences"), "{error}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
