//! Zenoh key expressions: `lap/<vehicle>/<topic>`.
//!
//! Keys are built and parsed here only, so that a typo in one service cannot
//! make it talk to nobody. A vehicle id is a single key chunk of
//! `[A-Za-z0-9_-]`: it can never contain the separator `/` or the wildcard
//! and verbatim characters `*`, `$`, `#`, `?`, so a key built from a
//! [`VehicleId`] always names exactly one vehicle.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::validate::{MAX_ID_LEN, is_identifier};

/// First chunk of every LAP key.
pub const ROOT: &str = "lap";

/// A malformed vehicle id or key expression.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KeyError {
    /// The vehicle id is empty.
    #[error("empty vehicle id")]
    EmptyId,
    /// The vehicle id is longer than [`MAX_ID_LEN`] bytes.
    #[error("vehicle id of {len} bytes exceeds {max}")]
    IdTooLong {
        /// Its length, in bytes.
        len: usize,
        /// The maximum, [`MAX_ID_LEN`].
        max: usize,
    },
    /// The vehicle id contains a character outside `[A-Za-z0-9_-]`.
    #[error("vehicle id has {ch:?} at byte {index}; allowed are [A-Za-z0-9_-]")]
    BadIdChar {
        /// The first offending character.
        ch: char,
        /// Its byte offset in the id.
        index: usize,
    },
    /// The key does not have the form `lap/<vehicle>/<topic>`.
    #[error("key {key:?} is not of the form {ROOT}/<vehicle>/<topic>")]
    BadKey {
        /// The rejected key (truncated to 128 bytes).
        key: String,
    },
    /// The topic chunk names no [`Topic`].
    #[error("unknown topic {topic:?}")]
    UnknownTopic {
        /// The rejected chunk (truncated to 128 bytes).
        topic: String,
    },
}

/// Copies at most 128 bytes of `s` (on a char boundary) into an error, so
/// that errors stay small whatever the input.
fn excerpt(s: &str) -> String {
    const MAX: usize = 128;
    let mut end = s.len().min(MAX);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_owned()
}

/// What is published under a key; one per message kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// [`crate::EgoState`].
    Ego,
    /// [`crate::ObstacleList`].
    Obstacles,
    /// [`crate::ControlCommand`].
    Control,
    /// [`crate::AckermannCommand`].
    Ackermann,
    /// [`crate::Trajectory`].
    Trajectory,
    /// [`crate::PlannerStatus`].
    Status,
    /// [`crate::SceneSnapshot`].
    Scene,
    /// [`crate::ModeDecision`].
    Decision,
}

impl Topic {
    /// Every topic.
    pub const ALL: [Self; 8] = [
        Self::Ego,
        Self::Obstacles,
        Self::Control,
        Self::Ackermann,
        Self::Trajectory,
        Self::Status,
        Self::Scene,
        Self::Decision,
    ];

    /// The key chunk, for example `"ego"`.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Ego => "ego",
            Self::Obstacles => "obstacles",
            Self::Control => "control",
            Self::Ackermann => "ackermann",
            Self::Trajectory => "trajectory",
            Self::Status => "status",
            Self::Scene => "scene",
            Self::Decision => "decision",
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Topic {
    type Err = KeyError;

    /// Parses a key chunk (exact, case-sensitive).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|t| t.as_str() == s).ok_or_else(|| KeyError::UnknownTopic { topic: excerpt(s) })
    }
}

/// A vehicle id: 1..=[`MAX_ID_LEN`] characters of `[A-Za-z0-9_-]`.
///
/// Serialised as a plain string; deserialising validates it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct VehicleId(String);

impl VehicleId {
    /// Validates `id`.
    ///
    /// # Errors
    /// [`KeyError::EmptyId`], [`KeyError::IdTooLong`] or
    /// [`KeyError::BadIdChar`].
    pub fn new(id: impl Into<String>) -> Result<Self, KeyError> {
        let id = id.into();
        check_id(&id)?;
        Ok(Self(id))
    }

    /// The id as a string slice.
    #[must_use]
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

fn check_id(id: &str) -> Result<(), KeyError> {
    if is_identifier(id) {
        return Ok(());
    }
    if id.is_empty() {
        return Err(KeyError::EmptyId);
    }
    if let Some((index, ch)) = id.char_indices().find(|&(_, c)| !(c.is_ascii_alphanumeric() || c == '_' || c == '-')) {
        return Err(KeyError::BadIdChar { ch, index });
    }
    Err(KeyError::IdTooLong { len: id.len(), max: MAX_ID_LEN })
}

impl TryFrom<String> for VehicleId {
    type Error = KeyError;

