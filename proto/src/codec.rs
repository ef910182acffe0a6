//! The one way onto and off the wire: a versioned JSON envelope.
//!
//! Every payload travels as `{"schema":1,"kind":"<kind>","msg":{...}}`.
//! The schema number lets a peer on another version fail with a clear
//! [`DecodeError::UnsupportedSchema`] instead of a confusing field error, and
//! the kind catches a message published on the wrong key. JSON because the
//! peers (Python bridges, logs, humans with `z_sub`) all read it; at our
//! rates (100 Hz, a few kB per message) its cost does not matter.
//!
//! Both directions validate ([`Validate`]): an invalid message is never put
//! on the wire, and never handed to the caller.

use std::borrow::Cow;

use serde::de::{DeserializeOwned, IgnoredAny};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::keys::Topic;
use crate::msg::{
    AckermannCommand, ControlCommand, EgoState, ModeDecision, ObstacleList, PlannerStatus, SceneSnapshot, Trajectory,
};
use crate::validate::{MAX_MESSAGE_BYTES, Reason, Validate, ValidationError};

/// Version of the wire schema this crate speaks. Bumped on any change that
/// an older decoder would misread (renamed field, changed unit or meaning).
pub const SCHEMA_VERSION: u32 = 1;

/// A type that can be sent on its own: it has a wire kind and a topic.
pub trait Message: Serialize + DeserializeOwned + Validate {
    /// The envelope's `kind`, for example `"ego_state"`.
    const KIND: &'static str;
    /// The topic it is published on (see [`crate::keys::key`]).
    const TOPIC: Topic;
}

impl Message for EgoState {
    const KIND: &'static str = "ego_state";
    const TOPIC: Topic = Topic::Ego;
}

impl Message for ObstacleList {
    const KIND: &'static str = "obstacles";
    const TOPIC: Topic = Topic::Obstacles;
}

impl Message for SceneSnapshot {
    const KIND: &'static str = "scene";
    const TOPIC: Topic = Topic::Scene;
}

impl Message for ModeDecision {
    const KIND: &'static str = "decision";
    const TOPIC: Topic = Topic::Decision;
}

impl Message for ControlCommand {
    const KIND: &'static str = "control";
    const TOPIC: Topic = Topic::Control;
}

impl Message for AckermannCommand {
    const KIND: &'static str = "ackermann";
    const TOPIC: Topic = Topic::Ackermann;
}

impl Message for Trajectory {
    const KIND: &'static str = "trajectory";
    const TOPIC: Topic = Topic::Trajectory;
}

