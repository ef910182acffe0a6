//! The experience database U with its retrieval index, kept in step: every put and delete goes to the
//! index and then the durable store, so a search never misses what the store holds nor returns what a
//! delete took out. The index is filled from the log when it opens empty: always the in-process `Flat`,
//! a Qdrant collection only when new (a fleet's collection holds what every replica put). Retrieval is by
//! the scene's feature vector (no model needed) or by its text's embedding (all-MiniLM-L6-v2, when the
//! model's files are configured).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::embed::{DIMENSION, Embedder};
use crate::experience::{Experience, ExperienceError, Replay, Store};
use crate::index::{Flat, Index, IndexError};
use crate::qdrant::{QdrantConfig, QdrantIndex};
use crate::scene::FEATURES;

/// What a scene is compared by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Retrieval {
    /// The 13-value feature vector (`scene::features`).
    Features,
    /// The description text's embedding.
    Text,
}

#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error(transparent)]
    Store(#[from] ExperienceError),
    #[error("the index: {0}")]
    Index(#[from] IndexError),
    #[error("embedding: {0}")]
    Embed(#[from] crate::embed::EmbedError),
    #[error("text retrieval needs the embedding model's files")]
    NoModel,
    /// Not one line of the file is a log record: most likely a file of experiences (what `lap
    /// experiences` writes), which seeds a log rather than being one.
    #[error("{path}: none of its {skipped} lines is a log record (a put or a delete), first: {first}")]
    NotALog { path: String, skipped: usize, first: String },
}

impl MemoryError {
    /// A stable short code for counters.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Store(e) => e.code(),
            Self::Index(_) => "index",
            Self::Embed(_) => "embed",
            Self::NoModel => "no_model",
            Self::NotALog { .. } => "not_a_log",
        }
    }
}

/// An experience found for a query, with its similarity.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Hit {
    pub similarity: f32,
    pub experience: Experience,
}

#[derive(Debug)]
pub struct Memory {
    store: Store,
    index: Box<dyn Index>,
    embedder: Option<Embedder>,
    retrieval: Retrieval,
}

/// What opening the memory found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Opened {
    pub replay: Replay,
    /// Experiences imported from the seed because the log was new.
    pub seeded: usize,
    /// Seed lines refused, with why.
    pub seed_refused: Vec<String>,
}

/// Where the memory's index is.
#[derive(Debug, Clone)]
pub enum Backend {
    /// Exact search in process.
    Flat,
    /// A Qdrant collection.
    Qdrant(QdrantConfig),
}

impl Memory {
    /// Opens the log at `path`; a new one (no line yet) is filled from `seed` (JSONL, one experience a
    /// line) first, while a log that has lines is never seeded again (its deletes stay deleted). A file
    /// none of whose lines is a record is refused. Text retrieval needs `embedder`.
    pub fn open(
        path: &Path,
        retrieval: Retrieval,
        embedder: Option<Embedder>,
        backend: Backend,
        seed: &str,
    ) -> Result<(Self, Opened), MemoryError> {
        if retrieval == Retrieval::Text && embedder.is_none() {
            return Err(MemoryError::NoModel);
        }
        let (mut store, replay) = Store::open(path)?;
        if replay.records == 0 && replay.skipped > 0 {
            let first = replay.errors.first().cloned().unwrap_or_default();
            return Err(MemoryError::NotALog { path: path.display().to_string(), skipped: replay.skipped, first });
        }
        let mut opened = Opened { replay, ..Opened::default() };
        if opened.replay.records == 0 {
            (opened.seeded, opened.seed_refused) = store.import(seed.as_bytes())?;
        }
        let dimension = match retrieval {
            Retrieval::Features => FEATURES,
            Retrieval::Text => DIMENSION,
        };
        let index: Box<dyn Index> = match backend {
            Backend::Flat => Box::new(Flat::new(dimension)),
            Backend::Qdrant(config) => Box::new(QdrantIndex::connect(&config, dimension)?),
        };
        let mut memory = Self { store, index, embedder, retrieval };
        if memory.index.is_empty()? {
            let all: Vec<Experience> = memory.store.iter().cloned().collect();
            // In batches: one request each for a remote index, well under gRPC's 4 MB message limit.
            for chunk in all.chunks(256) {
                let vectors =
                    chunk.iter().map(|e| memory.vector(&e.situation, &e.features)).collect::<Result<Vec<_>, _>>()?;
                let batch: Vec<(&Experience, &[f32])> = chunk.iter().zip(&vectors).map(|(e, v)| (e, &v[..])).collect();
                memory.index.put(&batch)?;
            }
        }
        Ok((memory, opened))
    }

