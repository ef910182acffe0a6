//! ROS 2 / CARLA wire compatibility, without ROS.
//!
//! The CARLA ROS bridge publishes the ego's odometry and the tracked objects
//! and takes control commands as ROS 2 messages. zenoh-bridge-ros2dds carries
//! them over Zenoh as raw DDS samples under the topic name without its
//! leading `/` (`carla/<role>/odometry`); rmw_zenoh uses its own key form and
//! a metadata attachment. This module lets LAP speak to either directly: the
//! few message types involved, their CDR codec, conversions to and from our
//! own messages, and the keys.
//!
//! - Definitions are those of **ROS 2 Humble**, the distribution to run the
//!   bridges with: Humble added `polygon` (for prisms) to
//!   `shape_msgs/SolidPrimitive`, so the `derived_object_msgs/Object`s of a
//!   Foxy peer (the CARLA bridge's own release targets Foxy) would be
//!   misread. Humble has no type hashes: rmw_zenoh keys end in
//!   `TypeHashNotSupported`.
//! - Encoding: plain CDR (XCDR1) little-endian after the encapsulation header
//!   `00 01 00 00`, each primitive aligned to its size counted from after the
//!   header, strings as a `u32` length (with the NUL) then the bytes and NUL,
//!   sequences as a `u32` count. Written by hand: it is a hundred lines, needs
//!   no dependency, and every malformed input maps to a typed [`CdrError`]
//!   (never a panic); `tests/e2e/ros.rs` checks the bytes against the Python
//!   `rosbags` package both ways.
//! - Conversions validate like the rest of the crate: a ROS message becomes
//!   one of ours only if the result passes [`Validate`], and ours become ROS
//!   messages only if they are valid. Errors name the ROS field where the
//!   ROS message is at fault (`header.stamp.sec`, `objects[2].shape.type`)
//!   and our field otherwise (`obstacles[2].footprint.length`).
//! - CARLA's `steer` is positive to the **right** (Unreal's left-handed
//!   frame; the bridge forwards it unchanged, and `carla_ackermann_control`
//!   negates the ROS steering angle to get it); ours and
//!   `ackermann_msgs/AckermannDrive`'s are positive to the left.
//!
//! ```
//! use lap_proto::ControlCommand;
//! use lap_proto::ros::{CarlaEgoVehicleControl, CarlaTopic, RosMessage};
//!
//! let cmd = ControlCommand { stamp_ns: 1_500_000_000, throttle: 0.4, steer: 0.1, brake: 0.0 };
//! let carla = CarlaEgoVehicleControl::try_from(&cmd)?;
//! assert_eq!((carla.throttle, carla.steer), (0.4, -0.1));
//! let key = CarlaTopic::VehicleControlCmd.ros2dds_key("ego_vehicle")?;
//! assert_eq!(key, "carla/ego_vehicle/vehicle_control_cmd");
//! let payload = carla.encode();
//! assert!(payload.starts_with(&[0, 1, 0, 0]));
//! assert_eq!(CarlaEgoVehicleControl::decode(&payload)?, carla);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::fmt;

use thiserror::Error;

use crate::msg::{AckermannCommand, ControlCommand, EgoState, Footprint, Obstacle, ObstacleList, Pose2, Vec2};
use crate::validate::{
    MAX_ID_LEN, MAX_MESSAGE_BYTES, MAX_OBSTACLES, Reason, Validate, ValidationError, in_range, length,
};

/// The encapsulation header this module writes: CDR, little-endian, no
/// options.
pub const ENCAPSULATION: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

const HEADER_LEN: usize = ENCAPSULATION.len();
const NANOS_PER_SEC: u64 = 1_000_000_000;

// ---------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------

/// Why bytes could not be decoded into a ROS message. Offsets count from the
/// start of the payload, header included.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CdrError {
    /// The payload exceeds [`MAX_MESSAGE_BYTES`]; it was not parsed.
    #[error("payload of {len} bytes exceeds {max}")]
    TooLarge {
        /// Payload length, in bytes.
        len: usize,
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// The encapsulation header is not CDR little-endian (`00 01 00 0p`, with
    /// `p` <= 3 padding bytes announced).
    #[error("encapsulation header {found:02x?} is not CDR little-endian (00 01 00 00)")]
    BadHeader {
        /// The four header bytes.
        found: [u8; 4],
    },
    /// The payload ends inside a field, its alignment padding, or the
    /// header.
    #[error("payload ends within {needed} bytes needed at offset {offset}")]
    Truncated {
        /// Where the field (or its padding) starts.
        offset: usize,
        /// How many bytes it needs from there (a length field counts with
        /// the bytes it announces).
        needed: usize,
    },
    /// Bytes follow the message that are not alignment padding (up to three
    /// zero bytes that end the payload on a 4-byte boundary).
    #[error("{len} bytes follow the message at offset {offset}")]
    TrailingBytes {
        /// Where the message ended.
        offset: usize,
        /// How many bytes follow it.
        len: usize,
    },
    /// A `bool` is neither 0 nor 1.
    #[error("bool at offset {offset} is {value}, not 0 or 1")]
    BadBool {
        /// Where it is.
        offset: usize,
        /// Its byte.
        value: u8,
    },
    /// A string has length 0 (no room for its NUL), does not end in NUL, or
    /// is not UTF-8.
    #[error("string at offset {offset} is not NUL-terminated UTF-8")]
    BadString {
        /// Where its length field is.
        offset: usize,
    },
    /// A bounded sequence is longer than its bound.
    #[error("sequence at offset {offset} has {len} elements, more than its bound {max}")]
    TooLong {
        /// Where its count field is.
        offset: usize,
        /// Its element count.
        len: usize,
        /// The bound.
        max: usize,
    },
}

impl CdrError {
    /// A stable short code for counters, for example `"truncated"`.
    #[must_use]
    pub fn code(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } => "too_large",
            Self::BadHeader { .. } => "bad_header",
            Self::Truncated { .. } => "truncated",
            Self::TrailingBytes { .. } => "trailing_bytes",
            Self::BadBool { .. } => "bad_bool",
            Self::BadString { .. } => "bad_string",
            Self::TooLong { .. } => "too_long",
        }
    }
}

// ---------------------------------------------------------------------------
// The CDR codec
// ---------------------------------------------------------------------------

/// The codec's internals: public names in a private module, so that
/// [`RosMessage`] can require them without other crates implementing it.
mod wire {
    use super::{CdrError, HEADER_LEN};

    /// Appends CDR to a buffer that starts with the encapsulation header.
    #[derive(Debug)]
    pub struct Writer {
        pub(super) buf: Vec<u8>,
    }

    impl Writer {
        /// Zero padding up to a multiple of `n` bytes after the header.
        fn align(&mut self, n: usize) {
            let pad = (n - (self.buf.len() - HEADER_LEN) % n) % n;
            self.buf.resize(self.buf.len() + pad, 0);
        }

        /// A primitive of `N` bytes, aligned to `N`.
        pub fn primitive<const N: usize>(&mut self, bytes: [u8; N]) {
            self.align(N);
            self.buf.extend_from_slice(&bytes);
        }

        /// A sequence or string length.
        pub fn count(&mut self, n: usize) {
            // Nothing this large fits in memory; saturating keeps encode
            // infallible and makes the receiver fail on truncation.
            self.primitive(u32::try_from(n).unwrap_or(u32::MAX).to_le_bytes());
        }

        pub fn bytes(&mut self, bytes: &[u8]) {
            self.buf.extend_from_slice(bytes);
        }
    }

