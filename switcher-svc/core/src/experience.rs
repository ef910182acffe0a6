//! The experience database U (paper sec. III-C): what was decided in which situation, why, and how it
//! went, kept on disk so that nothing acknowledged is lost.
//!
//! The file is a log, one JSON record per line: a record puts an experience (new, or replacing one with
//! its id) or deletes one. An append is written and synced before it is acknowledged; an append that
//! fails (a full disk, an I/O error) is cut back to the last whole record before the error is returned,
//! so the next acknowledged one starts on a line of its own. Opening replays the log; a last line cut
//! short by a crash is dropped and the file truncated to the last whole record (counted as `torn`), and
//! any other line that does not parse or validate is skipped and counted, never silently. Compaction
//! writes the live set to a temporary file, syncs it, renames it over the log and syncs the directory,
//! so a crash leaves either the old log or the new one. The bytes go through [`LogFile`], so a test can
//! put the log on a disk that loses what was not synced when its power is cut. JSONL import and export
//! carry bare experiences, one per line.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};

use lap_proto::{Mode, SpeedCommand};
use serde::{Deserialize, Serialize};

use crate::outcome::Outcomes;
use crate::scene::FEATURES;

/// Longest text field accepted, bytes.
pub const MAX_TEXT: usize = 4096;

/// The version of [`Experience`]'s JSON; a record of another is refused with what to do about it.
/// 2: the oracle's outcome table (`outcomes`) and the `schema` field itself.
pub const SCHEMA: u32 = 2;

/// One driving experience.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, try_from = "Versioned", into = "Versioned")]
pub struct Experience {
    pub id: u64,
    /// The scene's description text (`scene::describe`).
    pub situation: String,
    /// The scene's feature vector (`scene::FEATURES` values).
    pub features: Vec<f32>,
    /// The recommended command c = {c1, c2}.
    pub mode: Mode,
    pub speed: SpeedCommand,
    pub rationale: String,
    /// What happened after the command, e.g. "passed 3 cars in 12.4 s, no contact".
    pub outcome: String,
    /// Where the experience comes from, e.g. "oracle overtake seed 7 t=12.3 s".
    pub provenance: String,
    /// What each command led to from this situation (the oracle's experiences), if known.
    pub outcomes: Option<Outcomes>,
}

/// [`Experience`] as its JSON carries it: with the schema it was written in.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Versioned {
    /// Absent before schema 2.
    #[serde(default = "schema_one")]
    schema: u32,
    id: u64,
    situation: String,
    features: Vec<f32>,
    mode: Mode,
    speed: SpeedCommand,
    rationale: String,
    outcome: String,
    provenance: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    outcomes: Option<Outcomes>,
}

fn schema_one() -> u32 {
    1
}

impl TryFrom<Versioned> for Experience {
    type Error = String;

    fn try_from(v: Versioned) -> Result<Self, String> {
        if v.schema != SCHEMA {
            return Err(format!(
                "experience {} is of schema {}, this build reads schema {SCHEMA} (with outcome tables): \
                 write the file again with `lap experiences` (the shipped seed set and test split are built in)",
                v.id, v.schema
            ));
        }
        let Versioned { id, situation, features, mode, speed, rationale, outcome, provenance, outcomes, .. } = v;
        Ok(Self { id, situation, features, mode, speed, rationale, outcome, provenance, outcomes })
    }
}

impl From<Experience> for Versioned {
    fn from(e: Experience) -> Self {
        let Experience { id, situation, features, mode, speed, rationale, outcome, provenance, outcomes } = e;
        Self { schema: SCHEMA, id, situation, features, mode, speed, rationale, outcome, provenance, outcomes }
    }
}

/// Why an experience or a log line was refused.
#[derive(Debug, thiserror::Error)]
pub enum ExperienceError {
    #[error("{field}: {why}")]
    Invalid { field: &'static str, why: String },
    #[error("line {line}: {why}")]
    Line { line: usize, why: String },
    #[error("{0}: {1}")]
    Io(PathBuf, std::io::Error),
}

impl ExperienceError {
    /// A stable short code for counters.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Invalid { .. } => "invalid_experience",
            Self::Line { .. } => "unreadable_line",
            Self::Io(..) => "io",
        }
    }
}