impl Message for PlannerStatus {
    const KIND: &'static str = "status";
    const TOPIC: Topic = Topic::Status;
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EncodeError {
    /// The message failed validation; nothing was encoded.
    #[error(transparent)]
    Invalid(ValidationError),
    /// The encoding exceeds [`MAX_MESSAGE_BYTES`] (cannot happen for a valid
    /// message of this schema; checked so that a receiver never rejects
    /// what we sent).
    #[error("encoded message of {len} bytes exceeds {max}")]
    TooLarge {
        /// Encoded length, in bytes.
        len: usize,
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// The serialiser failed (cannot happen for this crate's types).
    #[error("serialisation failed: {0}")]
    Serialize(String),
}

impl EncodeError {
    /// A stable short code for counters: `"invalid_<reason>"` (see
    /// [`Reason::code`]), `"too_large"` or `"serialize"`.
    #[must_use]
    pub fn code(&self) -> &'static str {
        match self {
            Self::Invalid(e) => invalid_code(&e.reason),
            Self::TooLarge { .. } => "too_large",
            Self::Serialize(_) => "serialize",
        }
    }
}

/// Why bytes could not be decoded into a message.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DecodeError {
    /// The input exceeds [`MAX_MESSAGE_BYTES`]; it was not parsed.
    #[error("message of {len} bytes exceeds {max}")]
    TooLarge {
        /// Input length, in bytes.
        len: usize,
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// The envelope's schema is not [`SCHEMA_VERSION`].
    #[error("schema {found} is not supported (this build speaks {supported})")]
    UnsupportedSchema {
        /// The schema in the envelope.
        found: u32,
        /// [`SCHEMA_VERSION`].
        supported: u32,
    },
    /// The envelope's kind is not the one asked for.
    #[error("message kind {found:?} where {expected:?} was expected")]
    WrongKind {
        /// The kind in the envelope (truncated to 64 bytes).
        found: String,
        /// [`Message::KIND`] of the requested type.
        expected: &'static str,
    },
    /// Not JSON, or not the shape of the envelope or of the message
    /// (missing, unknown or duplicate field, wrong type, `null` or an
    /// out-of-range literal such as `1e999` for a number, trailing bytes).
    #[error("malformed message at line {line}, column {column}: {message}")]
    Malformed {
        /// 1-based line of the error (0 if unknown).
        line: usize,
        /// 1-based column of the error (0 if unknown).
        column: usize,
        /// What the parser expected.
        message: String,
    },
    /// Well-formed, but a field breaks a rule.
    #[error(transparent)]
    Invalid(ValidationError),
}

impl DecodeError {
    /// A stable short code for counters, usable as a key of
    /// [`crate::PlannerStatus::rejected`]: `"too_large"`,
    /// `"unsupported_schema"`, `"wrong_kind"`, `"malformed"`, or for
    /// [`DecodeError::Invalid`] `"invalid_"` followed by the
    /// [`Reason::code`], for example `"invalid_not_finite"`.
    #[must_use]
    pub fn code(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } => "too_large",
            Self::UnsupportedSchema { .. } => "unsupported_schema",
            Self::WrongKind { .. } => "wrong_kind",
            Self::Malformed { .. } => "malformed",
            Self::Invalid(e) => invalid_code(&e.reason),
        }
    }
}

impl From<serde_json::Error> for DecodeError {
    fn from(e: serde_json::Error) -> Self {
        let (line, column) = (e.line(), e.column());
        let mut message = e.to_string();
        // serde_json appends the position; it is in its own fields here.
        let suffix = format!(" at line {line} column {column}");
        if message.ends_with(&suffix) {
            message.truncate(message.len() - suffix.len());
        }
        Self::Malformed { line, column, message }
    }
}

fn invalid_code(reason: &Reason) -> &'static str {
    match reason {
        Reason::NotFinite => "invalid_not_finite",
        Reason::OutOfRange { .. } => "invalid_out_of_range",
        Reason::TooLong { .. } => "invalid_too_long",
        Reason::TooShort { .. } => "invalid_too_short",
        Reason::NotConvex => "invalid_not_convex",
        Reason::NotIncreasing => "invalid_not_increasing",
        Reason::Duplicate => "invalid_duplicate",
        Reason::BadIdentifier => "invalid_bad_identifier",
        Reason::StampOutOfRange { .. } => "invalid_stamp_out_of_range",
    }
}

/// The envelope as written.
#[derive(Serialize)]
struct EnvelopeOut<'a, M: Serialize> {
    schema: u32,
    kind: &'static str,
    msg: &'a M,
}

/// The envelope's header as first read: lenient (other fields, including
/// `msg`, are skipped unparsed) so that a newer schema is reported as such
/// even if its envelope changed.
#[derive(Deserialize)]
struct Header<'a> {
    schema: u32,
    #[serde(borrow)]
    kind: Cow<'a, str>,
}

/// The envelope as finally read: strict.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, bound = "M: DeserializeOwned")]
struct EnvelopeIn<M> {
    #[serde(rename = "schema")]
    _schema: IgnoredAny,
    #[serde(rename = "kind")]
    _kind: IgnoredAny,
    msg: M,
}