    /// Reads CDR from a whole payload, header included.
    #[derive(Debug)]
    pub struct Reader<'a> {
        pub(super) payload: &'a [u8],
        pub(super) pos: usize,
    }

    impl<'a> Reader<'a> {
        /// The offset of the next byte.
        pub fn offset(&self) -> usize {
            self.pos
        }

        /// Skips the padding to a multiple of `n` bytes after the header;
        /// returns the new offset.
        pub fn align(&mut self, n: usize) -> Result<usize, CdrError> {
            let pad = (n - (self.pos - HEADER_LEN) % n) % n;
            if pad > self.payload.len().saturating_sub(self.pos) {
                return Err(CdrError::Truncated { offset: self.pos, needed: pad });
            }
            self.pos += pad;
            Ok(self.pos)
        }

        /// The next `n` bytes.
        pub fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
            let truncated = CdrError::Truncated { offset: self.pos, needed: n };
            let bytes = self.payload.get(self.pos..).and_then(|rest| rest.get(..n)).ok_or(truncated)?;
            self.pos += n;
            Ok(bytes)
        }

        /// A primitive of `N` bytes, aligned to `N`.
        pub fn primitive<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
            let offset = self.align(N)?;
            self.take(N)?.try_into().map_err(|_| CdrError::Truncated { offset, needed: N })
        }

        /// A sequence or string length, checked against the bytes left
        /// (every element takes at least one), so that a forged count cannot
        /// make us allocate.
        pub fn count(&mut self) -> Result<usize, CdrError> {
            let offset = self.align(4)?;
            let n = u32::from_le_bytes(self.primitive()?) as usize;
            if n > self.payload.len().saturating_sub(self.pos) {
                return Err(CdrError::Truncated { offset, needed: 4 + n });
            }
            Ok(n)
        }
    }

    /// A type with a CDR encoding.
    pub trait Cdr: Sized {
        /// Appends `self`.
        fn write(&self, w: &mut Writer);
        /// Reads one value.
        ///
        /// # Errors
        /// A [`CdrError`] if the bytes are not a valid encoding.
        fn read(r: &mut Reader<'_>) -> Result<Self, CdrError>;
    }
}

use wire::{Cdr, Reader, Writer};

macro_rules! primitive {
    ($($t:ty),*) => {$(
        impl Cdr for $t {
            fn write(&self, w: &mut Writer) {
                w.primitive(self.to_le_bytes());
            }
            fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
                Ok(<$t>::from_le_bytes(r.primitive()?))
            }
        }
    )*};
}

primitive!(u8, i32, u32, f32, f64);

impl Cdr for bool {
    fn write(&self, w: &mut Writer) {
        w.primitive([u8::from(*self)]);
    }
    fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let offset = r.offset();
        match r.primitive::<1>()? {
            [0] => Ok(false),
            [1] => Ok(true),
            [value] => Err(CdrError::BadBool { offset, value }),
        }
    }
}

impl Cdr for String {
    fn write(&self, w: &mut Writer) {
        w.count(self.len() + 1);
        w.bytes(self.as_bytes());
        w.bytes(&[0]);
    }
    fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let offset = r.align(4)?;
        let n = r.count()?;
        let bad = CdrError::BadString { offset };
        match r.take(n)?.split_last() {
            Some((0, text)) => std::str::from_utf8(text).map(str::to_owned).map_err(|_| bad),
            _ => Err(bad),
        }
    }
}

impl<T: Cdr> Cdr for Vec<T> {
    fn write(&self, w: &mut Writer) {
        w.count(self.len());
        for x in self {
            x.write(w);
        }
    }
    fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let n = r.count()?;
        (0..n).map(|_| T::read(r)).collect()
    }
}

impl<T: Cdr + Copy + Default, const N: usize> Cdr for [T; N] {
    fn write(&self, w: &mut Writer) {
        for x in self {
            x.write(w);
        }
    }
    fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let mut out = [T::default(); N];
        for x in &mut out {
            *x = T::read(r)?;
        }
        Ok(out)
    }
}

/// A ROS 2 message that can be sent on its own.
pub trait RosMessage: Cdr {
    /// The ROS type name, for example `"nav_msgs/msg/Odometry"`.
    const TYPE_NAME: &'static str;
    /// The DDS type name, for example `"nav_msgs::msg::dds_::Odometry_"`.
    const DDS_TYPE_NAME: &'static str;

    /// The payload: encapsulation header, then the CDR of `self`.
    #[must_use]
    fn encode(&self) -> Vec<u8> {
        let mut buf = Vec::new();
        self.encode_into(&mut buf);
        buf
    }

    /// As [`RosMessage::encode`], into `buf` (cleared first), to reuse its
    /// allocation.
    fn encode_into(&self, buf: &mut Vec<u8>) {
        buf.clear();
        buf.extend_from_slice(&ENCAPSULATION);
        let mut w = Writer { buf: std::mem::take(buf) };
        self.write(&mut w);
        *buf = w.buf;
    }

    /// Decodes a payload. Up to three zero bytes of alignment padding may
    /// follow the message (DDS-XTypes 1.3 §7.6.3.1.2 announces them in the
    /// header's last byte; some writers send them unannounced).
    ///
    /// # Errors
    /// A [`CdrError`]: too large, wrong header, truncated, trailing bytes, or
    /// an invalid bool, string or bounded sequence.
    fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        if payload.len() > MAX_MESSAGE_BYTES {
            return Err(CdrError::TooLarge { len: payload.len(), max: MAX_MESSAGE_BYTES });
        }
        let header: [u8; HEADER_LEN] = payload
            .get(..HEADER_LEN)
            .and_then(|h| h.try_into().ok())
            .ok_or(CdrError::Truncated { offset: 0, needed: HEADER_LEN })?;
        if header[..3] != ENCAPSULATION[..3] || header[3] > 3 {
            return Err(CdrError::BadHeader { found: header });
        }
        let mut r = Reader { payload, pos: HEADER_LEN };
        let msg = Self::read(&mut r)?;
        let rest = payload.get(r.pos..).unwrap_or_default();
        let padding = rest.len() < 4 && payload.len().is_multiple_of(4) && rest.iter().all(|&b| b == 0);
        if rest.is_empty() || padding {
            Ok(msg)
        } else {
            Err(CdrError::TrailingBytes { offset: r.pos, len: rest.len() })
        }
    }
}