impl Experience {
    /// Checks the features' length and values and the texts' lengths.
    pub fn validate(&self) -> Result<(), ExperienceError> {
        let invalid = |field, why: String| Err(ExperienceError::Invalid { field, why });
        if self.features.len() != FEATURES {
            return invalid("features", format!("{} values, not {FEATURES}", self.features.len()));
        }
        if let Some(k) = self.features.iter().position(|f| !f.is_finite()) {
            return invalid("features", format!("value {k} is not finite"));
        }
        let texts = [
            ("situation", &self.situation),
            ("rationale", &self.rationale),
            ("outcome", &self.outcome),
            ("provenance", &self.provenance),
        ];
        if let Some((field, t)) = texts.iter().find(|(_, t)| t.len() > MAX_TEXT) {
            return invalid(field, format!("{} bytes, more than {MAX_TEXT}", t.len()));
        }
        match self.outcomes.as_ref().map(Outcomes::check) {
            Some(Err(why)) => invalid("outcomes", why),
            _ => Ok(()),
        }
    }
}

/// A line of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
enum Record {
    Put { experience: Experience },
    Delete { id: u64 },
}

/// What opening a log found besides the experiences.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Replay {
    pub records: usize,
    /// A last line cut short (a crash during an append), dropped and truncated away.
    pub torn: usize,
    /// Lines that did not parse or validate, skipped, with the first few errors.
    pub skipped: usize,
    pub errors: Vec<String>,
}

/// The bytes under a log.
pub trait LogFile: Send + std::fmt::Debug {
    /// Everything the log holds.
    fn read_all(&mut self) -> std::io::Result<Vec<u8>>;
    /// Appends `bytes` at the end; an error may leave part of them written.
    fn append(&mut self, bytes: &[u8]) -> std::io::Result<()>;
    /// Makes what was appended durable.
    fn sync(&mut self) -> std::io::Result<()>;
    /// Cuts the log to its first `len` bytes, durably.
    fn truncate(&mut self, len: u64) -> std::io::Result<()>;
    /// Replaces the whole log with `bytes`, atomically and durably.
    fn replace(&mut self, bytes: &[u8]) -> std::io::Result<()>;
}

/// A log in a file of the file system.
#[derive(Debug)]
pub struct DiskFile {
    path: PathBuf,
    file: File,
}

impl DiskFile {
    /// Opens (or creates) the file at `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let file = OpenOptions::new().read(true).create(true).append(true).open(path)?;
        Ok(Self { path: path.to_path_buf(), file })
    }
}

impl LogFile for DiskFile {
    fn read_all(&mut self) -> std::io::Result<Vec<u8>> {
        let mut bytes = Vec::new();
        File::open(&self.path)?.read_to_end(&mut bytes)?;
        Ok(bytes)
    }

    fn append(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.file.write_all(bytes)
    }

    fn sync(&mut self) -> std::io::Result<()> {
        self.file.sync_data()
    }

    fn truncate(&mut self, len: u64) -> std::io::Result<()> {
        self.file.set_len(len)?;
        self.file.sync_all()
    }

    fn replace(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        let tmp = self.path.with_extension("compacting");
        {
            let mut out = File::create(&tmp)?;
            out.write_all(bytes)?;
            out.sync_all()?;
        }
        std::fs::rename(&tmp, &self.path)?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            File::open(dir)?.sync_all()?;
        }
        self.file = OpenOptions::new().read(true).append(true).open(&self.path)?;
        Ok(())
    }
}

/// The experiences, in memory by id, and their log.
#[derive(Debug)]
pub struct Store {
    /// Where the log is, for errors.
    path: PathBuf,
    log: Box<dyn LogFile>,
    /// Bytes of the log up to its last whole record.
    len: u64,
    experiences: BTreeMap<u64, Experience>,
}

const KEPT_ERRORS: usize = 8;

fn io(path: &Path) -> impl Fn(std::io::Error) -> ExperienceError + '_ {
    move |e| ExperienceError::Io(path.to_path_buf(), e)
}

impl Store {
    /// Opens (or creates) the log at `path` and replays it.
    pub fn open(path: &Path) -> Result<(Self, Replay), ExperienceError> {
        let log = DiskFile::open(path).map_err(io(path))?;
        Self::open_on(Box::new(log), path)
    }

