"""An independent check of lap_proto::ros: the Python `rosbags` package's CDR codec with its ROS 2 Humble
type store, plus the CARLA bridge's message types registered from their `.msg` definitions.

Input (stdin): one JSON object with `decode`, a list of {"type", "hex"} (payloads to deserialize), and
`encode`, a list of {"type", "msg"} (field values to serialize). Output (stdout): one JSON object with
`decoded` (each payload's field values, or {"error": ...}), `encoded` (each payload in hex, or
{"error": ...}) and the `rosbags` version. Field values are nested objects keyed by the `.msg` field
names; arrays and sequences are lists.
"""

import json
import sys
from importlib.metadata import version

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype

# The message definitions of the packages the Humble store lacks, as published upstream
# (carla-simulator/ros-bridge carla_msgs, ros-perception ackermann_msgs, astuff derived_object_msgs).
DEFINITIONS = {
    "carla_msgs/msg/CarlaEgoVehicleControl": """
std_msgs/Header header
float32 throttle
float32 steer
float32 brake
bool hand_brake
bool reverse
int32 gear
bool manual_gear_shift
""",
    "ackermann_msgs/msg/AckermannDrive": """
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
""",
    "ackermann_msgs/msg/AckermannDriveStamped": """
std_msgs/Header header
ackermann_msgs/AckermannDrive drive
""",
    "derived_object_msgs/msg/Object": """
std_msgs/Header header
uint32 id
uint8 detection_level
uint8 OBJECT_DETECTED=0
uint8 OBJECT_TRACKED=1
bool object_classified
geometry_msgs/Pose pose
geometry_msgs/Twist twist
geometry_msgs/Accel accel
geometry_msgs/Polygon polygon
shape_msgs/SolidPrimitive shape
uint8 classification
uint8 CLASSIFICATION_UNKNOWN=0
uint8 CLASSIFICATION_CAR=6
uint8 classification_certainty
uint32 classification_age
""",
    "derived_object_msgs/msg/ObjectArray": """
std_msgs/Header header
derived_object_msgs/Object[] objects
""",
}

NUMPY = {
    "bool": np.bool_,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def to_json(store, value):
    """A deserialized message as plain JSON values: its fields (not its constants)."""
    if hasattr(value, "__msgtype__"):
        _, defs = store.fielddefs[value.__msgtype__]
        return {name: to_json(store, getattr(value, name)) for name, _ in defs}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list):
        return [to_json(store, x) for x in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def from_json(store, typename, fields):
    """The message of type `typename` with the given field values."""
    _, defs = store.fielddefs[typename]
    values = {}
    for name, (kind, detail) in defs:
        values[name] = field_value(store, kind, detail, fields[name])
    missing = set(fields) - {name for name, _ in defs}
    if missing:
        raise ValueError(f"{typename} has no fields {sorted(missing)}")
    return store.types[typename](**values)


def field_value(store, kind, detail, value):
    if kind == Nodetype.BASE:
        base = detail[0]
        return value if base == "string" else NUMPY[base](value).item()
    if kind == Nodetype.NAME:
        return from_json(store, detail, value)
    # An array or a sequence: primitives as a numpy array, messages as a list.
    (element_kind, element), _bound = detail
    if element_kind == Nodetype.BASE and element[0] != "string":
        return np.array(value, dtype=NUMPY[element[0]])
    return [field_value(store, element_kind, element, v) for v in value]


def serialize(store, typename, fields):
    return bytes(store.serialize_cdr(from_json(store, typename, fields), typename)).hex()


def attempt(f):
    try:
        return f()
    except Exception as e:  # reported to the Rust side, which fails the test with it
        return {"error": f"{type(e).__name__}: {e}"}


def main():
    request = json.load(sys.stdin)
    store = typestore()
    decoded = [
        attempt(lambda item=item: to_json(store, store.deserialize_cdr(bytes.fromhex(item["hex"]), item["type"])))
        for item in request.get("decode", [])
    ]
    encoded = [
        attempt(lambda item=item: serialize(store, item["type"], item["msg"])) for item in request.get("encode", [])
    ]
    json.dump({"decoded": decoded, "encoded": encoded, "rosbags": version("rosbags")}, sys.stdout)


if __name__ == "__main__":
    main()
