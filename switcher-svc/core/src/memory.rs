//! The experience database U with its retrieval index, kept in step: every put and delete goes to the
//! durable store first and then to the index; what the index refused is retried at the next put or
//! retrieval, and a search never returns what a delete took out. The memory is shared by reference:
//! puts and deletes take turns, while a search holds no lock across the index's call (a remote index's
//! round trip), only the store's for the moment it reads the experiences found. The index is filled from
//! the log when it opens empty: always the in-process `Flat`, a shared one (a Qdrant collection) only
//! when new (a fleet's collection holds what every replica put). Retrieval is by the scene's feature
//! vector (no model needed) or by its text's embedding (all-MiniLM-L6-v2, when the model's files are
//! configured).

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::{Mutex, MutexGuard, PoisonError, RwLock};

use serde::{Deserialize, Serialize};

use crate::embed::{DIMENSION, Embedder};
use crate::experience::{Experience, ExperienceError, Replay, Store};
use crate::index::{Flat, Index, IndexError};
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

impl Retrieval {
    /// How many values the vectors it compares hold.
    pub fn dimension(self) -> usize {
        match self {
            Self::Features => FEATURES,
            Self::Text => DIMENSION,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error(transparent)]
    Store(#[from] ExperienceError),
    #[error("the index: {0}")]
    Index(#[from] IndexError),
    /// The experience is in the log; the index refused it, and it is retried at the next put or retrieval.
    #[error("experience {id} is logged, but the index refused it ({error}); it is retried")]
    Unindexed { id: u64, error: IndexError },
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
            Self::Index(_) | Self::Unindexed { .. } => "index",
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
    store: Mutex<Store>,
    index: Box<dyn Index>,
    embedder: Option<Mutex<Embedder>>,
    retrieval: Retrieval,
    /// Taken by each put and delete for its whole course, so the index takes them in the log's order.
    writes: Mutex<()>,
    /// Logged puts and deletes the index has not taken yet.
    unindexed: Mutex<BTreeSet<u64>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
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
#[derive(Debug)]
pub enum Backend {
    /// Exact search in process.
    Flat,
    /// An index elsewhere (switcher-svc's Qdrant collection a fleet shares), of vectors of
    /// [`Retrieval::dimension`] values.
    Shared(Box<dyn Index>),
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
        let index: Box<dyn Index> = match backend {
            Backend::Flat => Box::new(RwLock::new(Flat::new(retrieval.dimension()))),
            Backend::Shared(index) => index,
        };
        Ok((Self::with_index(store, index, embedder, retrieval)?, opened))
    }

    /// The memory over an opened `store` and `index`, the index filled from the store if it is empty.
    fn with_index(
        store: Store,
        index: Box<dyn Index>,
        embedder: Option<Embedder>,
        retrieval: Retrieval,
    ) -> Result<Self, MemoryError> {
        let memory = Self {
            store: Mutex::new(store),
            index,
            embedder: embedder.map(Mutex::new),
            retrieval,
            writes: Mutex::new(()),
            unindexed: Mutex::default(),
        };
        if memory.index.is_empty()? {
            let all: Vec<Experience> = memory.store().iter().cloned().collect();
            // In batches: one request each for a remote index, well under gRPC's 4 MB message limit.
            for chunk in all.chunks(256) {
                let vectors =
                    chunk.iter().map(|e| memory.vector(&e.situation, &e.features)).collect::<Result<Vec<_>, _>>()?;
                let batch: Vec<(&Experience, &[f32])> = chunk.iter().zip(&vectors).map(|(e, v)| (e, &v[..])).collect();
                memory.index.put(&batch)?;
            }
        }
        Ok(memory)
    }

    pub fn retrieval(&self) -> Retrieval {
        self.retrieval
    }

    /// What `read` makes of the store, under its lock (a put waits meanwhile; `read` inside `read`, or a
    /// put inside it, would wait for ever, so nothing but the store is reachable there).
    pub fn read<T>(&self, read: impl FnOnce(&Store) -> T) -> T {
        read(&self.store())
    }

    fn store(&self) -> MutexGuard<'_, Store> {
        lock(&self.store)
    }

    fn vector(&self, text: &str, features: &[f32]) -> Result<Vec<f32>, MemoryError> {
        match (self.retrieval, &self.embedder) {
            (Retrieval::Features, _) => Ok(features.to_vec()),
            (Retrieval::Text, Some(embedder)) => Ok(lock(embedder).embed(text)?),
            (Retrieval::Text, None) => Err(MemoryError::NoModel),
        }
    }

    /// Keeps `experience` (replacing one with its id) durably, then in the index.
    pub fn put(&self, experience: Experience) -> Result<(), MemoryError> {
        experience.validate()?;
        // The vector first: an experience that cannot be indexed at all is refused before it is logged.
        let vector = self.vector(&experience.situation, &experience.features)?;
        let id = experience.id;
        let _turn = lock(&self.writes);
        self.store().put(experience.clone())?;
        if let Err(error) = self.index.put(&[(&experience, &vector)]) {
            lock(&self.unindexed).insert(id);
            return Err(MemoryError::Unindexed { id, error });
        }
        lock(&self.unindexed).remove(&id);
        self.reindex()
    }

    /// Deletes experience `id` durably, then from the index; whether it existed.
    pub fn delete(&self, id: u64) -> Result<bool, MemoryError> {
        let _turn = lock(&self.writes);
        if !self.store().delete(id)? {
            return Ok(false);
        }
        lock(&self.unindexed).insert(id);
        self.reindex()?;
        Ok(true)
    }

    /// Brings the index up to the log for every id it has not taken yet (the caller has the writes'
    /// turn); each stays pending until the index takes it, and the first refusal is returned.
    fn reindex(&self) -> Result<(), MemoryError> {
        let pending: Vec<u64> = lock(&self.unindexed).iter().copied().collect();
        for id in pending {
            let experience = self.store().get(id).cloned();
            let result = match experience {
                Some(e) => self.vector(&e.situation, &e.features).and_then(|v| Ok(self.index.put(&[(&e, &v)])?)),
                None => Ok(self.index.delete(id)?),
            };
            if let Err(e) = result {
                let error = match e {
                    MemoryError::Index(error) => error,
                    other => IndexError::Backend(other.to_string()),
                };
                return Err(MemoryError::Unindexed { id, error });
            }
            lock(&self.unindexed).remove(&id);
        }
        Ok(())
    }

    /// The `k` experiences most similar to a scene described by `text` and `features`.
    pub fn retrieve(&self, text: &str, features: &[f32], k: usize) -> Result<Vec<Hit>, MemoryError> {
        if k == 0 {
            return Ok(Vec::new());
        }
        // What the index refused is retried here too, unless a put or delete is under way.
        if !lock(&self.unindexed).is_empty()
            && let Ok(_turn) = self.writes.try_lock()
        {
            let _ = self.reindex();
        }
        let query = self.vector(text, features)?;
        let found = self.index.nearest(&query, k)?;
        // What the index has not caught up with stays out of this search.
        let unindexed = lock(&self.unindexed).clone();
        let store = self.store();
        Ok(found
            .into_iter()
            .filter(|f| !unindexed.contains(&f.id))
            .filter_map(|f| {
                let experience = f.experience.or_else(|| store.get(f.id).cloned())?;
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
            outcomes: None,
        }
    }

    /// A Flat index whose puts can be made to fail, or to wait at a gate until it opens.
    #[derive(Debug)]
    struct Unreliable {
        flat: RwLock<Flat>,
        failing: std::sync::atomic::AtomicBool,
        gate: Mutex<bool>,
        opened: std::sync::Condvar,
    }

    impl Index for std::sync::Arc<Unreliable> {
        fn put(&self, batch: &[(&Experience, &[f32])]) -> Result<(), IndexError> {
            let mut closed = self.gate.lock().unwrap();
            while *closed {
                closed = self.opened.wait(closed).unwrap();
            }
            if self.failing.load(std::sync::atomic::Ordering::SeqCst) {
                return Err(IndexError::Backend("unreachable".into()));
            }
            self.flat.put(batch)
        }
        fn delete(&self, id: u64) -> Result<(), IndexError> {
            if self.failing.load(std::sync::atomic::Ordering::SeqCst) {
                return Err(IndexError::Backend("unreachable".into()));
            }
            self.flat.delete(id)
        }
        fn is_empty(&self) -> Result<bool, IndexError> {
            self.flat.is_empty()
        }
        fn nearest(&self, query: &[f32], k: usize) -> Result<Vec<crate::index::Found>, IndexError> {
            self.flat.nearest(query, k)
        }
    }

    fn unreliable(name: &str) -> (Memory, std::sync::Arc<Unreliable>) {
        let dir = std::env::temp_dir().join(format!("lap-memory-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (store, _) = Store::open(&dir.join("u.jsonl")).unwrap();
        let index = std::sync::Arc::new(Unreliable {
            flat: RwLock::new(Flat::new(FEATURES)),
            failing: Default::default(),
            gate: Mutex::new(false),
            opened: Default::default(),
        });
        let memory = Memory::with_index(store, Box::new(index.clone()), None, Retrieval::Features).unwrap();
        (memory, index)
    }

    #[test]
    fn an_experience_the_index_refused_is_logged_and_indexed_once_it_can_be() {
        let (memory, index) = unreliable("refused");
        let query = experience(0, 0.5, Mode::Sa).features;
        index.failing.store(true, std::sync::atomic::Ordering::SeqCst);
        let refused = memory.put(experience(0, 0.5, Mode::Sa)).unwrap_err();
        assert!(matches!(refused, MemoryError::Unindexed { id: 0, .. }), "{refused}");
        assert!(memory.read(|s| s.get(0).is_some()), "the log has it");
        assert!(memory.retrieve("", &query, 1).unwrap().is_empty());
        index.failing.store(false, std::sync::atomic::Ordering::SeqCst);
        assert_eq!(memory.retrieve("", &query, 1).unwrap()[0].experience.id, 0, "retried at the search");
        // Two deletes the index refuses: both stay pending, and both reach it once it answers.
        memory.put(experience(1, 0.9, Mode::Fd)).unwrap();
        index.failing.store(true, std::sync::atomic::Ordering::SeqCst);
        assert!(memory.delete(0).is_err() && memory.delete(1).is_err());
        assert_eq!(memory.read(Store::len), 0, "the log has both deletes");
        index.failing.store(false, std::sync::atomic::Ordering::SeqCst);
        assert!(memory.retrieve("", &query, 1).unwrap().is_empty());
        assert!(index.flat.is_empty().unwrap(), "every refused delete reached the index");
    }

    #[test]
    fn a_search_goes_on_while_a_put_waits_on_the_index() {
        let (memory, index) = unreliable("waits");
        memory.put(experience(0, 0.5, Mode::Sa)).unwrap();
        let query = experience(0, 0.5, Mode::Sa).features;
        *index.gate.lock().unwrap() = true;
        std::thread::scope(|scope| {
            let writer = scope.spawn(|| memory.put(experience(1, 0.9, Mode::Fd)));
            std::thread::sleep(std::time::Duration::from_millis(100));
            assert!(!writer.is_finished(), "the put waits at the index's gate");
            let (tx, rx) = std::sync::mpsc::channel();
            let (memory, query) = (&memory, &query);
            scope.spawn(move || tx.send(memory.retrieve("", query, 1).map(|h| h[0].experience.id)));
            let found = rx.recv_timeout(std::time::Duration::from_secs(2));
            *index.gate.lock().unwrap() = false;
            index.opened.notify_all();
            assert_eq!(found.expect("the search did not wait for the put").unwrap(), 0);
            writer.join().unwrap().unwrap();
        });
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
        let (memory, opened) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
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
        assert_eq!((opened.seeded, memory.read(Store::len)), (0, 2));
        assert!(matches!(Memory::open(&path, Retrieval::Text, None, Backend::Flat, &seed), Err(MemoryError::NoModel)));
        // Emptied by deletes, it stays empty: what was deleted does not come back from the seed.
        let (memory, _) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        memory.delete(1).unwrap();
        memory.delete(5).unwrap();
        drop(memory);
        let (memory, opened) = Memory::open(&path, Retrieval::Features, None, Backend::Flat, &seed).unwrap();
        assert_eq!((opened.seeded, memory.read(Store::len)), (0, 0));
        // A file of experiences is a seed, not a log: refused, and left as it was.
        let plain = dir.join("experiences.jsonl");
        std::fs::write(&plain, &seed).unwrap();
        let refused = Memory::open(&plain, Retrieval::Features, None, Backend::Flat, &seed).unwrap_err();
        assert!(matches!(refused, MemoryError::NotALog { skipped: 3, .. }), "{refused}");
        assert_eq!(std::fs::read_to_string(&plain).unwrap(), seed);
    }
}