    /// Replays the log in `log` (whose errors name `path`).
    pub fn open_on(mut log: Box<dyn LogFile>, path: &Path) -> Result<(Self, Replay), ExperienceError> {
        let bytes = log.read_all().map_err(io(path))?;
        let mut experiences = BTreeMap::new();
        let mut replay = Replay::default();
        let mut good_end = 0u64;
        for (k, line) in bytes.split_inclusive(|&b| b == b'\n').enumerate() {
            // Only the last line can lack its newline: an append a crash cut short, never acknowledged.
            if !line.ends_with(b"\n") {
                replay.torn += 1;
                break;
            }
            good_end += line.len() as u64;
            let parsed = std::str::from_utf8(line)
                .map_err(|e| e.to_string())
                .and_then(|text| serde_json::from_str::<Record>(text.trim_end()).map_err(|e| e.to_string()))
                .and_then(|r| match &r {
                    Record::Put { experience } => experience.validate().map(|()| r.clone()).map_err(|e| e.to_string()),
                    Record::Delete { .. } => Ok(r),
                });
            match parsed {
                Ok(record) => {
                    replay.records += 1;
                    match record {
                        Record::Put { experience } => {
                            experiences.insert(experience.id, experience);
                        }
                        Record::Delete { id } => {
                            experiences.remove(&id);
                        }
                    }
                }
                Err(why) => {
                    replay.skipped += 1;
                    if replay.errors.len() < KEPT_ERRORS {
                        replay.errors.push(ExperienceError::Line { line: k + 1, why }.to_string());
                    }
                }
            }
        }
        if replay.torn > 0 {
            log.truncate(good_end).map_err(io(path))?;
        }
        Ok((Self { path: path.to_path_buf(), log, len: good_end, experiences }, replay))
    }

    pub fn len(&self) -> usize {
        self.experiences.len()
    }

    pub fn is_empty(&self) -> bool {
        self.experiences.is_empty()
    }

    pub fn get(&self, id: u64) -> Option<&Experience> {
        self.experiences.get(&id)
    }

    /// Every experience, by id.
    pub fn iter(&self) -> impl Iterator<Item = &Experience> {
        self.experiences.values()
    }

    /// The smallest id not in use.
    pub fn next_id(&self) -> u64 {
        self.experiences.keys().next_back().map_or(0, |last| last + 1)
    }

    /// Validates `experience`, logs it durably and keeps it (replacing one with its id).
    pub fn put(&mut self, experience: Experience) -> Result<(), ExperienceError> {
        experience.validate()?;
        self.append(&Record::Put { experience: experience.clone() })?;
        self.experiences.insert(experience.id, experience);
        Ok(())
    }

    /// Deletes experience `id` durably; whether it existed.
    pub fn delete(&mut self, id: u64) -> Result<bool, ExperienceError> {
        if !self.experiences.contains_key(&id) {
            return Ok(false);
        }
        self.append(&Record::Delete { id })?;
        self.experiences.remove(&id);
        Ok(true)
    }

    /// Logs `record` durably; on an error the log is cut back to its last whole record first.
    fn append(&mut self, record: &Record) -> Result<(), ExperienceError> {
        let mut line = serde_json::to_vec(record).map_err(|e| ExperienceError::Io(self.path.clone(), e.into()))?;
        line.push(b'\n');
        match self.log.append(&line).and_then(|()| self.log.sync()) {
            Ok(()) => {
                self.len += line.len() as u64;
                Ok(())
            }
            Err(e) => {
                // If even the cut fails, the torn line is dropped when the log is next opened.
                let _ = self.log.truncate(self.len);
                Err(ExperienceError::Io(self.path.clone(), e))
            }
        }
    }

    /// Rewrites the log as one put per live experience, atomically.
    pub fn compact(&mut self) -> Result<(), ExperienceError> {
        let mut bytes = Vec::new();
        for experience in self.experiences.values() {
            serde_json::to_writer(&mut bytes, &Record::Put { experience: experience.clone() })
                .map_err(|e| ExperienceError::Io(self.path.clone(), e.into()))?;
            bytes.push(b'\n');
        }
        self.log.replace(&bytes).map_err(io(&self.path))?;
        self.len = bytes.len() as u64;
        Ok(())
    }

    /// Writes every experience as JSONL.
    pub fn export(&self, mut out: impl Write) -> std::io::Result<()> {
        for experience in self.experiences.values() {
            serde_json::to_writer(&mut out, experience)?;
            out.write_all(b"\n")?;
        }
        out.flush()
    }