/// Defines a struct with public fields and its CDR encoding: the fields in
/// declaration order, which is the `.msg` order.
macro_rules! ros_struct {
    (
        $(#[$meta:meta])*
        $name:ident { $( $(#[$fmeta:meta])* $field:ident : $ty:ty ),+ $(,)? }
    ) => {
        $(#[$meta])*
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty, )+
        }

        impl Cdr for $name {
            fn write(&self, w: &mut Writer) {
                $( self.$field.write(w); )+
            }
            fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
                // Struct expressions evaluate their fields in the order written.
                Ok(Self { $( $field: Cdr::read(r)?, )+ })
            }
        }
    };
}

macro_rules! ros_message {
    ($($name:ident = $package:literal),+ $(,)?) => {$(
        impl RosMessage for $name {
            const TYPE_NAME: &'static str = concat!($package, "/msg/", stringify!($name));
            const DDS_TYPE_NAME: &'static str = concat!($package, "::msg::dds_::", stringify!($name), "_");
        }
    )+};
}

// ---------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------

ros_struct! {
    /// `builtin_interfaces/msg/Time`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    Time {
        /// Seconds since the epoch (sim time from 0 in CARLA).
        sec: i32,
        /// Nanoseconds within the second, in [0, 1e9).
        nanosec: u32,
    }
}

impl Time {
    /// The time `stamp_ns` nanoseconds after the epoch; `None` from 2038 on
    /// (beyond `i32` seconds).
    #[must_use]
    pub fn from_nanos(stamp_ns: u64) -> Option<Self> {
        let sec = i32::try_from(stamp_ns / NANOS_PER_SEC).ok()?;
        // The remainder is below 1e9, so it fits.
        Some(Self { sec, nanosec: (stamp_ns % NANOS_PER_SEC) as u32 })
    }

    /// Nanoseconds since the epoch; `None` if `sec` is negative or
    /// `nanosec` is not below 1e9.
    #[must_use]
    pub fn nanos(self) -> Option<u64> {
        let sec = u64::try_from(self.sec).ok()?;
        (u64::from(self.nanosec) < NANOS_PER_SEC).then(|| sec * NANOS_PER_SEC + u64::from(self.nanosec))
    }
}

ros_struct! {
    /// `std_msgs/msg/Header`.
    #[derive(Debug, Clone, PartialEq, Eq, Default)]
    Header {
        /// Time of the data.
        stamp: Time,
        /// Frame of the data (`map` for CARLA's world frame).
        frame_id: String,
    }
}

ros_struct! {
    /// `geometry_msgs/msg/Point`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Point { x: f64, y: f64, z: f64 }
}

ros_struct! {
    /// `geometry_msgs/msg/Point32`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Point32 { x: f32, y: f32, z: f32 }
}

ros_struct! {
    /// `geometry_msgs/msg/Vector3`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Vector3 { x: f64, y: f64, z: f64 }
}

ros_struct! {
    /// `geometry_msgs/msg/Quaternion`; the default is the identity, as in ROS 2.
    #[derive(Debug, Clone, Copy, PartialEq)]
    Quaternion { x: f64, y: f64, z: f64, w: f64 }
}

impl Default for Quaternion {
    fn default() -> Self {
        Self { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

impl Quaternion {
    /// Largest accepted deviation of a quaternion's norm from 1 in the
    /// conversions to our messages.
    pub const NORM_TOLERANCE: f64 = 1e-3;

    /// The rotation by `yaw` radians about z.
    #[must_use]
    pub fn from_yaw(yaw: f64) -> Self {
        let (s, c) = (0.5 * yaw).sin_cos();
        Self { x: 0.0, y: 0.0, z: s, w: c }
    }

    /// The heading about z (the yaw of the z-y-x Euler angles), in [-π, π].
    #[must_use]
    pub fn yaw(&self) -> f64 {
        let Self { x, y, z, w } = *self;
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
    }
}

ros_struct! {
    /// `geometry_msgs/msg/Pose`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Pose { position: Point, orientation: Quaternion }
}

ros_struct! {
    /// `geometry_msgs/msg/PoseWithCovariance`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    PoseWithCovariance {
        pose: Pose,
        /// Row-major 6×6 covariance of (x, y, z, roll, pitch, yaw).
        covariance: [f64; 36],
    }
}

ros_struct! {
    /// `geometry_msgs/msg/Twist`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Twist { linear: Vector3, angular: Vector3 }
}

ros_struct! {
    /// `geometry_msgs/msg/TwistWithCovariance`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    TwistWithCovariance {
        twist: Twist,
        /// Row-major 6×6 covariance of (vx, vy, vz, wx, wy, wz).
        covariance: [f64; 36],
    }
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        Self { pose: Pose::default(), covariance: [0.0; 36] }
    }
}

impl Default for TwistWithCovariance {
    fn default() -> Self {
        Self { twist: Twist::default(), covariance: [0.0; 36] }
    }
}

ros_struct! {
    /// `geometry_msgs/msg/Accel`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    Accel { linear: Vector3, angular: Vector3 }
}

ros_struct! {
    /// `geometry_msgs/msg/Polygon`.
    #[derive(Debug, Clone, PartialEq, Default)]
    Polygon { points: Vec<Point32> }
}

ros_struct! {
    /// `nav_msgs/msg/Odometry` (CARLA: `/carla/<role>/odometry`, frames
    /// `map` and `<role>`; 716 bytes then).
    #[derive(Debug, Clone, PartialEq, Default)]
    Odometry {
        /// Stamp and the pose's frame.
        header: Header,
        /// The frame of the twist: the vehicle's.
        child_frame_id: String,
        /// Pose in `header.frame_id`.
        pose: PoseWithCovariance,
        /// Velocity in `child_frame_id`.
        twist: TwistWithCovariance,
    }
}

/// `shape_msgs/msg/SolidPrimitive` as of Humble (with `polygon`, and
/// `dimensions` bounded to [`SolidPrimitive::MAX_DIMENSIONS`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SolidPrimitive {
    /// [`SolidPrimitive::BOX`], `SPHERE` (2), `CYLINDER` (3), `CONE` (4) or
    /// `PRISM` (5).
    pub r#type: u8,
    /// For a box: the extents along x, y, z, in m.
    pub dimensions: Vec<f64>,
    /// For a prism: its cross-section.
    pub polygon: Polygon,
}

impl SolidPrimitive {
    /// The `type` of a box.
    pub const BOX: u8 = 1;
    /// The bound of `dimensions`.
    pub const MAX_DIMENSIONS: usize = 3;