    pub fn retrieval(&self) -> Retrieval {
        self.retrieval
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    fn vector(&mut self, text: &str, features: &[f32]) -> Result<Vec<f32>, MemoryError> {
        match (self.retrieval, self.embedder.as_mut()) {
            (Retrieval::Features, _) => Ok(features.to_vec()),
            (Retrieval::Text, Some(embedder)) => Ok(embedder.embed(text)?),
            (Retrieval::Text, None) => Err(MemoryError::NoModel),
        }
    }

    /// Keeps `experience` (replacing one with its id) durably and in the index.
    pub fn put(&mut self, experience: Experience) -> Result<(), MemoryError> {
        experience.validate()?;
        let vector = self.vector(&experience.situation, &experience.features)?;
        self.index.put(&[(&experience, &vector)])?;
        self.store.put(experience)?;
        Ok(())
    }

    /// Deletes experience `id`; whether it existed.
    pub fn delete(&mut self, id: u64) -> Result<bool, MemoryError> {
        self.index.delete(id)?;
        Ok(self.store.delete(id)?)
    }

    /// The `k` experiences most similar to a scene described by `text` and `features`.
    pub fn retrieve(&mut self, text: &str, features: &[f32], k: usize) -> Result<Vec<Hit>, MemoryError> {
        if k == 0 {
            return Ok(Vec::new());
        }
        let query = self.vector(text, features)?;
        let found = self.index.nearest(&query, k)?;
        Ok(found
            .into_iter()
            .filter_map(|f| {
                let experience = f.experience.or_else(|| self.store.get(f.id).cloned())?;
                Some(Hit { similarity: f.similarity, experience })
            })
            .collect())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use lap_proto::{Mode, SpeedCommand};

    use super::*;

    fn experience(id: u64, lead: f32, mode: Mode) -> Experience {
        let mut features = vec![0.3; FEATURES];
        features[6] = lead;
        Experience {
            id,
            situation: format!("lead at {lead}"),
            features,
            mode,
            speed: SpeedCommand::Keep,
            rationale: String::new(),
            outcome: String::new(),
            provenance: "test".into(),
        }
    }

    #[test]
    fn a_new_log_is_seeded_and_puts_and_deletes_reach_the_index() {
        let dir = std::env::temp_dir().join(format!("lap-memory-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("u.jsonl");
        let seed = [experience(0, 0.1, Mode::Sa), experience(1, 1.0, Mode::Fd)]
            .iter()
            .map(|e| serde_json::to_string(e).unwrap() + "\n")
            .collect::<String>()
            + "not json\n";
        let (mut memory, opened) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        assert_eq!((opened.seeded, opened.seed_refused.len()), (2, 1), "{opened:?}");
        let near_lead = experience(9, 0.12, Mode::Sa).features;
        let hits = memory.retrieve("", &near_lead, 1).unwrap();
        assert_eq!(hits[0].experience.id, 0);
        memory.delete(0).unwrap();
        memory.put(experience(5, 0.11, Mode::Sa)).unwrap();
        assert_eq!(memory.retrieve("", &near_lead, 1).unwrap()[0].experience.id, 5);
        drop(memory);
        // Reopened, the log wins over the seed.
        let (memory, opened) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        assert_eq!((opened.seeded, memory.store().len()), (0, 2));
        assert!(matches!(Memory::open(&path, Retrieval::Text, None, Backend::Flat, &seed), Err(MemoryError::NoModel)));
        // Emptied by deletes, it stays empty: what was deleted does not come back from the seed.
        let (mut memory, _) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        memory.delete(1).unwrap();
        memory.delete(5).unwrap();
        drop(memory);
        let (memory, opened) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        assert_eq!((opened.seeded, memory.store().len()), (0, 0));
        // A file of experiences is a seed, not a log: refused, and left as it was.
        let plain = dir.join("experiences.jsonl");
        std::fs::write(&plain, &seed).unwrap();
        let refused = Memory::open(&plain, Retrieval::Features, None, Backend::Flat, &seed).unwrap_err();
        assert!(matches!(refused, MemoryError::NotALog { skipped: 3, .. }), "{refused}");
        assert_eq!(std::fs::read_to_string(&plain).unwrap(), seed);
    }
}
