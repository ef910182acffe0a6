//! How well the switcher decides, against the oracle's labels of a held-out test set: each policy
//! (`rule`, `rag`, `llm`, with or without retrieval) through switcher-svc's engine, and the `rag` vote by
//! what scenes are retrieved by: the feature vector, the text's embedding, or both (the mean of the two
//! cosines).

use std::path::Path;

use lap_proto::{Mode, SpeedCommand};
use serde::Serialize;
use switcher_svc::embed::{Embedder, ModelFiles};
use switcher_svc::experience::Experience;
use switcher_svc::index::Flat;
use switcher_svc::policy::PolicyKind;

use crate::experiences::OracleConfig;
use crate::race::reference_speed;
use crate::switcher::{Switcher, SwitcherSetup};

/// The shipped test split: situations 100001-100200 of the built-in circuit, labelled by the oracle
/// (`lap experiences --samples 200 --seed 100001`).
pub const TEST_SPLIT: &str = include_str!("../data/switcher-test.jsonl");

/// What a test scene is compared by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalKind {
    Features,
    Text,
    /// The mean of the feature and text similarities.
    Both,
}

/// Precision of one way of retrieving.
#[derive(Debug, Clone, Serialize)]
pub struct Precision {
    pub retrieval: RetrievalKind,
    pub k: usize,
    pub train: usize,
    pub test: usize,
    /// Both halves of the command right.
    pub precision: f64,
    pub mode_precision: f64,
    pub speed_precision: f64,
    /// Always answering the training set's most common command, for scale.
    pub majority_precision: f64,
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

fn embed_all(embedder: &mut Embedder, experiences: &[Experience]) -> anyhow::Result<Vec<Vec<f32>>> {
    experiences.iter().map(|e| Ok(embedder.embed(&e.situation)?)).collect()
}

/// The rag vote's precision on `test` with `train` as the database, for each of `kinds`; `model` is
/// needed for text retrieval.
pub fn rag_precision(
    train: &[Experience],
    test: &[Experience],
    k: usize,
    kinds: &[RetrievalKind],
    model: Option<&ModelFiles>,
) -> anyhow::Result<Vec<Precision>> {
    anyhow::ensure!(!train.is_empty() && !test.is_empty(), "the training and test sets must not be empty");
    let needs_text = kinds.iter().any(|k| *k != RetrievalKind::Features);
    let embedded = match (needs_text, model) {
        (false, _) => None,
        (true, Some(files)) => {
            let mut embedder = Embedder::load(files)?;
            Some((embed_all(&mut embedder, train)?, embed_all(&mut embedder, test)?))
        }
        (true, None) => anyhow::bail!("text retrieval needs the embedding model (--models)"),
    };
    let mut features = Flat::new(switcher_svc::scene::FEATURES);
    let mut texts = Flat::new(switcher_svc::embed::DIMENSION);
    for (i, e) in train.iter().enumerate() {
        features.insert(i as u64, &e.features)?;
        if let Some((train_vectors, _)) = &embedded {
            texts.insert(i as u64, &train_vectors[i])?;
        }
    }
    let majority = majority(train);
    let majority_hits = test.iter().filter(|e| (e.mode, e.speed) == majority).count();
    kinds
        .iter()
        .map(|&kind| {
            let (mut both, mut mode, mut speed) = (0usize, 0usize, 0usize);
            for (j, e) in test.iter().enumerate() {
                let by_features = || features.search(&e.features, train.len());
                let by_text = || texts.search(embedded.as_ref().map_or(&[][..], |(_, t)| &t[j]), train.len());
                let mut hits = match kind {
                    RetrievalKind::Features => by_features()?,
                    RetrievalKind::Text => by_text()?,
                    RetrievalKind::Both => {
                        let text: std::collections::HashMap<u64, f32> = by_text()?.into_iter().collect();
                        by_features()?.into_iter().map(|(id, s)| (id, 0.5 * (s + text[&id]))).collect()
                    }
                };
                hits.sort_by(|a, b| b.1.total_cmp(&a.1));
                hits.truncate(k);
                let vote = switcher_svc::policy::rag(hits.iter().map(|&(id, s)| (&train[id as usize], s)));
                if let Some(v) = vote {
                    both += usize::from(v.mode == e.mode && v.speed == e.speed);
                    mode += usize::from(v.mode == e.mode);
                    speed += usize::from(v.speed == e.speed);
                }
            }
            let share = |n: usize| n as f64 / test.len() as f64;
            Ok(Precision {
                retrieval: kind,
                k,
                train: train.len(),
                test: test.len(),
                precision: share(both),
                mode_precision: share(mode),
                speed_precision: share(speed),
                majority_precision: share(majority_hits),
            })
        })
        .collect()
}

/// The most common command in `set`.
fn majority(set: &[Experience]) -> (Mode, SpeedCommand) {
    let mut counts: Vec<((Mode, SpeedCommand), usize)> = Vec::new();
    for e in set {
        match counts.iter_mut().find(|(c, _)| *c == (e.mode, e.speed)) {
            Some((_, n)) => *n += 1,
            None => counts.push(((e.mode, e.speed), 1)),
        }
    }
    counts.into_iter().max_by_key(|(_, n)| *n).map_or((Mode::Sa, SpeedCommand::Keep), |(c, _)| c)
}

/// Precision of one switcher policy, asked through switcher-svc's engine as the service asks it.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyPrecision {
    pub policy: PolicyKind,
    /// Experiences retrieved per scene (0: without retrieval).
    pub k: usize,
    pub test: usize,
    pub precision: f64,
    pub mode_precision: f64,
    pub speed_precision: f64,
    /// Decisions the policy could not make itself.
    pub fallbacks: usize,
    /// Median decision time, ms, and the median time to the model's first token (`llm`).
    pub latency_ms_p50: f64,
    pub ttft_ms_p50: Option<f64>,
}