    /// Puts every valid experience of a JSONL stream; returns how many, and the lines refused (with why).
    pub fn import(&mut self, input: impl BufRead) -> Result<(usize, Vec<String>), ExperienceError> {
        let (mut imported, mut refused) = (0, Vec::new());
        for (k, line) in input.lines().enumerate() {
            let line = line.map_err(io(&self.path))?;
            if line.trim().is_empty() {
                continue;
            }
            let parsed = serde_json::from_str::<Experience>(&line).map_err(|e| e.to_string());
            match parsed.and_then(|e| e.validate().map(|()| e).map_err(|e| e.to_string())) {
                Ok(experience) => {
                    self.put(experience)?;
                    imported += 1;
                }
                Err(why) => refused.push(ExperienceError::Line { line: k + 1, why }.to_string()),
            }
        }
        Ok((imported, refused))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lap-experience-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    fn experience(id: u64) -> Experience {
        Experience {
            id,
            situation: format!("ego 150 km/h, car {id} 20 m ahead in our lane, closing 8 m/s"),
            features: vec![0.5; FEATURES],
            mode: Mode::Sa,
            speed: SpeedCommand::Dec,
            rationale: "a closing car in our lane: full shapes, slower".into(),
            outcome: "passed, no contact".into(),
            provenance: "test".into(),
            outcomes: None,
        }
    }

    #[test]
    fn puts_and_deletes_survive_reopening_and_compaction() {
        let path = dir("reopen").join("u.jsonl");
        let (mut store, replay) = Store::open(&path).expect("opens");
        assert_eq!((store.len(), replay), (0, Replay::default()));
        for id in 0..5 {
            store.put(experience(id)).expect("put");
        }
        store.put(Experience { outcome: "collided".into(), ..experience(2) }).expect("replaced");
        assert!(store.delete(3).expect("deleted") && !store.delete(3).expect("already gone"));
        drop(store);
        let (mut store, replay) = Store::open(&path).expect("reopens");
        assert_eq!((store.len(), replay.records, store.next_id()), (4, 7, 5));
        assert_eq!(store.get(2).map(|e| e.outcome.as_str()), Some("collided"));
        store.compact().expect("compacts");
        store.put(experience(9)).expect("appends after compaction");
        drop(store);
        let (store, replay) = Store::open(&path).expect("reopens");
        assert_eq!((store.len(), replay.records, replay.skipped), (5, 5, 0));
        assert!(!path.with_extension("compacting").exists());
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_a_bad_line_counted() {
        let path = dir("torn").join("u.jsonl");
        let (mut store, _) = Store::open(&path).expect("opens");
        store.put(experience(0)).expect("put");
        drop(store);
        let mut f = OpenOptions::new().append(true).open(&path).expect("open");
        f.write_all(b"{\"op\":\"put\",\"nonsense\":1}\n").expect("bad line");
        let bad_features =
            serde_json::to_string(&Record::Put { experience: Experience { features: vec![1.0], ..experience(1) } })
                .expect("json");
        f.write_all(format!("{bad_features}\n").as_bytes()).expect("invalid line");
        let whole = serde_json::to_string(&Record::Put { experience: experience(2) }).expect("json");
        f.write_all(&whole.as_bytes()[..whole.len() / 2]).expect("torn line");
        drop(f);
        let (mut store, replay) = Store::open(&path).expect("opens");
        assert_eq!((store.len(), replay.torn, replay.skipped, replay.errors.len()), (1, 1, 2, 2), "{replay:?}");
        assert!(replay.errors[1].contains("features"), "{replay:?}");
        store.put(experience(3)).expect("appends on a whole line");
        drop(store);
        let (store, replay) = Store::open(&path).expect("reopens");
        assert_eq!((store.len(), replay.torn, replay.skipped), (2, 0, 2));
    }

    #[test]
    fn jsonl_round_trips_and_bad_lines_are_refused_with_their_number() {
        let d = dir("jsonl");
        let (mut store, _) = Store::open(&d.join("a.jsonl")).expect("opens");
        for id in 0..3 {
            store.put(experience(id)).expect("put");
        }
        let mut exported = Vec::new();
        store.export(&mut exported).expect("exports");
        exported.extend_from_slice(b"not json\n\n");
        let (mut other, _) = Store::open(&d.join("b.jsonl")).expect("opens");
        let (imported, refused) = other.import(exported.as_slice()).expect("imports");
        assert_eq!((imported, refused.len()), (3, 1));
        assert!(refused[0].starts_with("line 4:"), "{refused:?}");
        assert_eq!(other.iter().collect::<Vec<_>>(), store.iter().collect::<Vec<_>>());
        let long = Experience { rationale: "x".repeat(MAX_TEXT + 1), ..experience(7) };
        assert_eq!(other.put(long).map_err(|e| e.code()), Err("invalid_experience"));
    }

    /// A disk that keeps what was synced through a power cut and loses the rest, and can run full.
    #[derive(Debug, Clone, Default)]
    struct PowerCutDisk(std::sync::Arc<std::sync::Mutex<DiskState>>);

    #[derive(Debug, Default)]
    struct DiskState {
        /// What reads see (the page cache).
        written: Vec<u8>,
        /// What survives a power cut.
        synced: Vec<u8>,
        /// Bytes left before the disk is full, if it can fill.
        free: Option<usize>,
    }

    impl PowerCutDisk {
        fn state(&self) -> std::sync::MutexGuard<'_, DiskState> {
            self.0.lock().expect("lock")
        }

        fn cut_power(&self) {
            let mut state = self.state();
            state.written = state.synced.clone();
        }
    }

    impl LogFile for PowerCutDisk {
        fn read_all(&mut self) -> std::io::Result<Vec<u8>> {
            Ok(self.state().written.clone())
        }

        fn append(&mut self, bytes: &[u8]) -> std::io::Result<()> {
            let mut state = self.state();
            let room = state.free.unwrap_or(usize::MAX).min(bytes.len());
            state.written.extend_from_slice(&bytes[..room]);
            if let Some(free) = &mut state.free {
                *free -= room;
            }
            if room < bytes.len() {
                return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
            }
            Ok(())
        }

        fn sync(&mut self) -> std::io::Result<()> {
            let mut state = self.state();
            state.synced = state.written.clone();
            Ok(())
        }

        fn truncate(&mut self, len: u64) -> std::io::Result<()> {
            let mut state = self.state();
            let freed = state.written.len().saturating_sub(len as usize);
            state.written.truncate(len as usize);
            if let Some(free) = &mut state.free {
                *free += freed;
            }
            state.synced = state.written.clone();
            Ok(())
        }

        fn replace(&mut self, bytes: &[u8]) -> std::io::Result<()> {
            let mut state = self.state();
            state.written = bytes.to_vec();
            state.synced = bytes.to_vec();
            Ok(())
        }
    }

    #[test]
    fn every_acknowledged_put_survives_a_power_cut() {
        let disk = PowerCutDisk::default();
        let path = Path::new("power-cut.jsonl");
        let (mut store, _) = Store::open_on(Box::new(disk.clone()), path).expect("opens");
        for id in 0..5 {
            store.put(experience(id)).expect("acknowledged");
        }
        assert!(store.delete(1).expect("acknowledged"));
        disk.cut_power();
        drop(store);
        let (store, replay) = Store::open_on(Box::new(disk.clone()), path).expect("reopens");
        assert_eq!(store.iter().map(|e| e.id).collect::<Vec<_>>(), [0, 2, 3, 4], "{replay:?}");
        assert_eq!((replay.torn, replay.skipped), (0, 0));
    }

    #[test]
    fn a_put_the_full_disk_refused_is_cut_away_and_the_next_one_kept() {
        let disk = PowerCutDisk::default();
        let path = Path::new("full.jsonl");
        let (mut store, _) = Store::open_on(Box::new(disk.clone()), path).expect("opens");
        store.put(experience(0)).expect("acknowledged");
        // Room for half the next record: it is written in part, and refused.
        disk.state().free = Some(100);
        let refused = store.put(experience(1)).expect_err("the disk is full");
        assert_eq!(refused.code(), "io", "{refused}");
        assert!(store.get(1).is_none());
        disk.state().free = None;
        store.put(experience(2)).expect("acknowledged once there is room");
        disk.cut_power();
        drop(store);
        let (store, replay) = Store::open_on(Box::new(disk.clone()), path).expect("reopens");
        assert_eq!(store.iter().map(|e| e.id).collect::<Vec<_>>(), [0, 2], "{replay:?}");
        assert_eq!((replay.records, replay.torn, replay.skipped), (2, 0, 0), "{replay:?}");
    }

    proptest::proptest! {
        /// A mutated line of an import body (the seed's own lines, mutated) parses and validates or is
        /// refused, never a panic; what passes survives a round trip through the store's format.
        #[test]
        fn imported_lines_never_panic(line in lap_proto::fuzz::mutated_text(
            &crate::seed::SEED.lines().take(4).collect::<Vec<_>>(),
        )) {
            if let Ok(experience) = serde_json::from_str::<Experience>(&line)
                && experience.validate().is_ok()
            {
                let line = serde_json::to_string(&experience).expect("a valid experience serialises");
                let again: Experience = serde_json::from_str(&line).expect("and reads back");
                proptest::prop_assert!(again.validate().is_ok());
            }
        }
    }
}