/// Validates `msg` and encodes it into a new buffer.
///
/// # Errors
/// [`EncodeError::Invalid`] if `msg` fails validation.
pub fn encode<M: Message>(msg: &M) -> Result<Vec<u8>, EncodeError> {
    let mut buf = Vec::new();
    encode_into(msg, &mut buf)?;
    Ok(buf)
}

/// Validates `msg` and encodes it into `buf`, replacing its contents but
/// keeping its allocation (for periodic loops). On error `buf` is left
/// empty.
///
/// # Errors
/// [`EncodeError::Invalid`] if `msg` fails validation.
pub fn encode_into<M: Message>(msg: &M, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
    buf.clear();
    msg.validate().map_err(EncodeError::Invalid)?;
    let envelope = EnvelopeOut { schema: SCHEMA_VERSION, kind: M::KIND, msg };
    if let Err(e) = serde_json::to_writer(&mut *buf, &envelope) {
        buf.clear();
        return Err(EncodeError::Serialize(e.to_string()));
    }
    if buf.len() > MAX_MESSAGE_BYTES {
        let len = buf.len();
        buf.clear();
        return Err(EncodeError::TooLarge { len, max: MAX_MESSAGE_BYTES });
    }
    Ok(())
}

/// Decodes and validates a message of type `M`.
///
/// Checks in order, each before any work on the next: the size, the
/// envelope's schema and kind, the full parse, the validation.
///
/// # Errors
/// The first failed check, as a [`DecodeError`]. Never panics, whatever
/// the input.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge { len: bytes.len(), max: MAX_MESSAGE_BYTES });
    }
    let header: Header<'_> = serde_json::from_slice(bytes)?;
    if header.schema != SCHEMA_VERSION {
        return Err(DecodeError::UnsupportedSchema { found: header.schema, supported: SCHEMA_VERSION });
    }
    if header.kind != M::KIND {
        return Err(DecodeError::WrongKind { found: excerpt(&header.kind), expected: M::KIND });
    }
    let envelope: EnvelopeIn<M> = serde_json::from_slice(bytes)?;
    envelope.msg.validate().map_err(DecodeError::Invalid)?;
    Ok(envelope.msg)
}