/// Asks `setup`'s policy about the scene of each of `test` (situations of `oracle`, drawn again from
/// their ids) and scores its decisions against their labels.
pub fn policy_precision(
    setup: &SwitcherSetup,
    oracle: &OracleConfig,
    test: &[Experience],
) -> anyhow::Result<PolicyPrecision> {
    anyhow::ensure!(!test.is_empty(), "the test set must not be empty");
    let switcher = Switcher::new(setup)?;
    let race = &oracle.race;
    let planned = reference_speed(&race.track, &race.car.with_grip_share(race.planning_grip), race.reference);
    let (mut both, mut mode, mut speed, mut fallbacks) = (0, 0, 0, 0);
    let (mut latency, mut ttft) = (Vec::new(), Vec::new());
    for e in test {
        let (_, scene) = crate::experiences::situation(oracle, &planned, e.id)?;
        anyhow::ensure!(
            switcher_svc::scene::describe(&scene).text == e.situation,
            "test experience {} is not situation {} of `lap experiences` on {}",
            e.id,
            e.id,
            race.track.name()
        );
        let (record, _) = switcher.decide(&scene);
        both += usize::from(record.mode == e.mode && record.speed == e.speed);
        mode += usize::from(record.mode == e.mode);
        speed += usize::from(record.speed == e.speed);
        fallbacks += usize::from(record.fallback.is_some());
        latency.push(record.latency_ms);
        ttft.extend(record.ttft_ms);
    }
    let share = |n: usize| n as f64 / test.len() as f64;
    Ok(PolicyPrecision {
        policy: setup.policy,
        k: setup.top_k,
        test: test.len(),
        precision: share(both),
        mode_precision: share(mode),
        speed_precision: share(speed),
        fallbacks,
        latency_ms_p50: median(&mut latency).unwrap_or(0.0),
        ttft_ms_p50: median(&mut ttft),
    })
}

fn median(values: &mut [f64]) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_database_of_ones_own_is_retrieved_from_and_a_file_that_is_not_one_is_refused() {
        let test = parse(TEST_SPLIT).expect("the test split").into_iter().take(4).collect::<Vec<_>>();
        let dir = std::env::temp_dir().join(format!("lap-eval-database-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let own = dir.join("experiences.jsonl");
        let text = test.iter().map(|e| serde_json::to_string(e).expect("json") + "\n").collect::<String>();
        std::fs::write(&own, &text).expect("written");
        let oracle = OracleConfig::shipped();
        // Each test scene finds itself in the database: its own label, every time.
        let setup = SwitcherSetup { experiences: Some(own.clone()), top_k: 1, ..SwitcherSetup::default() };
        let row = policy_precision(&setup, &oracle, &test).expect("scored");
        assert_eq!(row.precision, 1.0, "{row:?}");
        assert_eq!(std::fs::read_to_string(&own).expect("read"), text, "the database is only read");

        let wrong = dir.join("not-experiences.jsonl");
        std::fs::write(&wrong, "{\"op\":\"delete\",\"id\":1}\n").expect("written");
        let setup = SwitcherSetup { experiences: Some(wrong.clone()), ..SwitcherSetup::default() };
        let error = format!("{:#}", Switcher::new(&setup).expect_err("refused"));
        assert!(error.contains("not-experiences.jsonl") && error.contains("1 lines refused"), "{error}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
