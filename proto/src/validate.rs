//! Validation of every field, and every limit the protocol enforces.
//!
//! Why a separate pass and not serde attributes: JSON carries no NaN or
//! infinity, but an encoder bug, a peer in another language or a corrupted
//! buffer can still hand us values a planner must never act on (a 1e300 m
//! obstacle, a clockwise footprint, a trajectory that goes back in time).
//! [`crate::encode`] validates before anything reaches the wire and
//! [`crate::decode`] validates before anything reaches the caller, so code
//! behind the codec may rely on these invariants without re-checking them.
//!
//! Errors carry the path of the offending field (for example
//! `obstacles[3].footprint.vertices[2].x`) and a typed [`Reason`] whose
//! [`Reason::code`] is stable, so services can count rejections by reason.
//! Paths are built only on failure: validating a valid message allocates
//! nothing.
//!
//! All limits live here as `pub const`s so that peers in other languages can
//! mirror them from one place.

use std::f64::consts::PI;

use thiserror::Error;

// ---------------------------------------------------------------------------
// Limits
// ---------------------------------------------------------------------------

/// Largest accepted encoded message, in bytes (4 MiB). Checked by
/// [`crate::decode`] before any parsing and by [`crate::encode`] after
/// serialising. The largest valid message (256 obstacles with 16-vertex
/// polygons) is well below this.
pub const MAX_MESSAGE_BYTES: usize = 4 * 1024 * 1024;

/// Largest accepted stamp, in nanoseconds: 2200-01-01T00:00:00Z as Unix
/// time (about 7.26e18 ns). Sim time starting at 0 is allowed, so there is
/// no lower bound other than 0.
pub const MAX_STAMP_NS: u64 = 7_258_118_400_000_000_000;

/// Largest accepted world-frame position component |x|, |y|, in metres
/// (10 000 km: any map fits, unit mix-ups such as micrometres do not).
pub const MAX_COORD: f64 = 1e7;

/// Largest accepted |yaw|, in radians (4π). Yaw need not be wrapped to
/// (-π, π] but must be bounded so that wrapping it stays exact.
pub const MAX_YAW: f64 = 4.0 * PI;

/// Largest accepted |speed| and |velocity component|, in m/s (540 km/h).
pub const MAX_SPEED: f64 = 150.0;

/// Largest accepted |acceleration|, in m/s² (about 10 g; crashes in
/// simulation included).
pub const MAX_ACCEL: f64 = 100.0;

/// Largest accepted |jerk|, in m/s³.
pub const MAX_JERK: f64 = 1000.0;

/// Largest accepted |yaw rate|, in rad/s.
pub const MAX_YAW_RATE: f64 = 10.0;

/// Largest accepted |front-wheel steering angle|, in radians (about 69°).
pub const MAX_STEERING_ANGLE: f64 = 1.2;

/// Largest accepted |steering angle velocity|, in rad/s.
pub const MAX_STEERING_RATE: f64 = 10.0;

/// Largest accepted box footprint length or width, in metres. The lower
/// bound is exclusive: 0 is rejected.
pub const MAX_FOOTPRINT_DIM: f64 = 50.0;

/// Largest accepted |x|, |y| of a polygon footprint vertex in the vehicle
/// frame, in metres.
pub const MAX_POLYGON_COORD: f64 = 50.0;

/// Fewest vertices of a polygon footprint.
pub const MIN_POLYGON_VERTICES: usize = 3;

/// Most vertices of a polygon footprint.
pub const MAX_POLYGON_VERTICES: usize = 16;

/// Tolerance on the cross product of consecutive polygon edges, in m²:
/// crosses down to `-CONVEXITY_EPS` count as collinear, not as a right turn.
pub const CONVEXITY_EPS: f64 = 1e-9;

/// Most obstacles in one list or scene.
pub const MAX_OBSTACLES: usize = 256;

/// Most points in one trajectory.
pub const MAX_TRAJECTORY_POINTS: usize = 512;

/// Largest trajectory point time offset from the trajectory stamp, in
/// seconds.
pub const MAX_HORIZON_S: f64 = 30.0;

/// Longest free text (decision reasoning), in bytes of UTF-8.
pub const MAX_TEXT_LEN: usize = 8192;

/// Longest identifier (vehicle id, status counter key), in bytes. An
/// identifier is 1..=`MAX_ID_LEN` characters of `[A-Za-z0-9_-]`.
pub const MAX_ID_LEN: usize = 64;

/// Most entries in [`crate::PlannerStatus::rejected`].
pub const MAX_STATUS_ENTRIES: usize = 64;

/// Largest accepted decision latency, in milliseconds (10 minutes).
pub const MAX_LATENCY_MS: f64 = 600_000.0;

/// Largest accepted solve time, in microseconds (as [`MAX_LATENCY_MS`]).
pub const MAX_SOLVE_US: f64 = MAX_LATENCY_MS * 1000.0;

/// Largest accepted track length, in metres. The lower bound is exclusive:
/// a track of length 0 is rejected. Also bounds the preview distance.
pub const MAX_TRACK_LENGTH: f64 = 1e6;