    /// A box of the given extents along x, y and z, in m.
    #[must_use]
    pub fn cuboid(x: f64, y: f64, z: f64) -> Self {
        Self { r#type: Self::BOX, dimensions: vec![x, y, z], polygon: Polygon::default() }
    }
}

impl Cdr for SolidPrimitive {
    fn write(&self, w: &mut Writer) {
        self.r#type.write(w);
        self.dimensions.write(w);
        self.polygon.write(w);
    }
    fn read(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let r#type = u8::read(r)?;
        let offset = r.align(4)?;
        let dimensions = Vec::<f64>::read(r)?;
        if dimensions.len() > Self::MAX_DIMENSIONS {
            return Err(CdrError::TooLong { offset, len: dimensions.len(), max: Self::MAX_DIMENSIONS });
        }
        Ok(Self { r#type, dimensions, polygon: Polygon::read(r)? })
    }
}

ros_struct! {
    /// `derived_object_msgs/msg/Object`: one tracked object.
    #[derive(Debug, Clone, PartialEq, Default)]
    Object {
        /// Stamp and frame (`map` in CARLA).
        header: Header,
        /// Track id (CARLA's actor id).
        id: u32,
        /// 0: detected, 1: tracked.
        detection_level: u8,
        /// Whether `classification` is set.
        object_classified: bool,
        /// Pose of the centre, in `header.frame_id`.
        pose: Pose,
        /// Velocity, in `header.frame_id`.
        twist: Twist,
        /// Acceleration, in `header.frame_id`.
        accel: Accel,
        /// Optional outline.
        polygon: Polygon,
        /// Bounding shape (CARLA: a box of the bounding box).
        shape: SolidPrimitive,
        /// For example 4: pedestrian, 6: car.
        classification: u8,
        /// 0..=255.
        classification_certainty: u8,
        /// Frames with this classification.
        classification_age: u32,
    }
}

ros_struct! {
    /// `derived_object_msgs/msg/ObjectArray` (CARLA: `/carla/<role>/objects`).
    #[derive(Debug, Clone, PartialEq, Default)]
    ObjectArray { header: Header, objects: Vec<Object> }
}

ros_struct! {
    /// `carla_msgs/msg/CarlaEgoVehicleControl` (CARLA:
    /// `/carla/<role>/vehicle_control_cmd`).
    #[derive(Debug, Clone, PartialEq, Default)]
    CarlaEgoVehicleControl {
        /// Ignored by the bridge.
        header: Header,
        /// In [0, 1].
        throttle: f32,
        /// In [-1, 1], positive to the right.
        steer: f32,
        /// In [0, 1].
        brake: f32,
        hand_brake: bool,
        reverse: bool,
        /// Used with `manual_gear_shift` only.
        gear: i32,
        manual_gear_shift: bool,
    }
}

ros_struct! {
    /// `ackermann_msgs/msg/AckermannDrive` (CARLA: `/carla/<role>/ackermann_cmd`).
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    AckermannDrive {
        /// Front-wheel angle, in rad, positive to the left.
        steering_angle: f32,
        /// In rad/s; 0: as fast as possible.
        steering_angle_velocity: f32,
        /// In m/s, negative in reverse.
        speed: f32,
        /// In m/s²; 0: as fast as possible.
        acceleration: f32,
        /// In m/s³; 0: as fast as possible.
        jerk: f32,
    }
}

ros_struct! {
    /// `ackermann_msgs/msg/AckermannDriveStamped`.
    #[derive(Debug, Clone, PartialEq, Default)]
    AckermannDriveStamped { header: Header, drive: AckermannDrive }
}

ros_message! {
    Odometry = "nav_msgs",
    ObjectArray = "derived_object_msgs",
    CarlaEgoVehicleControl = "carla_msgs",
    AckermannDrive = "ackermann_msgs",
    AckermannDriveStamped = "ackermann_msgs",
}

// ---------------------------------------------------------------------------
// Conversions
// ---------------------------------------------------------------------------

fn out_of_range(field: &str, value: f64, min: f64, max: f64) -> ValidationError {
    ValidationError::new(field, Reason::OutOfRange { value, min, max })
}

/// The stamp of a ROS time, or an error on `sec` or `nanosec`.
fn stamp_ns(t: Time) -> Result<u64, ValidationError> {
    if t.sec < 0 {
        return Err(out_of_range("sec", f64::from(t.sec), 0.0, f64::from(i32::MAX)));
    }
    t.nanos().ok_or_else(|| out_of_range("nanosec", f64::from(t.nanosec), 0.0, 999_999_999.0))
}

/// The header of a message stamped `stamp_ns`, or an error on `stamp_ns`
/// from 2038 on.
fn header(stamp_ns: u64) -> Result<Header, ValidationError> {
    let max = f64::from(i32::MAX) * 1e9 + 999_999_999.0;
    let stamp = Time::from_nanos(stamp_ns).ok_or_else(|| out_of_range("stamp_ns", stamp_ns as f64, 0.0, max))?;
    Ok(Header { stamp, frame_id: String::new() })
}

/// The planar pose of a ROS pose; its orientation must be a unit quaternion.
fn pose2(p: &Pose) -> Result<Pose2, ValidationError> {
    let q = p.orientation;
    let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    let tol = Quaternion::NORM_TOLERANCE;
    in_range("orientation", norm, 1.0 - tol, 1.0 + tol)?;
    Ok(Pose2 { x: p.position.x, y: p.position.y, yaw: q.yaw() })
}

/// The ego state in a CARLA odometry: pose and stamp as sent, yaw from the
/// quaternion, speed and yaw rate from the twist (in the vehicle frame, as
/// `nav_msgs/Odometry` prescribes and CARLA sends). Odometry carries no
/// acceleration or steering angle: both are 0.
impl TryFrom<&Odometry> for EgoState {
    type Error = ValidationError;

    fn try_from(o: &Odometry) -> Result<Self, ValidationError> {
        let stamp_ns = stamp_ns(o.header.stamp).map_err(|e| e.within("header.stamp"))?;
        let pose = pose2(&o.pose.pose).map_err(|e| e.within("pose.pose"))?;
        let twist = &o.twist.twist;
        let ego =
            Self { stamp_ns, pose, speed: twist.linear.x, yaw_rate: twist.angular.z, accel: 0.0, steer_angle: 0.0 };
        ego.validate()?;
        Ok(ego)
    }
}

/// One object as an obstacle: box footprint of the shape's x and y extents,
/// centred on the pose, velocity in the header's (world) frame.
fn obstacle(o: &Object) -> Result<Obstacle, ValidationError> {
    let stamp_ns = stamp_ns(o.header.stamp).map_err(|e| e.within("header.stamp"))?;
    let pose = pose2(&o.pose).map_err(|e| e.within("pose"))?;
    let box_type = f64::from(SolidPrimitive::BOX);
    if o.shape.r#type != SolidPrimitive::BOX {
        return Err(out_of_range("type", f64::from(o.shape.r#type), box_type, box_type).within("shape"));
    }
    let [length, width, _height] = o.shape.dimensions[..] else {
        let len = o.shape.dimensions.len();
        let reason = if len < 3 { Reason::TooShort { len, min: 3 } } else { Reason::TooLong { len, max: 3 } };
        return Err(ValidationError::new("dimensions", reason).within("shape"));
    };
    let velocity = Vec2::new(o.twist.linear.x, o.twist.linear.y);
    Ok(Obstacle { id: u64::from(o.id), stamp_ns, pose, velocity, footprint: Footprint::Box { length, width } })
}

/// The obstacles in a CARLA object array, stamped with the array's header.
/// Nothing is skipped: an object that does not convert (not a box, bad
/// stamp or quaternion) or fails validation fails the whole list, and so do
/// more than [`MAX_OBSTACLES`] objects or repeated ids.
impl TryFrom<&ObjectArray> for ObstacleList {
    type Error = ValidationError;

    fn try_from(a: &ObjectArray) -> Result<Self, ValidationError> {
        let stamp_ns = stamp_ns(a.header.stamp).map_err(|e| e.within("header.stamp"))?;
        length("objects", a.objects.len(), 0, MAX_OBSTACLES)?;
        let obstacles = a
            .objects
            .iter()
            .enumerate()
            .map(|(i, o)| obstacle(o).map_err(|e| e.within_index("objects", i)))
            .collect::<Result<Vec<_>, _>>()?;
        let list = Self { stamp_ns, obstacles };
        list.validate()?;
        Ok(list)
    }
}

/// A CARLA control command from ours: same pedals, steer negated (CARLA's
/// is positive to the right), forward gear, no hand brake.
impl TryFrom<&ControlCommand> for CarlaEgoVehicleControl {
    type Error = ValidationError;

    fn try_from(c: &ControlCommand) -> Result<Self, ValidationError> {
        c.validate()?;
        Ok(Self {
            header: header(c.stamp_ns)?,
            throttle: c.throttle as f32,
            // 0 - x rather than -x: no negative zero on the wire.
            steer: (0.0 - c.steer) as f32,
            brake: c.brake as f32,
            hand_brake: false,
            reverse: false,
            gear: 0,
            manual_gear_shift: false,
        })
    }
}

/// An Ackermann drive from ours, field by field in `f32` (the stamp is
/// dropped: CARLA's `ackermann_cmd` is unstamped).
impl TryFrom<&AckermannCommand> for AckermannDrive {
    type Error = ValidationError;

    fn try_from(a: &AckermannCommand) -> Result<Self, ValidationError> {
        a.validate()?;
        Ok(Self {
            steering_angle: a.steering_angle as f32,
            steering_angle_velocity: a.steering_angle_velocity as f32,
            speed: a.speed as f32,
            acceleration: a.acceleration as f32,
            jerk: a.jerk as f32,
        })
    }
}

/// A stamped Ackermann drive from ours (empty frame id).
impl TryFrom<&AckermannCommand> for AckermannDriveStamped {
    type Error = ValidationError;

    fn try_from(a: &AckermannCommand) -> Result<Self, ValidationError> {
        let drive = AckermannDrive::try_from(a)?;
        Ok(Self { header: header(a.stamp_ns)?, drive })
    }
}

// ---------------------------------------------------------------------------
// Topics, keys and the rmw_zenoh attachment
// ---------------------------------------------------------------------------

/// A CARLA role name that is not a ROS name token.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("role {role:?} is not 1..={MAX_ID_LEN} characters of [A-Za-z0-9_] starting with a letter or _")]
pub struct BadRole {
    /// The rejected role (at most its first 64 characters).
    pub role: String,
}

fn check_role(role: &str) -> Result<(), BadRole> {
    let ok = role.len() <= MAX_ID_LEN
        && role.bytes().next().is_some_and(|b| b.is_ascii_alphabetic() || b == b'_')
        && role.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
    if ok { Ok(()) } else { Err(BadRole { role: role.chars().take(MAX_ID_LEN).collect() }) }
}

/// The CARLA ROS bridge topics LAP reads or writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CarlaTopic {
    /// [`Odometry`] of the ego, from CARLA.
    Odometry,
    /// [`ObjectArray`] of the other actors, from CARLA.
    Objects,
    /// [`CarlaEgoVehicleControl`], to CARLA.
    VehicleControlCmd,
    /// [`AckermannDrive`], to CARLA (through `carla_ackermann_control`).
    AckermannCmd,
}

impl CarlaTopic {
    /// Every topic.
    pub const ALL: [Self; 4] = [Self::Odometry, Self::Objects, Self::VehicleControlCmd, Self::AckermannCmd];

    /// The last chunk of the topic name, for example `"odometry"`.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Odometry => "odometry",
            Self::Objects => "objects",
            Self::VehicleControlCmd => "vehicle_control_cmd",
            Self::AckermannCmd => "ackermann_cmd",
        }
    }

    /// The DDS type name of its messages.
    #[must_use]
    pub const fn dds_type_name(self) -> &'static str {
        match self {
            Self::Odometry => Odometry::DDS_TYPE_NAME,
            Self::Objects => ObjectArray::DDS_TYPE_NAME,
            Self::VehicleControlCmd => CarlaEgoVehicleControl::DDS_TYPE_NAME,
            Self::AckermannCmd => AckermannDrive::DDS_TYPE_NAME,
        }
    }

