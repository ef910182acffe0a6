//! The ROS 2 / CARLA codec of `lap_proto::ros` checked against an independent implementation, the Python
//! `rosbags` package with its ROS 2 Humble type store (`tests/python/ros_check.py`): our bytes read back there
//! with the field values we wrote, and its bytes for the same field values are ours byte for byte and decode
//! to the same message here.

use std::io::Write;
use std::process::{Command, Stdio};

use lap_proto::ros::{
    Accel, AckermannDrive, AckermannDriveStamped, CarlaEgoVehicleControl, Header, Object, ObjectArray, Odometry, Point,
    Point32, Polygon, Pose, PoseWithCovariance, Quaternion, RosMessage, SolidPrimitive, Time, Twist,
    TwistWithCovariance, Vector3,
};
use lap_proto::{AckermannCommand, ControlCommand};
use serde_json::{Value, json};

use crate::python::{python, workspace};

/// The field values of a message as `ros_check.py` reports them: objects keyed by the `.msg` field names,
/// `float32` widened exactly to `f64`.
trait Fields {
    fn fields(&self) -> Value;
}

macro_rules! primitive_fields {
    ($($t:ty),*) => {$(
        impl Fields for $t {
            fn fields(&self) -> Value {
                json!(self)
            }
        }
    )*};
}

primitive_fields!(bool, u8, u32, i32, f64, String);

impl Fields for f32 {
    fn fields(&self) -> Value {
        json!(f64::from(*self))
    }
}

impl<T: Fields> Fields for Vec<T> {
    fn fields(&self) -> Value {
        Value::Array(self.iter().map(Fields::fields).collect())
    }
}

impl<T: Fields, const N: usize> Fields for [T; N] {
    fn fields(&self) -> Value {
        Value::Array(self.iter().map(Fields::fields).collect())
    }
}

macro_rules! message_fields {
    ($($name:ident { $($field:ident),+ })*) => {$(
        impl Fields for $name {
            fn fields(&self) -> Value {
                json!({ $(stringify!($field): self.$field.fields()),+ })
            }
        }
    )*};
}

message_fields! {
    Time { sec, nanosec }
    Header { stamp, frame_id }
    Point { x, y, z }
    Point32 { x, y, z }
    Vector3 { x, y, z }
    Quaternion { x, y, z, w }
    Pose { position, orientation }
    PoseWithCovariance { pose, covariance }
    Twist { linear, angular }
    TwistWithCovariance { twist, covariance }
    Accel { linear, angular }
    Polygon { points }
    Odometry { header, child_frame_id, pose, twist }
    Object {
        header, id, detection_level, object_classified, pose, twist, accel, polygon, shape, classification,
        classification_certainty, classification_age
    }
    ObjectArray { header, objects }
    CarlaEgoVehicleControl { header, throttle, steer, brake, hand_brake, reverse, gear, manual_gear_shift }
    AckermannDrive { steering_angle, steering_angle_velocity, speed, acceleration, jerk }
    AckermannDriveStamped { header, drive }
}