/// Largest accepted track half-width on either side, in metres.
pub const MAX_TRACK_WIDTH: f64 = 100.0;

/// Largest accepted |lateral offset| from the track centre line, in metres.
/// Far beyond any road: it allows an ego that left the track, not garbage.
pub const MAX_LATERAL_OFFSET: f64 = 1000.0;

/// Largest accepted |curvature|, in 1/m (a 0.1 m radius).
pub const MAX_CURVATURE: f64 = 10.0;

// ---------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------

/// Why a field was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Reason {
    /// The value is NaN or infinite.
    #[error("not a finite number")]
    NotFinite,
    /// The value lies outside `[min, max]`. For the few fields with an
    /// exclusive lower bound (box dimensions, track length) `min` is that
    /// bound and is itself rejected.
    #[error("{value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The offending value.
        value: f64,
        /// The lower bound.
        min: f64,
        /// The upper bound.
        max: f64,
    },
    /// A list or string is longer than allowed.
    #[error("length {len} exceeds the maximum {max}")]
    TooLong {
        /// The actual length (elements, or bytes for strings).
        len: usize,
        /// The maximum.
        max: usize,
    },
    /// A list or string is shorter than allowed.
    #[error("length {len} is below the minimum {min}")]
    TooShort {
        /// The actual length.
        len: usize,
        /// The minimum.
        min: usize,
    },
    /// A polygon is not convex, counter-clockwise and simple with positive
    /// area.
    #[error("not a convex counter-clockwise polygon with positive area")]
    NotConvex,
    /// A sequence that must strictly increase does not.
    #[error("not strictly increasing")]
    NotIncreasing,
    /// A value that must be unique within its list repeats an earlier one.
    #[error("duplicates an earlier entry")]
    Duplicate,
    /// A string is not 1..=64 characters of `[A-Za-z0-9_-]`.
    #[error("not an identifier (1..={MAX_ID_LEN} characters of [A-Za-z0-9_-])")]
    BadIdentifier,
    /// A stamp exceeds [`MAX_STAMP_NS`].
    #[error("stamp {stamp_ns} ns is after MAX_STAMP_NS ({MAX_STAMP_NS})")]
    StampOutOfRange {
        /// The offending stamp, in nanoseconds.
        stamp_ns: u64,
    },
}

impl Reason {
    /// A stable short code for counters and logs, for example
    /// `"not_finite"`. Codes never change meaning between versions and are
    /// valid identifiers, so they can key [`crate::PlannerStatus::rejected`].
    #[must_use]
    pub fn code(&self) -> &'static str {
        match self {
            Self::NotFinite => "not_finite",
            Self::OutOfRange { .. } => "out_of_range",
            Self::TooLong { .. } => "too_long",
            Self::TooShort { .. } => "too_short",
            Self::NotConvex => "not_convex",
            Self::NotIncreasing => "not_increasing",
            Self::Duplicate => "duplicate",
            Self::BadIdentifier => "bad_identifier",
            Self::StampOutOfRange { .. } => "stamp_out_of_range",
        }
    }
}

/// A rejected field: where, and why.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("invalid {field}: {reason}")]
pub struct ValidationError {
    /// Path of the field from the message root, for example
    /// `obstacles[3].footprint.vertices[2].x`.
    pub field: String,
    /// Why it was rejected.
    pub reason: Reason,
}

impl ValidationError {
    /// An error on `field` (a path relative to the value being validated).
    #[must_use]
    pub fn new(field: impl Into<String>, reason: Reason) -> Self {
        Self { field: field.into(), reason }
    }

    /// Prefixes the path with the field `parent` that contains it:
    /// `x` within `pose` becomes `pose.x`.
    #[must_use]
    pub fn within(mut self, parent: &str) -> Self {
        self.field = join(parent, &self.field);
        self
    }

    /// Prefixes the path with element `index` of the list `parent`:
    /// `id` within element 3 of `obstacles` becomes `obstacles[3].id`.
    #[must_use]
    pub fn within_index(mut self, parent: &str, index: usize) -> Self {
        self.field = join(&format!("{parent}[{index}]"), &self.field);
        self
    }
}

fn join(parent: &str, child: &str) -> String {
    if child.is_empty() {
        parent.to_owned()
    } else if child.starts_with('[') {
        format!("{parent}{child}")
    } else {
        format!("{parent}.{child}")
    }
}

/// A value whose every field can be checked against the protocol's rules.
///
/// Implemented for every message and every nested type. [`crate::encode`]
/// and [`crate::decode`] call it; call it yourself only for values that did
/// not come through the codec.
pub trait Validate {
    /// `Ok(())` if every field is within the rules, otherwise the first
    /// offending field.
    ///
    /// # Errors
    /// A [`ValidationError`] naming the field and the [`Reason`].
    fn validate(&self) -> Result<(), ValidationError>;
}

// ---------------------------------------------------------------------------
// Checks used by the `Validate` impls
// ---------------------------------------------------------------------------

/// `value` is finite.
pub(crate) fn finite(field: &str, value: f64) -> Result<(), ValidationError> {
    if value.is_finite() { Ok(()) } else { Err(ValidationError::new(field, Reason::NotFinite)) }
}