/// At most 64 bytes of `s`, cut on a char boundary.
fn excerpt(s: &str) -> String {
    const MAX: usize = 64;
    let mut end = s.len().min(MAX);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_owned()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::fmt::Debug;

    use proptest::prelude::*;

    use super::*;
    use crate::msg::{Footprint, Vec2};
    use crate::testutil as tu;
    use crate::validate::{MAX_OBSTACLES, MAX_POLYGON_VERTICES, MAX_TEXT_LEN, is_identifier};

    fn round_trip<M: Message + PartialEq + Debug>(m: &M) {
        let bytes = encode(m).unwrap();
        assert_eq!(&decode::<M>(&bytes).unwrap(), m);
    }

    fn text(bytes: &[u8]) -> String {
        String::from_utf8(bytes.to_vec()).unwrap()
    }

    /// Decodes `json` as `M` and returns the error.
    #[track_caller]
    fn decode_err<M: Message + Debug>(json: &str) -> DecodeError {
        match decode::<M>(json.as_bytes()) {
            Ok(m) => panic!("accepted {json}: {m:?}"),
            Err(e) => e,
        }
    }

    #[track_caller]
    fn assert_malformed<M: Message + Debug>(json: &str) {
        let e = decode_err::<M>(json);
        assert!(matches!(e, DecodeError::Malformed { .. }), "{json}: {e:?}");
    }

    /// Tries every kind: none may panic.
    fn decode_all(bytes: &[u8]) {
        let _ = decode::<EgoState>(bytes);
        let _ = decode::<ObstacleList>(bytes);
        let _ = decode::<SceneSnapshot>(bytes);
        let _ = decode::<ModeDecision>(bytes);
        let _ = decode::<ControlCommand>(bytes);
        let _ = decode::<AckermannCommand>(bytes);
        let _ = decode::<Trajectory>(bytes);
        let _ = decode::<PlannerStatus>(bytes);
    }

    const CONTROL: &str =
        r#"{"schema":1,"kind":"control","msg":{"stamp_ns":0,"throttle":0.3,"steer":-0.2,"brake":0.0}}"#;

    #[test]
    fn samples_round_trip() {
        round_trip(&tu::ego());
        round_trip(&tu::obstacles());
        round_trip(&tu::scene());
        round_trip(&tu::decision());
        round_trip(&tu::control());
        round_trip(&tu::ackermann());
        round_trip(&tu::trajectory());
        round_trip(&tu::status());
    }

    #[test]
    fn wire_form() {
        assert_eq!(text(&encode(&tu::control()).unwrap()), CONTROL);
        let json = text(&encode(&tu::obstacles()).unwrap());
        assert!(json.starts_with(r#"{"schema":1,"kind":"obstacles","msg":{"stamp_ns":"#));
        assert!(json.contains(r#""footprint":{"kind":"box","length":4.6,"width":1.9}"#));
        assert!(json.contains(r#""footprint":{"kind":"polygon","vertices":[{"x":1.0,"y":-1.0},"#));
        let json = text(&encode(&tu::scene()).unwrap());
        assert!(json.contains(r#""trigger":"new_obstacle""#));
        assert!(json.contains(r#""segment":"left_curve""#));
        assert!(json.contains(r#""current_mode":"fd","current_speed":"keep""#));
        let json = text(&encode(&tu::decision()).unwrap());
        assert!(json.contains(r#""mode":"sa","speed":"dec","source":"llm""#));
    }

    #[test]
    fn kinds_and_topics() {
        fn pair<M: Message>() -> (&'static str, &'static str) {
            (M::KIND, M::TOPIC.as_str())
        }
        assert_eq!(
            [
                pair::<EgoState>(),
                pair::<ObstacleList>(),
                pair::<SceneSnapshot>(),
                pair::<ModeDecision>(),
                pair::<ControlCommand>(),
                pair::<AckermannCommand>(),
                pair::<Trajectory>(),
                pair::<PlannerStatus>(),
            ],
            [
                ("ego_state", "ego"),
                ("obstacles", "obstacles"),
                ("scene", "scene"),
                ("decision", "decision"),
                ("control", "control"),
                ("ackermann", "ackermann"),
                ("trajectory", "trajectory"),
                ("status", "status"),
            ]
        );
    }

    #[test]
    fn accepts_integers_and_whitespace() {
        let json = "\n { \"kind\" : \"control\", \"msg\": {\"brake\":0, \"steer\":1, \
                    \"throttle\":0,\"stamp_ns\":5}, \"schema\":1 }\n\t";
        let c = decode::<ControlCommand>(json.as_bytes()).unwrap();
        assert_eq!(c, ControlCommand { stamp_ns: 5, throttle: 0.0, steer: 1.0, brake: 0.0 });
    }

    #[test]
    fn schema_mismatch() {
        let json = CONTROL.replace(r#""schema":1"#, r#""schema":2"#);
        assert_eq!(
            decode_err::<ControlCommand>(&json),
            DecodeError::UnsupportedSchema { found: 2, supported: SCHEMA_VERSION }
        );
        // Reported before the kind, and whatever a newer envelope or body
        // looks like.
        let json = r#"{"schema":7,"kind":"whatever","msg":{"new":[1,2]},"extra":true}"#;
        assert_eq!(
            decode_err::<ControlCommand>(json),
            DecodeError::UnsupportedSchema { found: 7, supported: SCHEMA_VERSION }
        );
        assert_eq!(
            decode_err::<ControlCommand>(&CONTROL.replace(r#""schema":1"#, r#""schema":0"#)).code(),
            "unsupported_schema"
        );
        assert_malformed::<ControlCommand>(&CONTROL.replace(r#""schema":1"#, r#""schema":"1""#));
        assert_malformed::<ControlCommand>(&CONTROL.replace(r#""schema":1"#, r#""schema":-1"#));
        assert_malformed::<ControlCommand>(&CONTROL.replace(r#""schema":1,"#, ""));
    }

    #[test]
    fn wrong_kind() {
        assert_eq!(
            decode_err::<AckermannCommand>(CONTROL),
            DecodeError::WrongKind { found: "control".into(), expected: "ackermann" }
        );
        let bytes = encode(&tu::ego()).unwrap();
        assert!(matches!(
            decode::<EgoState>(&bytes),
            Ok(ref e) if *e == tu::ego()
        ));
        assert_eq!(decode::<Trajectory>(&bytes).unwrap_err().code(), "wrong_kind");
        // A long kind is cut in the error.
        let json = CONTROL.replace("\"control\"", &format!("\"{}\"", "k".repeat(10_000)));
        let DecodeError::WrongKind { found, .. } = decode_err::<ControlCommand>(&json) else {
            panic!("expected WrongKind");
        };
        assert_eq!(found.len(), 64);
        // An escaped kind is compared after unescaping.
        let json = CONTROL.replace("\"control\"", r#""contro\u006c""#);
        assert!(decode::<ControlCommand>(json.as_bytes()).is_ok());
        assert_malformed::<ControlCommand>(&CONTROL.replace("\"control\"", "3"));
    }

    #[test]
    fn trailing_bytes() {
        for tail in ["x", "}", "{}", "0", CONTROL, "\0"] {
            assert_malformed::<ControlCommand>(&format!("{CONTROL}{tail}"));
        }
        assert!(decode::<ControlCommand>(format!("{CONTROL} \n").as_bytes()).is_ok());
    }

    #[test]
    fn size_limit() {
        let big = vec![b' '; MAX_MESSAGE_BYTES + 1];
        assert_eq!(
            decode::<ControlCommand>(&big),
            Err(DecodeError::TooLarge { len: MAX_MESSAGE_BYTES + 1, max: MAX_MESSAGE_BYTES })
        );
        // Exactly at the limit is parsed.
        let mut padded = CONTROL.as_bytes().to_vec();
        padded.resize(MAX_MESSAGE_BYTES, b' ');
        assert_eq!(decode::<ControlCommand>(&padded), Ok(tu::control()));
        padded.push(b' ');
        assert_eq!(decode::<ControlCommand>(&padded).unwrap_err().code(), "too_large");
    }

    #[test]
    fn largest_valid_messages_fit() {
        // Long decimal expansions everywhere, to approach the worst case.
        let ngon = |n: usize| {
            (0..n)
                .map(|k| {
                    let a = std::f64::consts::TAU * k as f64 / n as f64;
                    let r = crate::MAX_POLYGON_COORD * 0.987_654_321;
                    Vec2::new(r * a.cos(), r * a.sin())
                })
                .collect::<Vec<_>>()
        };
        let mut scene = tu::scene();
        scene.obstacles = (0..MAX_OBSTACLES as u64)
            .map(|id| {
                let mut o = tu::obstacle(u64::MAX - id);
                o.pose.x = -9_999_999.123_456_79;
                o.pose.yaw = -12.566_370_614_359_172;
                o.footprint = Footprint::Polygon { vertices: ngon(MAX_POLYGON_VERTICES) };
                o
            })
            .collect();
        let bytes = encode(&scene).unwrap();
        assert!(bytes.len() < MAX_MESSAGE_BYTES / 4, "{}", bytes.len());
        assert_eq!(decode::<SceneSnapshot>(&bytes).unwrap(), scene);
        // Control characters escape to six bytes each.
        let mut d = tu::decision();
        d.reasoning = "\u{1}".repeat(MAX_TEXT_LEN);
        let bytes = encode(&d).unwrap();
        assert!(bytes.len() > 6 * MAX_TEXT_LEN);
        assert_eq!(decode::<ModeDecision>(&bytes).unwrap(), d);
    }

    #[test]
    fn non_numbers_are_rejected() {
        for lit in ["null", "1e999", "-1e999", "NaN", "Infinity", "-inf", "\"0.3\"", "true", "[]"] {
            let json = CONTROL.replace("0.3", lit);
            let e = decode_err::<ControlCommand>(&json);
            // serde_json refuses all of these while parsing; were one to
            // parse to an infinity, validation would still refuse it.
            assert!(matches!(e.code(), "malformed" | "invalid_not_finite"), "{lit}: {e:?}");
        }
        let e = decode_err::<ControlCommand>(&CONTROL.replace("0.3", "null"));
        assert_eq!(e.code(), "malformed");
        assert!(e.to_string().contains("null"), "{e}");
        // Huge but finite literals parse and are then out of range.
        let e = decode_err::<ControlCommand>(&CONTROL.replace("0.3", "1e308"));
        assert_eq!(e.code(), "invalid_out_of_range");
    }

    #[test]
    fn nan_is_never_encoded() {
        let mut c = tu::control();
        c.steer = f64::NAN;
        let e = encode(&c).unwrap_err();
        assert_eq!(e.code(), "invalid_not_finite");
        assert!(matches!(e, EncodeError::Invalid(ref v) if v.field == "steer"));
    }

    #[test]
    fn unknown_fields_are_rejected() {
        // In the message.
        assert_malformed::<ControlCommand>(&CONTROL.replace("\"brake\"", "\"gear\":1,\"brake\""));
        // In the envelope.
        assert_malformed::<ControlCommand>(&CONTROL.replace("{\"schema\"", "{\"v\":2,\"schema\""));
        // In a nested struct and in a footprint variant.
        let json = text(&encode(&tu::obstacles()).unwrap());
        assert_malformed::<ObstacleList>(&json.replacen("\"yaw\"", "\"z\":0,\"yaw\"", 1));
        assert_malformed::<ObstacleList>(&json.replacen("\"kind\":\"box\"", "\"kind\":\"box\",\"height\":1.5", 1));
        assert_malformed::<ObstacleList>(&json.replacen("\"kind\":\"box\"", "\"kind\":\"circle\"", 1));
    }

    #[test]
    fn missing_and_duplicate_fields_are_rejected() {
        assert_malformed::<ControlCommand>(&CONTROL.replace(",\"brake\":0.0", ""));
        assert_malformed::<ControlCommand>(&CONTROL.replace("\"brake\":0.0", "\"brake\":0.0,\"brake\":1.0"));
        assert_malformed::<ControlCommand>(&CONTROL.replace("\"schema\":1", "\"schema\":1,\"schema\":1"));
        assert_malformed::<ControlCommand>(r#"{"schema":1,"kind":"control"}"#);
        assert_malformed::<ControlCommand>(r#"{"schema":1,"kind":"control","msg":null}"#);
        assert_malformed::<ControlCommand>(
            &CONTROL.replace("\"kind\":\"control\"", "\"kind\":\"control\",\"kind\":\"control\""),
        );
    }

    #[test]
    fn not_json() {
        for junk in ["", " ", "{", "[]", "1", "\"control\"", "{\"schema\":1", "\u{feff}{}"] {
            assert_malformed::<ControlCommand>(junk);
        }
        assert!(matches!(decode::<ControlCommand>(&[0xff, 0xfe, 0x00]), Err(DecodeError::Malformed { .. })));
        // Deep nesting hits the parser's recursion limit, not the stack.
        let deep =
            format!("{{\"schema\":1,\"kind\":\"control\",\"msg\":{}{}}}", "[".repeat(100_000), "]".repeat(100_000));
        assert_malformed::<ControlCommand>(&deep);
    }

    #[test]
    fn malformed_error_has_position() {
        let e = decode_err::<ControlCommand>("{\n  \"schema\": 1,\n  \"kind\": \"control\",\n  oops }");
        let DecodeError::Malformed { line, column, ref message } = e else {
            panic!("{e:?}");
        };
        assert_eq!((line, column), (4, 3));
        assert!(!message.contains(" at line "), "{message}");
        assert_eq!(e.to_string(), format!("malformed message at line 4, column 3: {message}"));
    }

    #[test]
    fn invalid_bodies_are_rejected_after_parsing() {
        let mut l = tu::obstacles();
        l.obstacles[3].id = l.obstacles[0].id;
        let json = text(&encode(&tu::obstacles()).unwrap()).replace("\"id\":3,", "\"id\":0,");
        assert_eq!(decode::<ObstacleList>(json.as_bytes()).ok(), None);
        let e = decode_err::<ObstacleList>(&json);
        assert_eq!(e.code(), "invalid_duplicate");
        assert_eq!(e.to_string(), "invalid obstacles[3].id: duplicates an earlier entry");
        let e = decode_err::<ControlCommand>(&CONTROL.replace("-0.2", "-1.2"));
        assert_eq!(
            e,
            DecodeError::Invalid(ValidationError::new(
                "steer",
                Reason::OutOfRange { value: -1.2, min: -1.0, max: 1.0 }
            ))
        );
        assert_eq!(e.to_string(), "invalid steer: -1.2 is outside [-1, 1]");
    }

    #[test]
    fn encode_into_reuses_and_clears() {
        let mut buf = Vec::with_capacity(4096);
        let ptr = buf.as_ptr();
        for stamp in 0..100 {
            encode_into(&ControlCommand::coast(stamp), &mut buf).unwrap();
            assert_eq!(decode::<ControlCommand>(&buf).unwrap().stamp_ns, stamp);
        }
        assert_eq!(buf.as_ptr(), ptr, "reallocated");
        let mut bad = tu::control();
        bad.throttle = 2.0;
        assert!(matches!(encode_into(&bad, &mut buf), Err(EncodeError::Invalid(_))));
        assert!(buf.is_empty());
        assert_eq!(encode(&tu::control()).unwrap(), CONTROL.as_bytes());
    }

    #[test]
    fn error_codes_are_identifiers() {
        let reasons = crate::testutil::reasons();
        let mut codes = vec![
            DecodeError::TooLarge { len: 0, max: 0 }.code(),
            DecodeError::UnsupportedSchema { found: 0, supported: 1 }.code(),
            DecodeError::WrongKind { found: String::new(), expected: "" }.code(),
            DecodeError::Malformed { line: 0, column: 0, message: String::new() }.code(),
        ];
        for r in reasons {
            let d = DecodeError::Invalid(ValidationError::new("f", r.clone())).code();
            assert_eq!(d, format!("invalid_{}", r.code()));
            assert_eq!(EncodeError::Invalid(ValidationError::new("f", r)).code(), d);
            codes.push(d);
        }
        assert!(codes.iter().all(|c| is_identifier(c)));
        let n = codes.len();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), n);
        assert_eq!(EncodeError::TooLarge { len: 0, max: 0 }.code(), "too_large");
        assert_eq!(EncodeError::Serialize(String::new()).code(), "serialize");
    }

    #[test]
    fn large_stamps_are_exact() {
        let c = ControlCommand::coast(crate::MAX_STAMP_NS - 1);
        round_trip(&c);
        assert!(text(&encode(&c).unwrap()).contains("\"stamp_ns\":7258118399999999999"));
    }

    // -----------------------------------------------------------------------
    // Properties
    // -----------------------------------------------------------------------

    fn rt<M: Message + PartialEq + Debug + Clone>(m: &M) -> Result<(), TestCaseError> {
        prop_assert_eq!(m.validate(), Ok(()));
        let bytes = encode(m).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(&decode::<M>(&bytes), &Ok(m.clone()));
        // encode_into gives the same bytes.
        let mut buf = vec![1, 2, 3];
        encode_into(m, &mut buf).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(buf, bytes);
        Ok(())
    }

    proptest! {
        #[test]
        fn round_trip_ego(m in tu::arb_ego()) { rt(&m)?; }

        #[test]
        fn round_trip_obstacles(m in tu::arb_obstacle_list()) { rt(&m)?; }

        #[test]
        fn round_trip_scene(m in tu::arb_scene()) { rt(&m)?; }

        #[test]
        fn round_trip_decision(m in tu::arb_decision()) { rt(&m)?; }

        #[test]
        fn round_trip_control(m in tu::arb_control()) { rt(&m)?; }

        #[test]
        fn round_trip_ackermann(m in tu::arb_ackermann()) { rt(&m)?; }

        #[test]
        fn round_trip_trajectory(m in tu::arb_trajectory()) { rt(&m)?; }

        #[test]
        fn round_trip_status(m in tu::arb_status()) { rt(&m)?; }
    }

    /// A valid message of any kind, encoded.
    fn arb_encoded() -> impl Strategy<Value = Vec<u8>> {
        fn enc<M: Message>(m: M) -> Vec<u8> {
            encode(&m).unwrap_or_default()
        }
        prop_oneof![
            tu::arb_ego().prop_map(enc),
            tu::arb_obstacle_list().prop_map(enc),
            tu::arb_scene().prop_map(enc),
            tu::arb_decision().prop_map(enc),
            tu::arb_control().prop_map(enc),
            tu::arb_ackermann().prop_map(enc),
            tu::arb_trajectory().prop_map(enc),
            tu::arb_status().prop_map(enc),
        ]
    }

    /// Arbitrary JSON, with keys drawn mostly from real field names.
    fn arb_json() -> impl Strategy<Value = serde_json::Value> {
        use serde_json::Value;
        let key = prop_oneof![
            prop::sample::select(vec![
                "stamp_ns",
                "x",
                "y",
                "yaw",
                "pose",
                "id",
                "kind",
                "box",
                "polygon",
                "length",
                "width",
                "vertices",
                "velocity",
                "footprint",
                "obstacles",
                "points",
                "t",
                "v",
                "rejected",
                "vehicle",
                "mode",
                "speed",
                "ego",
                "track",
                "s",
                "throttle",
            ])
            .prop_map(str::to_owned),
            "[a-z_]{0,8}",
        ];
        let leaf = prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::Bool),
            any::<u64>().prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            any::<f64>().prop_map(Value::from),
            prop::sample::select(vec!["fd", "sa", "box", "polygon", "keep", "llm", ""]).prop_map(Value::from),
            ".{0,12}".prop_map(Value::String),
        ];
        leaf.prop_recursive(4, 64, 8, move |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
                prop::collection::btree_map(key.clone(), inner, 0..8)
                    .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
            decode_all(&bytes);
        }

        #[test]
        fn arbitrary_text_never_panics(s in "\\PC{0,256}") {
            decode_all(s.as_bytes());
        }
    }

    proptest! {
        #[test]
        fn mutated_encodings_never_panic(
            mut bytes in arb_encoded(),
            mutations in prop::collection::vec(crate::fuzz::arb_mutation(), 1..8),
        ) {
            for m in &mutations {
                crate::fuzz::apply(&mut bytes, m);
                decode_all(&bytes);
            }
        }

        #[test]
        fn arbitrary_bodies_never_panic(
            kind in prop::sample::select(vec![
                "ego_state", "obstacles", "scene", "decision", "control", "ackermann",
                "trajectory", "status",
            ]),
            msg in arb_json(),
        ) {
            let envelope = serde_json::json!({ "schema": SCHEMA_VERSION, "kind": kind, "msg": msg });
            let bytes = serde_json::to_vec(&envelope).unwrap_or_default();
            decode_all(&bytes);
        }
    }
}