    /// The ROS topic name, `/carla/<role>/<topic>`.
    ///
    /// # Errors
    /// [`BadRole`] unless `role` is a ROS name token.
    pub fn ros_name(self, role: &str) -> Result<String, BadRole> {
        check_role(role)?;
        Ok(format!("/carla/{role}/{}", self.as_str()))
    }

    /// The zenoh-bridge-ros2dds key: `carla/<role>/<topic>`.
    ///
    /// # Errors
    /// [`BadRole`] unless `role` is a ROS name token.
    pub fn ros2dds_key(self, role: &str) -> Result<String, BadRole> {
        check_role(role)?;
        Ok(format!("carla/{role}/{}", self.as_str()))
    }

    /// The rmw_zenoh key: `<domain>/carla/<role>/<topic>/<dds type>/<hash>`.
    ///
    /// # Errors
    /// [`BadRole`] unless `role` is a ROS name token.
    pub fn rmw_zenoh_key(self, domain_id: u32, role: &str, hash: &TypeHash) -> Result<String, BadRole> {
        Ok(format!("{domain_id}/{}/{}/{hash}", self.ros2dds_key(role)?, self.dds_type_name()))
    }
}

impl fmt::Display for CarlaTopic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The type hash in an rmw_zenoh key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TypeHash {
    /// Humble and earlier: `TypeHashNotSupported`.
    NotSupported,
    /// Iron and later: `RIHS01_` and the SHA-256 of the type description
    /// in lowercase hex.
    Rihs01([u8; 32]),
}

impl fmt::Display for TypeHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotSupported => f.write_str("TypeHashNotSupported"),
            Self::Rihs01(hash) => {
                f.write_str("RIHS01_")?;
                hash.iter().try_for_each(|b| write!(f, "{b:02x}"))
            }
        }
    }
}

/// The metadata rmw_zenoh attaches to every sample; its subscribers drop
/// samples without it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RmwAttachment {
    /// The publisher's sample counter.
    pub sequence_number: i64,
    /// Publication time, in ns since the epoch.
    pub source_timestamp_ns: i64,
    /// The publisher's id.
    pub source_gid: [u8; 16],
}

/// An attachment that is not rmw_zenoh's.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum AttachmentError {
    /// Not [`RmwAttachment::LEN`] bytes.
    #[error("attachment of {len} bytes, not {}", RmwAttachment::LEN)]
    WrongLength {
        /// Its length.
        len: usize,
    },
    /// The gid's length prefix is not 16.
    #[error("gid length {found}, not 16")]
    BadGidLength {
        /// The prefix byte.
        found: u8,
    },
}

impl RmwAttachment {
    /// Encoded length: sequence number and timestamp (`i64` LE each), the
    /// gid's length 16 as one byte, the gid.
    pub const LEN: usize = 33;

    /// The attachment bytes.
    #[must_use]
    pub fn encode(&self) -> [u8; Self::LEN] {
        let mut out = [0; Self::LEN];
        out[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.source_gid);
        out
    }