/// `value` is finite and within `[min, max]`.
pub(crate) fn in_range(field: &str, value: f64, min: f64, max: f64) -> Result<(), ValidationError> {
    finite(field, value)?;
    if (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(ValidationError::new(field, Reason::OutOfRange { value, min, max }))
    }
}

/// `value` is finite and within `[-max, max]`.
pub(crate) fn symmetric(field: &str, value: f64, max: f64) -> Result<(), ValidationError> {
    in_range(field, value, -max, max)
}

/// `value` is finite and within `(0, max]`.
pub(crate) fn positive(field: &str, value: f64, max: f64) -> Result<(), ValidationError> {
    finite(field, value)?;
    if value > 0.0 && value <= max {
        Ok(())
    } else {
        Err(ValidationError::new(field, Reason::OutOfRange { value, min: 0.0, max }))
    }
}

/// `stamp_ns` is at most [`MAX_STAMP_NS`].
pub(crate) fn stamp(field: &str, stamp_ns: u64) -> Result<(), ValidationError> {
    if stamp_ns <= MAX_STAMP_NS {
        Ok(())
    } else {
        Err(ValidationError::new(field, Reason::StampOutOfRange { stamp_ns }))
    }
}

/// `len` is within `min..=max`.
pub(crate) fn length(field: &str, len: usize, min: usize, max: usize) -> Result<(), ValidationError> {
    if len < min {
        Err(ValidationError::new(field, Reason::TooShort { len, min }))
    } else if len > max {
        Err(ValidationError::new(field, Reason::TooLong { len, max }))
    } else {
        Ok(())
    }
}

/// Whether `s` is 1..=[`MAX_ID_LEN`] characters of `[A-Za-z0-9_-]`: safe as
/// a single key-expression chunk (no `/`, `*`, `$`, `#`, `?`) and as a
/// metric label.
#[must_use]
pub fn is_identifier(s: &str) -> bool {
    !s.is_empty() && s.len() <= MAX_ID_LEN && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// `s` is an identifier (see [`is_identifier`]).
pub(crate) fn identifier(field: &str, s: &str) -> Result<(), ValidationError> {
    if is_identifier(s) { Ok(()) } else { Err(ValidationError::new(field, Reason::BadIdentifier)) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_stamp_is_year_2200() {
        // 1970..2200: 230 years, 56 leap days (2100 is not a leap year).
        let days: u64 = 230 * 365 + 56;
        assert_eq!(MAX_STAMP_NS, days * 86_400 * 1_000_000_000);
    }

    #[test]
    fn paths_compose() {
        let e = ValidationError::new("x", Reason::NotFinite)
            .within_index("vertices", 2)
            .within("footprint")
            .within_index("obstacles", 3);
        assert_eq!(e.field, "obstacles[3].footprint.vertices[2].x");
        assert_eq!(e.to_string(), "invalid obstacles[3].footprint.vertices[2].x: not a finite number");
        let e = ValidationError::new("", Reason::Duplicate).within_index("obstacles", 1);
        assert_eq!(e.field, "obstacles[1]");
    }

    #[test]
    fn reason_codes_are_identifiers_and_distinct() {
        let all = crate::testutil::reasons();
        let mut codes: Vec<_> = all.iter().map(Reason::code).collect();
        assert!(codes.iter().all(|c| is_identifier(c)));
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), all.len());
    }

    #[test]
    fn range_checks() {
        assert!(in_range("v", 1.0, 0.0, 1.0).is_ok());
        assert!(in_range("v", 0.0, 0.0, 1.0).is_ok());
        assert_eq!(in_range("v", f64::NAN, 0.0, 1.0).map_err(|e| e.reason), Err(Reason::NotFinite));
        assert_eq!(in_range("v", f64::INFINITY, 0.0, f64::INFINITY).map_err(|e| e.reason), Err(Reason::NotFinite));
        assert_eq!(
            in_range("v", 1.5, 0.0, 1.0).map_err(|e| e.reason),
            Err(Reason::OutOfRange { value: 1.5, min: 0.0, max: 1.0 })
        );
        assert!(positive("v", 0.0, 1.0).is_err());
        assert!(positive("v", -0.0, 1.0).is_err());
        assert!(positive("v", 1e-12, 1.0).is_ok());
        assert!(stamp("s", 0).is_ok());
        assert!(stamp("s", MAX_STAMP_NS).is_ok());
        assert!(stamp("s", MAX_STAMP_NS + 1).is_err());
        assert!(stamp("s", u64::MAX).is_err());
    }

    #[test]
    fn identifiers() {
        assert!(is_identifier("ego"));
        assert!(is_identifier("Car_01-b"));
        assert!(is_identifier(&"a".repeat(MAX_ID_LEN)));
        for bad in ["", "a/b", "a*", "**", "$a", "a#", "a?", "a b", "é", "a.b", "a\0"] {
            assert!(!is_identifier(bad), "{bad:?}");
        }
        assert!(!is_identifier(&"a".repeat(MAX_ID_LEN + 1)));
    }
}