    fn try_from(id: String) -> Result<Self, Self::Error> {
        Self::new(id)
    }
}

impl From<VehicleId> for String {
    fn from(id: VehicleId) -> Self {
        id.0
    }
}

impl FromStr for VehicleId {
    type Err = KeyError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

impl AsRef<str> for VehicleId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for VehicleId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The key of `topic` for `vehicle`: `lap/<vehicle>/<topic>`.
#[must_use]
pub fn key(vehicle: &VehicleId, topic: Topic) -> String {
    format!("{ROOT}/{vehicle}/{topic}")
}

/// The key expression matching `topic` for every vehicle: `lap/*/<topic>`.
#[must_use]
pub fn all_vehicles(topic: Topic) -> String {
    format!("{ROOT}/*/{topic}")
}

/// Splits a concrete key `lap/<vehicle>/<topic>` into its parts.
///
/// # Errors
/// [`KeyError::BadKey`] if the key does not have three chunks under
/// [`ROOT`], otherwise the error of the vehicle id or of the topic.
pub fn parse(key: &str) -> Result<(VehicleId, Topic), KeyError> {
    let bad = || KeyError::BadKey { key: excerpt(key) };
    let mut chunks = key.split('/');
    let (Some(root), Some(vehicle), Some(topic), None) = (chunks.next(), chunks.next(), chunks.next(), chunks.next())
    else {
        return Err(bad());
    };
    if root != ROOT {
        return Err(bad());
    }
    Ok((VehicleId::new(vehicle)?, topic.parse()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> VehicleId {
        VehicleId::new(s).unwrap_or_else(|e| panic!("{s:?}: {e}"))
    }

    #[test]
    fn builds_keys() {
        assert_eq!(key(&id("ego-1"), Topic::Ego), "lap/ego-1/ego");
        assert_eq!(key(&id("car_2"), Topic::Decision), "lap/car_2/decision");
        assert_eq!(all_vehicles(Topic::Status), "lap/*/status");
    }

    #[test]
    fn topic_strings_round_trip() {
        for t in Topic::ALL {
            assert_eq!(t.as_str().parse::<Topic>(), Ok(t));
            assert_eq!(t.to_string(), t.as_str());
        }
        assert!("Ego".parse::<Topic>().is_err());
        assert!("".parse::<Topic>().is_err());
    }

    #[test]
    fn key_round_trip() {
        for v in ["a", "ego", "Car_01-x", &"z".repeat(MAX_ID_LEN)] {
            for t in Topic::ALL {
                let k = key(&id(v), t);
                assert_eq!(parse(&k), Ok((id(v), t)), "{k}");
            }
        }
    }

    #[test]
    fn bad_vehicle_ids() {
        assert_eq!(VehicleId::new(""), Err(KeyError::EmptyId));
        assert_eq!(
            VehicleId::new("a".repeat(MAX_ID_LEN + 1)),
            Err(KeyError::IdTooLong { len: MAX_ID_LEN + 1, max: MAX_ID_LEN })
        );
        for (s, ch, index) in [
            ("a/b", '/', 1),
            ("*", '*', 0),
            ("a$", '$', 1),
            ("#x", '#', 0),
            ("x?", '?', 1),
            ("a b", ' ', 1),
            ("a.b", '.', 1),
            ("ü", 'ü', 0),
            ("**", '*', 0),
        ] {
            assert_eq!(VehicleId::new(s), Err(KeyError::BadIdChar { ch, index }), "{s:?}");
        }
        // Too long and a bad character: the character is reported.
        assert!(matches!(
            VehicleId::new(format!("{}/", "a".repeat(MAX_ID_LEN))),
            Err(KeyError::BadIdChar { ch: '/', .. })
        ));
    }

    #[test]
    fn bad_keys() {
        for k in [
            "",
            "lap",
            "lap/",
            "lap/ego",
            "lap/ego/ego/extra",
            "lap/ego/ego/",
            "/lap/ego/ego",
            "LAP/ego/ego",
            "lop/ego/ego",
        ] {
            assert!(matches!(parse(k), Err(KeyError::BadKey { .. })), "{k:?}: {:?}", parse(k));
        }
        assert_eq!(parse("lap//ego"), Err(KeyError::EmptyId));
        assert!(matches!(parse("lap/*/ego"), Err(KeyError::BadIdChar { ch: '*', .. })));
        assert!(matches!(parse("lap/ego/speed"), Err(KeyError::UnknownTopic { .. })));
        assert!(matches!(parse("lap/ego/"), Err(KeyError::UnknownTopic { .. })));
    }

    #[test]
    fn error_excerpts_are_bounded() {
        let long = format!("lap/ego/{}", "é".repeat(1000));
        let Err(KeyError::UnknownTopic { topic }) = parse(&long) else {
            panic!("expected UnknownTopic");
        };
        assert!(topic.len() <= 128);
    }

    #[test]
    fn vehicle_id_serde_validates() {
        let v = id("ego_1");
        let json = serde_json::to_string(&v).unwrap_or_default();
        assert_eq!(json, "\"ego_1\"");
        assert_eq!(serde_json::from_str::<VehicleId>(&json).ok(), Some(v));
        assert!(serde_json::from_str::<VehicleId>("\"a/b\"").is_err());
        assert!(serde_json::from_str::<VehicleId>("\"\"").is_err());
        assert!(serde_json::from_str::<VehicleId>("3").is_err());
    }

    #[test]
    fn vehicle_id_accessors() {
        let v = id("car");
        assert_eq!(v.as_str(), "car");
        assert_eq!(v.as_ref(), "car");
        assert_eq!(v.to_string(), "car");
        assert_eq!("car".parse::<VehicleId>(), Ok(v.clone()));
        assert_eq!(String::from(v), "car");
    }
}
