//! The LAP wire protocol.
//!
//! LAP's services (planner, mode switcher), the simulator and the external
//! peers (CARLA bridge, highway-env) talk over Zenoh. This crate is
//! everything they must agree on, kept in one place so that agreement is
//! checked by the compiler and by the tests rather than by convention:
//!
//! - [`msg`]: the message types, SI units, radians, nanosecond stamps;
//! - [`validate`]: the rules every field obeys, their limits as consts, and
//!   typed errors that name the offending field;
//! - [`codec`]: the only encode/decode entry points, a versioned JSON
//!   envelope that validates in both directions;
//! - [`keys`]: the key expressions `lap/<vehicle>/<topic>`;
//! - [`ros`]: ROS 2 / CARLA wire compatibility (CDR codecs of the CARLA ROS
//!   bridge's messages, conversions to and from ours, Zenoh keys).
//!
//! No function in this crate panics on any input.
//!
//! ```
//! use lap_proto::{ControlCommand, DecodeError, decode, encode};
//!
//! let cmd = ControlCommand { stamp_ns: 1_000_000, throttle: 0.4, steer: -0.1, brake: 0.0 };
//! let bytes = encode(&cmd)?;
//! assert!(bytes.starts_with(br#"{"schema":1,"kind":"control","msg":{"#));
//! assert_eq!(decode::<ControlCommand>(&bytes)?, cmd);
//!
//! // Invalid messages never reach the wire...
//! let bad = ControlCommand { throttle: 1.5, ..cmd };
//! assert!(encode(&bad).is_err());
//! // ...nor the caller.
//! let forged = br#"{"schema":1,"kind":"control","msg":{"stamp_ns":0,"throttle":1.5,"steer":0,"brake":0}}"#;
//! let err = decode::<ControlCommand>(forged).unwrap_err();
//! assert_eq!(err.code(), "invalid_out_of_range");
//! assert!(matches!(err, DecodeError::Invalid(ref e) if e.field == "throttle"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod codec;
#[cfg(any(test, feature = "fuzz"))]
pub mod fuzz;
pub mod keys;
pub mod msg;
pub mod ros;
pub mod validate;

#[cfg(test)]
mod testutil;

pub use codec::{DecodeError, EncodeError, Message, SCHEMA_VERSION, decode, encode, encode_into};
pub use keys::{KeyError, Topic, VehicleId};
pub use msg::{
    AckermannCommand, ControlCommand, DecisionSource, EgoState, Footprint, Mode, ModeDecision, Obstacle, ObstacleList,
    ParseEnumError, PlannerStatus, Pose2, SceneSnapshot, SegmentKind, SpeedCommand, TrackContext, Trajectory,
    TrajectoryPoint, Trigger, Vec2,
};
pub use validate::{
    CONVEXITY_EPS, MAX_ACCEL, MAX_COORD, MAX_CURVATURE, MAX_FOOTPRINT_DIM, MAX_HORIZON_S, MAX_ID_LEN, MAX_JERK,
    MAX_LATENCY_MS, MAX_LATERAL_OFFSET, MAX_MESSAGE_BYTES, MAX_OBSTACLES, MAX_POLYGON_COORD, MAX_POLYGON_VERTICES,
    MAX_SOLVE_US, MAX_SPEED, MAX_STAMP_NS, MAX_STATUS_ENTRIES, MAX_STEERING_ANGLE, MAX_STEERING_RATE, MAX_TEXT_LEN,
    MAX_TRACK_LENGTH, MAX_TRACK_WIDTH, MAX_TRAJECTORY_POINTS, MAX_YAW, MAX_YAW_RATE, MIN_POLYGON_VERTICES, Reason,
    Validate, ValidationError,
};