impl Fields for SolidPrimitive {
    fn fields(&self) -> Value {
        json!({ "type": self.r#type, "dimensions": self.dimensions.fields(), "polygon": self.polygon.fields() })
    }
}

/// One sample message: its type name, bytes and field values, and our decoder's field values for bytes.
struct Sample {
    type_name: &'static str,
    bytes: Vec<u8>,
    fields: Value,
    decode: fn(&[u8]) -> Result<Value, String>,
}

fn decoded_fields<M: RosMessage + Fields>(bytes: &[u8]) -> Result<Value, String> {
    M::decode(bytes).map(|m| m.fields()).map_err(|e| e.to_string())
}

fn sample<M: RosMessage + Fields>(m: M) -> Sample {
    Sample { type_name: M::TYPE_NAME, bytes: m.encode(), fields: m.fields(), decode: decoded_fields::<M> }
}

fn header(sec: i32, nanosec: u32, frame_id: &str) -> Header {
    Header { stamp: Time { sec, nanosec }, frame_id: frame_id.into() }
}

fn v3(x: f64, y: f64, z: f64) -> Vector3 {
    Vector3 { x, y, z }
}

/// The CARLA bridge's odometry: `map` and the role as frames (716 bytes).
fn odometry() -> Odometry {
    Odometry {
        header: header(1_234, 550_000_000, "map"),
        child_frame_id: "ego_vehicle".into(),
        pose: PoseWithCovariance {
            pose: Pose { position: Point { x: 101.25, y: -42.125, z: 0.3 }, orientation: Quaternion::from_yaw(2.9) },
            covariance: std::array::from_fn(|i| if i % 7 == 0 { 0.01 } else { 1e-300 * i as f64 }),
        },
        twist: TwistWithCovariance {
            twist: Twist { linear: v3(17.5, -0.0, 0.1), angular: v3(0.0, 0.001, -0.35) },
            covariance: std::array::from_fn(|i| -(i as f64) / 3.0),
        },
    }
}

fn object(id: u32, points: usize, shape: SolidPrimitive) -> Object {
    Object {
        header: header(1_234, 550_000_000, "map"),
        id,
        detection_level: 1,
        object_classified: id.is_multiple_of(2),
        pose: Pose {
            position: Point { x: 130.0 + f64::from(id), y: -41.5, z: 0.0 },
            orientation: Quaternion::from_yaw(-0.2 * f64::from(id)),
        },
        twist: Twist { linear: v3(12.0, 0.25, 0.0), angular: v3(0.0, 0.0, 0.02) },
        accel: Accel { linear: v3(-1.5, 0.0, 0.0), angular: v3(0.0, 0.0, 0.0) },
        polygon: Polygon {
            points: (0..points).map(|k| Point32 { x: k as f32 * 0.1, y: -(k as f32), z: 1e-30 }).collect(),
        },
        shape,
        classification: 6,
        classification_certainty: 255,
        classification_age: u32::MAX - id,
    }
}

/// Objects with odd alignments: outlines of 0, 1 and 3 points, a box, a sphere (one dimension), a prism with
/// Humble's polygon, and an id near `u32::MAX`.
fn objects() -> ObjectArray {
    let prism = SolidPrimitive {
        r#type: 5,
        dimensions: vec![2.0],
        polygon: Polygon { points: vec![Point32 { x: 1.0, y: 0.0, z: 0.0 }, Point32 { x: 0.0, y: 1.0, z: 0.0 }] },
    };
    let sphere = SolidPrimitive { r#type: 2, dimensions: vec![0.4], polygon: Polygon::default() };
    ObjectArray {
        header: header(1_234, 550_000_000, "wörld"),
        objects: vec![
            object(7, 0, SolidPrimitive::cuboid(4.79, 2.16, 1.49)),
            object(8, 1, sphere),
            object(u32::MAX - 1, 3, prism),
        ],
    }
}

fn control() -> CarlaEgoVehicleControl {
    let ours = ControlCommand { stamp_ns: 1_234_550_000_000, throttle: 0.35, steer: 0.2, brake: 0.0 };
    CarlaEgoVehicleControl::try_from(&ours).expect("a valid command")
}

fn ackermann() -> AckermannCommand {
    AckermannCommand {
        stamp_ns: 1_234_550_000_001,
        steering_angle: -0.15,
        steering_angle_velocity: 0.0,
        speed: 13.9,
        acceleration: -2.5,
        jerk: 0.1,
    }
}

fn samples() -> Vec<Sample> {
    let mut manual = control();
    (manual.hand_brake, manual.reverse, manual.gear, manual.manual_gear_shift) = (true, true, -1, true);
    manual.header = header(i32::MIN, 999_999_999, "");
    let drive = AckermannDrive::try_from(&ackermann()).expect("a valid command");
    let mut stamped = AckermannDriveStamped::try_from(&ackermann()).expect("a valid command");
    stamped.header.frame_id = "ego_vehicle/base_link".into();
    vec![
        sample(odometry()),
        sample(objects()),
        sample(ObjectArray::default()),
        sample(control()),
        sample(manual),
        sample(drive),
        sample(stamped),
    ]
}

/// Runs `ros_check.py` on `request`; panics with its stderr if it fails.
fn rosbags(request: &Value) -> Value {
    let mut child = Command::new(python())
        .arg(workspace().join("tests/python/ros_check.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python starts");
    child.stdin.take().expect("stdin").write_all(request.to_string().as_bytes()).expect("request written");
    let out = child.wait_with_output().expect("python ends");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).expect("a JSON report");
    assert_eq!(report["rosbags"], "0.11.9", "the pinned checker");
    report
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect()
}

#[test]
fn our_bytes_read_back_in_rosbags_with_our_field_values() {
    let samples = samples();
    let request: Vec<Value> = samples.iter().map(|s| json!({ "type": s.type_name, "hex": hex(&s.bytes) })).collect();
    let report = rosbags(&json!({ "decode": request }));
    let decoded = report["decoded"].as_array().expect("decoded");
    assert_eq!(decoded.len(), samples.len());
    for (s, d) in samples.iter().zip(decoded) {
        assert_eq!(d, &s.fields, "{}", s.type_name);
    }
    // The conversions' values, as CARLA will read them: steer negated (CARLA's is positive to the right),
    // f32 on the wire, the stamp split into seconds and nanoseconds.
    let control = &decoded[3];
    assert_eq!(control["steer"].as_f64(), Some(f64::from(-0.2_f32)));
    assert_eq!(control["throttle"].as_f64(), Some(f64::from(0.35_f32)));
    assert_eq!(control["header"]["stamp"], json!({ "sec": 1_234, "nanosec": 550_000_000 }));
    assert_eq!((&control["hand_brake"], &control["reverse"]), (&json!(false), &json!(false)));
    let drive = &decoded[5];
    assert_eq!(drive["steering_angle"].as_f64(), Some(f64::from(-0.15_f32)));
    assert_eq!(drive["speed"].as_f64(), Some(f64::from(13.9_f32)));
    assert_eq!(decoded[6]["header"]["stamp"]["nanosec"], 550_000_001);
    assert_eq!(decoded[0]["child_frame_id"], "ego_vehicle");
}

#[test]
fn rosbags_bytes_are_ours_and_decode_to_the_same_messages() {
    let samples = samples();
    let request: Vec<Value> = samples.iter().map(|s| json!({ "type": s.type_name, "msg": s.fields })).collect();
    let report = rosbags(&json!({ "encode": request }));
    let encoded = report["encoded"].as_array().expect("encoded");
    assert_eq!(encoded.len(), samples.len());
    for (s, e) in samples.iter().zip(encoded) {
        let theirs = unhex(e.as_str().unwrap_or_else(|| panic!("{}: {e}", s.type_name)));
        assert_eq!(hex(&theirs), hex(&s.bytes), "{}", s.type_name);
        assert_eq!((s.decode)(&theirs), Ok(s.fields.clone()), "{}", s.type_name);
    }
    assert_eq!(unhex(encoded[0].as_str().expect("hex")).len(), 716, "the CARLA odometry");
}

#[test]
fn rosbags_agrees_on_truncation_and_padding() {
    // The checker is no rubber stamp: it refuses a truncated payload as we do, and both of us take the up to
    // three zero bytes DDS writers may pad a payload with.
    let truncated = odometry().encode()[..700].to_vec();
    let padded = [control().encode(), vec![0; 3]].concat();
    assert!(Odometry::decode(&truncated).is_err());
    assert_eq!(CarlaEgoVehicleControl::decode(&padded), Ok(control()));
    let request = json!({ "decode": [
        { "type": Odometry::TYPE_NAME, "hex": hex(&truncated) },
        { "type": CarlaEgoVehicleControl::TYPE_NAME, "hex": hex(&padded) },
    ] });
    let report = rosbags(&request);
    assert!(report["decoded"][0]["error"].is_string(), "{report}");
    assert_eq!(report["decoded"][1], control().fields());
}

/// planner-svc with CARLA's keys on: it reads the bridge's odometry and objects in CDR on
/// `carla/<role>/*`, answers on `carla/<role>/vehicle_control_cmd` and `ackermann_cmd` in CDR, and counts
/// CDR it cannot read.
#[test]
fn the_service_speaks_the_carla_bridge_keys() {
    use std::time::{Duration, Instant};

    use lap_proto::ros::CarlaTopic;
    use planner_svc::config::{CarlaConfig, ServiceConfig};

    use crate::timing::live::Running;

    let carla = CarlaConfig { role: "ego_vehicle".into(), ..CarlaConfig::default() };
    let running = Running::start(ServiceConfig { carla: carla.clone(), ..ServiceConfig::default() });
    let (runtime, session) = (&running.runtime, &running.session);
    let key = |topic| carla.key(topic).expect("valid role").expect("carla on");
    let (tx, rx) = std::sync::mpsc::channel::<(CarlaTopic, Vec<u8>)>();
    let _subscribers: Vec<_> = [CarlaTopic::VehicleControlCmd, CarlaTopic::AckermannCmd]
        .into_iter()
        .map(|topic| {
            let tx = tx.clone();
            runtime
                .block_on(async {
                    session
                        .declare_subscriber(key(topic))
                        .callback(move |sample| {
                            let _ = tx.send((topic, sample.payload().to_bytes().to_vec()));
                        })
                        .await
                })
                .expect("subscribes")
        })
        .collect();

    let (mut control, mut drive) = (None, None);
    let started = Instant::now();
    while control.is_none() || drive.is_none() {
        assert!(started.elapsed() < Duration::from_secs(10), "no CARLA command came back");
        runtime.block_on(async {
            session.put(key(CarlaTopic::Objects), objects().encode()).await.expect("put");
            session.put(key(CarlaTopic::Odometry), odometry().encode()).await.expect("put");
        });
        while let Ok((topic, bytes)) = rx.recv_timeout(Duration::from_millis(100)) {
            match topic {
                CarlaTopic::VehicleControlCmd => control = Some(CarlaEgoVehicleControl::decode(&bytes).expect("CDR")),
                _ => drive = Some(AckermannDrive::decode(&bytes).expect("CDR")),
            }
        }
    }
    let (control, drive) = (control.expect("control"), drive.expect("drive"));
    assert_eq!(control.header.stamp, odometry().header.stamp, "it answers the odometry's stamp");
    assert!((0.0..=1.0).contains(&control.throttle) && (0.0..=1.0).contains(&control.brake), "{control:?}");
    assert!(drive.speed > 0.0 && drive.steering_angle.is_finite(), "{drive:?}");

    runtime.block_on(async {
        for _ in 0..10 {
            session.put(key(CarlaTopic::Odometry), b"\x00\x01\x00\x00short".to_vec()).await.expect("put");
        }
        session.put(key(CarlaTopic::Objects), b"not cdr".to_vec()).await.expect("put");
    });
    std::thread::sleep(Duration::from_millis(500));
    let report = running.stop();
    assert!(report.rejected.get("cdr_truncated").copied().unwrap_or(0) >= 10, "{report:?}");
    assert!(report.rejected.get("cdr_bad_header").copied().unwrap_or(0) >= 1, "{report:?}");
}