    /// Parses attachment bytes.
    ///
    /// # Errors
    /// [`AttachmentError`] for a wrong length or gid length.
    pub fn decode(bytes: &[u8]) -> Result<Self, AttachmentError> {
        let b: &[u8; Self::LEN] = bytes.try_into().map_err(|_| AttachmentError::WrongLength { len: bytes.len() })?;
        if b[16] != 16 {
            return Err(AttachmentError::BadGidLength { found: b[16] });
        }
        let i64_at = |i: usize| {
            let mut le = [0; 8];
            le.copy_from_slice(&b[i..i + 8]);
            i64::from_le_bytes(le)
        };
        let mut source_gid = [0; 16];
        source_gid.copy_from_slice(&b[17..]);
        Ok(Self { sequence_number: i64_at(0), source_timestamp_ns: i64_at(8), source_gid })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::f64::consts::PI;

    use proptest::prelude::*;

    use super::*;
    use crate::testutil as tu;

    fn cov(scale: f64) -> [f64; 36] {
        std::array::from_fn(|i| scale * i as f64)
    }

    fn header(sec: i32, frame: &str) -> Header {
        Header { stamp: Time { sec, nanosec: 250_000_000 }, frame_id: frame.into() }
    }

    fn odometry() -> Odometry {
        let position = Point { x: 12.5, y: -3.25, z: 0.1 };
        let linear = Vector3 { x: 17.0, y: 0.2, z: 0.0 };
        let angular = Vector3 { x: 0.0, y: 0.0, z: 0.05 };
        Odometry {
            header: header(12, "map"),
            child_frame_id: "ego_vehicle".into(),
            pose: PoseWithCovariance {
                pose: Pose { position, orientation: Quaternion::from_yaw(0.3) },
                covariance: cov(0.5),
            },
            twist: TwistWithCovariance { twist: Twist { linear, angular }, covariance: cov(-0.25) },
        }
    }

    fn object(id: u32, x: f64) -> Object {
        Object {
            header: header(12, "map"),
            id,
            detection_level: 1,
            object_classified: true,
            pose: Pose { position: Point { x, y: 3.5, z: 0.0 }, orientation: Quaternion::from_yaw(-0.1) },
            twist: Twist { linear: Vector3 { x: 8.0, y: -0.5, z: 0.0 }, angular: Vector3::default() },
            accel: Accel { linear: Vector3 { x: 0.5, y: 0.0, z: 0.0 }, angular: Vector3::default() },
            polygon: Polygon { points: vec![Point32 { x: 1.0, y: 2.0, z: 0.5 }] },
            shape: SolidPrimitive::cuboid(4.5, 1.9, 1.5),
            classification: 6,
            classification_certainty: 255,
            classification_age: 17,
        }
    }

    fn objects() -> ObjectArray {
        ObjectArray { header: header(12, "map"), objects: vec![object(7, 30.0), object(9, 55.0)] }
    }

    fn control() -> CarlaEgoVehicleControl {
        CarlaEgoVehicleControl {
            header: header(3, ""),
            throttle: 0.4,
            steer: -0.25,
            brake: 0.0,
            hand_brake: false,
            reverse: true,
            gear: 1,
            manual_gear_shift: true,
        }
    }

    fn drive() -> AckermannDrive {
        AckermannDrive { steering_angle: 0.1, steering_angle_velocity: 0.5, speed: 12.0, acceleration: 1.5, jerk: 0.0 }
    }

    /// Whether bytes decode as one message type.
    type Decoder = fn(&[u8]) -> bool;

    fn decodes<M: RosMessage>(bytes: &[u8]) -> bool {
        M::decode(bytes).is_ok()
    }

    /// Every sample, encoded, with the decoder of its type.
    fn samples() -> Vec<(Vec<u8>, Decoder)> {
        let stamped = AckermannDriveStamped { header: header(4, "base_link"), drive: drive() };
        vec![
            (odometry().encode(), decodes::<Odometry>),
            (objects().encode(), decodes::<ObjectArray>),
            (ObjectArray::default().encode(), decodes::<ObjectArray>),
            (control().encode(), decodes::<CarlaEgoVehicleControl>),
            (drive().encode(), decodes::<AckermannDrive>),
            (stamped.encode(), decodes::<AckermannDriveStamped>),
        ]
    }

    /// Decodes `bytes` as every message type.
    fn decode_all(bytes: &[u8]) {
        decodes::<Odometry>(bytes);
        decodes::<ObjectArray>(bytes);
        decodes::<CarlaEgoVehicleControl>(bytes);
        decodes::<AckermannDrive>(bytes);
        decodes::<AckermannDriveStamped>(bytes);
        let _ = RmwAttachment::decode(bytes);
    }

    fn round_trip<M: RosMessage + PartialEq + fmt::Debug>(m: &M) {
        let bytes = m.encode();
        assert_eq!(&M::decode(&bytes).unwrap(), m);
        let mut buf = vec![9; 3];
        m.encode_into(&mut buf);
        assert_eq!(buf, bytes);
    }

    #[test]
    fn carla_odometry_is_716_bytes_laid_out_as_rosbags_writes_it() {
        let mut o = Odometry { child_frame_id: "ego_vehicle".into(), ..Odometry::default() };
        o.header = Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "map".into() };
        o.pose.pose.position.x = 1.0;
        let bytes = o.encode();
        assert_eq!(bytes.len(), 716);
        // Header, stamp, "map" and "ego_vehicle" with their NULs, then the
        // position, 8-aligned at 32 after the encapsulation header, without
        // padding. Taken from rosbags 0.11.9's output.
        let golden = "000100000100000002000000040000006d6170000c00000065676f5f76656869636c650000000000";
        let hex: String = bytes[..40].iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, golden);
        assert_eq!(bytes[36..44], 1.0_f64.to_le_bytes());
        assert_eq!(odometry().encode().len(), 716);
    }

    #[test]
    fn messages_round_trip() {
        round_trip(&odometry());
        round_trip(&objects());
        round_trip(&ObjectArray::default());
        round_trip(&control());
        round_trip(&drive());
        round_trip(&AckermannDriveStamped { header: header(4, "base_link"), drive: drive() });
        let mut o = odometry();
        o.header.frame_id = "wörld \0 with NUL".into();
        round_trip(&o);
        assert_eq!(drive().encode().len(), 4 + 5 * 4);
        assert_eq!(control().encode().len(), 41);
    }

    #[test]
    fn type_names() {
        assert_eq!(Odometry::TYPE_NAME, "nav_msgs/msg/Odometry");
        assert_eq!(Odometry::DDS_TYPE_NAME, "nav_msgs::msg::dds_::Odometry_");
        assert_eq!(ObjectArray::DDS_TYPE_NAME, "derived_object_msgs::msg::dds_::ObjectArray_");
        assert_eq!(CarlaEgoVehicleControl::TYPE_NAME, "carla_msgs/msg/CarlaEgoVehicleControl");
        assert_eq!(AckermannDriveStamped::TYPE_NAME, "ackermann_msgs/msg/AckermannDriveStamped");
    }

    #[test]
    fn every_truncation_is_an_error() {
        for (bytes, decodes) in samples() {
            assert!(decodes(&bytes));
            for k in 0..bytes.len() {
                assert!(!decodes(&bytes[..k]), "prefix of {k} of {} decoded", bytes.len());
            }
        }
        assert_eq!(AckermannDrive::decode(&[0, 1]), Err(CdrError::Truncated { offset: 0, needed: 4 }));
        let bytes = drive().encode();
        assert_eq!(AckermannDrive::decode(&bytes[..22]), Err(CdrError::Truncated { offset: 20, needed: 4 }));
    }

    #[test]
    fn header_must_be_cdr_little_endian() {
        let mut bytes = drive().encode();
        for header in [[0, 0, 0, 0], [0, 1, 0, 4], [0, 1, 1, 0], [1, 1, 0, 0], [0, 2, 0, 0], [0, 3, 0, 0]] {
            bytes[..4].copy_from_slice(&header);
            assert_eq!(AckermannDrive::decode(&bytes), Err(CdrError::BadHeader { found: header }));
        }
        // Announced padding (XTypes): the options' last byte.
        bytes[..4].copy_from_slice(&[0, 1, 0, 3]);
        assert_eq!(AckermannDrive::decode(&bytes), Ok(drive()));
    }

    #[test]
    fn only_alignment_padding_may_follow() {
        let bytes = control().encode();
        assert_eq!(bytes.len() % 4, 1, "ends off a 4-byte boundary");
        let with = |tail: &[u8]| CarlaEgoVehicleControl::decode(&[&bytes[..], tail].concat());
        assert_eq!(with(&[0, 0, 0]), Ok(control()));
        for tail in [&[0][..], &[0, 0], &[0, 0, 1], &[0, 0, 0, 0], &[0, 0, 0, 0, 0, 0, 0]] {
            assert_eq!(with(tail), Err(CdrError::TrailingBytes { offset: 41, len: tail.len() }), "{tail:?}");
        }
        let aligned = drive().encode();
        let mut longer = aligned.clone();
        longer.extend([0; 4]);
        assert_eq!(AckermannDrive::decode(&longer), Err(CdrError::TrailingBytes { offset: 24, len: 4 }));
        longer.truncate(25);
        assert_eq!(AckermannDrive::decode(&longer).unwrap_err().code(), "trailing_bytes");
    }

    #[test]
    fn bools_are_zero_or_one() {
        let mut bytes = control().encode();
        // hand_brake follows the three floats at 20..32.
        assert_eq!(bytes[32], 0);
        bytes[32] = 2;
        assert_eq!(CarlaEgoVehicleControl::decode(&bytes), Err(CdrError::BadBool { offset: 32, value: 2 }));
    }

    #[test]
    fn strings_are_nul_terminated_utf8() {
        let mut o = odometry();
        o.header.frame_id = "ab".into();
        let good = o.encode();
        // The frame id's length is at 12, its bytes at 16.
        assert_eq!(good[12..19], [3, 0, 0, 0, b'a', b'b', 0]);
        let bad = |at: usize, value: u8| {
            let mut b = good.clone();
            b[at] = value;
            Odometry::decode(&b)
        };
        assert_eq!(bad(18, b'c'), Err(CdrError::BadString { offset: 12 }));
        assert_eq!(bad(16, 0xff), Err(CdrError::BadString { offset: 12 }));
        assert!(bad(12, 0).is_err());
        // A zero length (no room for the NUL).
        let empty = [&good[..12], &[0, 0, 0, 0], &good[16..]].concat();
        assert!(Odometry::decode(&empty).is_err());
        let mut zero_len = ObjectArray::default().encode();
        zero_len[12] = 0;
        assert_eq!(ObjectArray::decode(&zero_len), Err(CdrError::BadString { offset: 12 }));
    }

    #[test]
    fn box_dimensions_are_bounded() {
        let mut a = objects();
        a.objects[1].shape.dimensions.push(1.0);
        let bytes = a.encode();
        assert!(matches!(ObjectArray::decode(&bytes), Err(CdrError::TooLong { len: 4, max: 3, .. })));
    }

    #[test]
    fn forged_counts_do_not_allocate() {
        let mut bytes = ObjectArray::default().encode();
        // The object count follows "" (length at 12, NUL at 16), aligned to 20.
        assert_eq!(bytes.len(), 24);
        bytes[20..24].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(ObjectArray::decode(&bytes), Err(CdrError::Truncated { offset: 20, .. })));
        let mut s = ObjectArray::default().encode();
        s[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(ObjectArray::decode(&s), Err(CdrError::Truncated { offset: 12, .. })));
    }

    #[test]
    fn size_cap() {
        let mut a = ObjectArray::default();
        a.header.frame_id = "x".repeat(MAX_MESSAGE_BYTES);
        let bytes = a.encode();
        assert_eq!(ObjectArray::decode(&bytes), Err(CdrError::TooLarge { len: bytes.len(), max: MAX_MESSAGE_BYTES }));
    }

    #[test]
    fn error_codes_are_distinct_identifiers() {
        let errors = [
            CdrError::TooLarge { len: 0, max: 0 },
            CdrError::BadHeader { found: [0; 4] },
            CdrError::Truncated { offset: 0, needed: 0 },
            CdrError::TrailingBytes { offset: 0, len: 0 },
            CdrError::BadBool { offset: 0, value: 0 },
            CdrError::BadString { offset: 0 },
            CdrError::TooLong { offset: 0, len: 0, max: 0 },
        ];
        let mut codes: Vec<_> = errors.iter().map(CdrError::code).collect();
        assert!(codes.iter().all(|c| crate::validate::is_identifier(c)));
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), errors.len());
    }

    // -----------------------------------------------------------------------
    // Conversions
    // -----------------------------------------------------------------------

    #[test]
    fn odometry_to_ego() {
        let ego = EgoState::try_from(&odometry()).unwrap();
        assert_eq!(ego.stamp_ns, 12_250_000_000);
        assert_eq!((ego.pose.x, ego.pose.y), (12.5, -3.25));
        assert!((ego.pose.yaw - 0.3).abs() < 1e-15, "{}", ego.pose.yaw);
        assert_eq!((ego.speed, ego.yaw_rate, ego.accel, ego.steer_angle), (17.0, 0.05, 0.0, 0.0));
        // A pitched vehicle keeps its heading.
        let mut o = odometry();
        let (half_yaw, half_pitch) = (0.15_f64, 0.05_f64);
        o.pose.pose.orientation = Quaternion {
            x: -half_yaw.sin() * half_pitch.sin(),
            y: half_yaw.cos() * half_pitch.sin(),
            z: half_yaw.sin() * half_pitch.cos(),
            w: half_yaw.cos() * half_pitch.cos(),
        };
        assert!((EgoState::try_from(&o).unwrap().pose.yaw - 0.3).abs() < 1e-12);
    }

    #[test]
    fn odometry_errors_name_the_field() {
        let err = |o: &Odometry| EgoState::try_from(o).unwrap_err();
        let mut o = odometry();
        o.header.stamp.sec = -1;
        assert_eq!(err(&o).field, "header.stamp.sec");
        let mut o = odometry();
        o.header.stamp.nanosec = 1_000_000_000;
        assert_eq!(err(&o).field, "header.stamp.nanosec");
        let mut o = odometry();
        o.pose.pose.orientation = Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 };
        assert_eq!(err(&o).field, "pose.pose.orientation");
        o.pose.pose.orientation.w = f64::NAN;
        assert_eq!(err(&o).reason, Reason::NotFinite);
        let mut o = odometry();
        o.twist.twist.linear.x = 200.0;
        assert_eq!(err(&o).field, "speed");
        let mut o = odometry();
        o.pose.pose.position.y = f64::INFINITY;
        assert_eq!(err(&o).field, "pose.y");
    }

    #[test]
    fn objects_to_obstacles() {
        let list = ObstacleList::try_from(&objects()).unwrap();
        assert_eq!(list.stamp_ns, 12_250_000_000);
        assert_eq!(list.obstacles.len(), 2);
        let o = &list.obstacles[1];
        assert_eq!((o.id, o.stamp_ns, o.pose.x, o.pose.y), (9, 12_250_000_000, 55.0, 3.5));
        assert!((o.pose.yaw + 0.1).abs() < 1e-15);
        assert_eq!(o.velocity, Vec2::new(8.0, -0.5));
        assert_eq!(o.footprint, Footprint::Box { length: 4.5, width: 1.9 });
        assert_eq!(ObstacleList::try_from(&ObjectArray::default()).unwrap().obstacles, []);
    }

    #[test]
    fn unconvertible_objects_fail_the_list() {
        let err = |a: &ObjectArray| ObstacleList::try_from(a).unwrap_err();
        let mut a = objects();
        a.objects[1].shape.r#type = 3;
        let e = err(&a);
        assert_eq!((e.field.as_str(), e.reason.code()), ("objects[1].shape.type", "out_of_range"));
        let mut a = objects();
        a.objects[0].shape.dimensions.truncate(2);
        assert_eq!(err(&a).field, "objects[0].shape.dimensions");
        let mut a = objects();
        a.objects[1].header.stamp.sec = -5;
        assert_eq!(err(&a).field, "objects[1].header.stamp.sec");
        let mut a = objects();
        a.objects[1].pose.orientation.w = 2.0;
        assert_eq!(err(&a).field, "objects[1].pose.orientation");
        let mut a = objects();
        a.objects[1].shape.dimensions[1] = 0.0;
        assert_eq!(err(&a).field, "obstacles[1].footprint.width");
        let mut a = objects();
        a.objects[1].id = 7;
        assert_eq!((err(&a).field.as_str(), err(&a).reason), ("obstacles[1].id", Reason::Duplicate));
        let mut a = objects();
        a.objects = (0..=MAX_OBSTACLES as u32).map(|id| object(id, 10.0)).collect();
        assert_eq!(err(&a).field, "objects");
        a.objects.pop();
        assert_eq!(ObstacleList::try_from(&a).unwrap().obstacles.len(), MAX_OBSTACLES);
    }

    #[test]
    fn control_to_carla_negates_steer() {
        let c = ControlCommand { stamp_ns: 3_000_000_007, throttle: 0.3, steer: 0.25, brake: 0.1 };
        let carla = CarlaEgoVehicleControl::try_from(&c).unwrap();
        assert_eq!(carla.header, Header { stamp: Time { sec: 3, nanosec: 7 }, frame_id: String::new() });
        assert_eq!((carla.throttle, carla.steer, carla.brake), (0.3, -0.25, 0.1));
        assert_eq!((carla.hand_brake, carla.reverse, carla.gear, carla.manual_gear_shift), (false, false, 0, false));
        let straight = CarlaEgoVehicleControl::try_from(&ControlCommand::coast(0)).unwrap();
        assert_eq!(straight.steer.to_bits(), 0, "no negative zero");
        let e = CarlaEgoVehicleControl::try_from(&ControlCommand { throttle: 1.5, ..c }).unwrap_err();
        assert_eq!(e.field, "throttle");
        // From 2038 on, ROS time has no seconds left.
        let late = ControlCommand::coast(u64::from(i32::MAX.unsigned_abs() + 1) * 1_000_000_000);
        assert_eq!(CarlaEgoVehicleControl::try_from(&late).unwrap_err().field, "stamp_ns");
        let last = ControlCommand::coast(u64::from(i32::MAX.unsigned_abs() + 1) * 1_000_000_000 - 1);
        let h = CarlaEgoVehicleControl::try_from(&last).unwrap().header;
        assert_eq!(h.stamp, Time { sec: i32::MAX, nanosec: 999_999_999 });
    }

    #[test]
    fn ackermann_to_ros() {
        let a = tu::ackermann();
        let d = AckermannDrive::try_from(&a).unwrap();
        assert_eq!(d.steering_angle, a.steering_angle as f32);
        assert_eq!(d.steering_angle_velocity, a.steering_angle_velocity as f32);
        assert_eq!((d.speed, d.acceleration, d.jerk), (a.speed as f32, a.acceleration as f32, a.jerk as f32));
        let s = AckermannDriveStamped::try_from(&a).unwrap();
        assert_eq!((s.drive, s.header.stamp.nanos()), (d, Some(a.stamp_ns)));
        let bad = AckermannCommand { speed: -151.0, ..a };
        assert_eq!(AckermannDrive::try_from(&bad).unwrap_err().field, "speed");
        assert_eq!(AckermannDriveStamped::try_from(&bad).unwrap_err().field, "speed");
    }

    #[test]
    fn times() {
        assert_eq!(Time::from_nanos(1_500_000_001), Some(Time { sec: 1, nanosec: 500_000_001 }));
        assert_eq!(Time { sec: 1, nanosec: 500_000_001 }.nanos(), Some(1_500_000_001));
        assert_eq!(Time { sec: -1, nanosec: 0 }.nanos(), None);
        assert_eq!(Time { sec: 0, nanosec: 1_000_000_000 }.nanos(), None);
        assert_eq!(Time::from_nanos(u64::MAX), None);
        assert_eq!(
            Time { sec: i32::MAX, nanosec: 999_999_999 }.nanos().and_then(Time::from_nanos).map(|t| t.sec),
            Some(i32::MAX)
        );
    }

    // -----------------------------------------------------------------------
    // Keys and attachments
    // -----------------------------------------------------------------------

    #[test]
    fn keys() {
        let t = CarlaTopic::Odometry;
        assert_eq!(t.ros_name("ego_vehicle").unwrap(), "/carla/ego_vehicle/odometry");
        let keys: Vec<_> = CarlaTopic::ALL.iter().map(|t| t.ros2dds_key("hero").unwrap()).collect();
        assert_eq!(
            keys,
            ["carla/hero/odometry", "carla/hero/objects", "carla/hero/vehicle_control_cmd", "carla/hero/ackermann_cmd"]
        );
        assert_eq!(
            CarlaTopic::VehicleControlCmd.rmw_zenoh_key(0, "ego_vehicle", &TypeHash::NotSupported).unwrap(),
            "0/carla/ego_vehicle/vehicle_control_cmd/carla_msgs::msg::dds_::CarlaEgoVehicleControl_/TypeHashNotSupported"
        );
        let mut hash = [0; 32];
        hash[0] = 0xab;
        hash[31] = 0x01;
        let key = CarlaTopic::AckermannCmd.rmw_zenoh_key(42, "ego", &TypeHash::Rihs01(hash)).unwrap();
        let expected = format!(
            "42/carla/ego/ackermann_cmd/ackermann_msgs::msg::dds_::AckermannDrive_/RIHS01_ab{}01",
            "0".repeat(60)
        );
        assert_eq!(key, expected);
        assert_eq!(CarlaTopic::Objects.to_string(), "objects");
        assert_eq!(CarlaTopic::Objects.dds_type_name(), ObjectArray::DDS_TYPE_NAME);
        for bad in ["", "ego-vehicle", "ego/vehicle", "1ego", "ego*", "é", &"a".repeat(MAX_ID_LEN + 1)] {
            assert!(t.ros2dds_key(bad).is_err(), "{bad:?}");
            assert!(t.rmw_zenoh_key(0, bad, &TypeHash::NotSupported).is_err(), "{bad:?}");
            assert!(t.ros_name(bad).is_err(), "{bad:?}");
        }
        assert!(t.ros2dds_key("_ego_2").is_ok());
        let e = t.ros2dds_key(&"é".repeat(100)).unwrap_err();
        assert_eq!(e.role.chars().count(), MAX_ID_LEN);
    }

    #[test]
    fn attachments() {
        let a =
            RmwAttachment { sequence_number: 5, source_timestamp_ns: -2, source_gid: std::array::from_fn(|i| i as u8) };
        let bytes = a.encode();
        let mut expected = vec![5, 0, 0, 0, 0, 0, 0, 0, 0xfe, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 16];
        expected.extend(0..16);
        assert_eq!(bytes[..], expected[..]);
        assert_eq!(RmwAttachment::decode(&bytes), Ok(a));
        assert_eq!(RmwAttachment::decode(&bytes[..32]), Err(AttachmentError::WrongLength { len: 32 }));
        assert_eq!(RmwAttachment::decode(&[0; 34]), Err(AttachmentError::WrongLength { len: 34 }));
        let mut bad = bytes;
        bad[16] = 15;
        assert_eq!(RmwAttachment::decode(&bad), Err(AttachmentError::BadGidLength { found: 15 }));
    }

    // -----------------------------------------------------------------------
    // Properties
    // -----------------------------------------------------------------------

    /// A wrapped angle difference.
    fn angle_gap(a: f64, b: f64) -> f64 {
        let d = (a - b).rem_euclid(2.0 * PI);
        d.min(2.0 * PI - d)
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
            decode_all(&bytes);
            decode_all(&[&ENCAPSULATION[..], &bytes].concat());
        }

        #[test]
        fn mutated_encodings_never_panic(
            bytes in crate::fuzz::mutated(samples().into_iter().map(|(bytes, _)| bytes).collect()),
        ) {
            decode_all(&bytes);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2048))]

        #[test]
        fn ego_survives_odometry(ego in tu::arb_ego()) {
            let mut o = odometry();
            o.header.stamp = Time::from_nanos(ego.stamp_ns).unwrap_or_default();
            o.pose.pose.position = Point { x: ego.pose.x, y: ego.pose.y, z: 0.0 };
            o.pose.pose.orientation = Quaternion::from_yaw(ego.pose.yaw);
            o.twist.twist.linear.x = ego.speed;
            o.twist.twist.angular.z = ego.yaw_rate;
            let back = EgoState::try_from(&Odometry::decode(&o.encode()).unwrap()).unwrap();
            prop_assert_eq!(Some(back.stamp_ns), o.header.stamp.nanos());
            prop_assert_eq!((back.pose.x, back.pose.y, back.speed, back.yaw_rate), (ego.pose.x, ego.pose.y, ego.speed, ego.yaw_rate));
            prop_assert!(angle_gap(back.pose.yaw, ego.pose.yaw) < 1e-9, "{} vs {}", back.pose.yaw, ego.pose.yaw);
        }

        #[test]
        fn valid_commands_convert(c in tu::arb_control(), a in tu::arb_ackermann()) {
            let c = ControlCommand { stamp_ns: c.stamp_ns % 2_000_000_000_000_000_000, ..c };
            let carla = CarlaEgoVehicleControl::try_from(&c).unwrap();
            prop_assert_eq!(CarlaEgoVehicleControl::decode(&carla.encode()), Ok(carla.clone()));
            prop_assert_eq!(carla.steer, -(c.steer as f32));
            prop_assert_eq!(carla.header.stamp.nanos(), Some(c.stamp_ns));
            let d = AckermannDrive::try_from(&a).unwrap();
            prop_assert_eq!(AckermannDrive::decode(&d.encode()), Ok(d));
        }
    }
}
