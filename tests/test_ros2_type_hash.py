"""REP-2011 type hashes: ours against the published values, a hand-written description, rosbags' own hashing
over its whole Jazzy store, and ros2_pyterfaces (pyzeros' independent implementation)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import pytest
from ros2_pyterfaces.cyclone import all_msgs, idl

from amrbridge.ros2.type_hash import KNOWN_HASHES, type_description, type_hash, typestore

# The values (ROS 2 Jazzy / Kilted / Rolling) and rmw_zenoh's design-doc example, written out again
# here so that a typo in KNOWN_HASHES cannot pass.
PUBLISHED = {
    "std_msgs/msg/String": "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "nav_msgs/msg/Odometry": "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Twist": "9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped": "5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "tf2_msgs/msg/TFMessage": "e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs/msg/JointState": "a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
}


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_computed_hash_is_the_published_one(name):
    assert type_hash(name) == "RIHS01_" + PUBLISHED[name]
    assert KNOWN_HASHES[name] == "RIHS01_" + PUBLISHED[name]


def test_string_hash_from_a_hand_written_description():
    """rosidl's rules applied by hand to `string data` (FieldType 17 = FIELD_TYPE_STRING): the JSON text, byte
    for byte, whose SHA-256 rmw_zenoh's design doc shows."""
    text = ('{"type_description": {"type_name": "std_msgs/msg/String", "fields": [{"name": "data", "type": '
            '{"type_id": 17, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}]}, '
            '"referenced_type_descriptions": []}')
    assert "RIHS01_" + hashlib.sha256(text.encode()).hexdigest() == "RIHS01_" + PUBLISHED["std_msgs/msg/String"]
    assert json.loads(text) == type_description("std_msgs/msg/String")


def test_description_of_a_nested_type():
    d = type_description("geometry_msgs/msg/TwistStamped")
    assert [f["name"] for f in d["type_description"]["fields"]] == ["header", "twist"]
    assert d["type_description"]["fields"][0]["type"] == {"type_id": 1, "capacity": 0, "string_capacity": 0,
                                                          "nested_type_name": "std_msgs/msg/Header"}
    # every type reached through the fields, once, sorted by name
    assert [r["type_name"] for r in d["referenced_type_descriptions"]] == [
        "builtin_interfaces/msg/Time", "geometry_msgs/msg/Twist", "geometry_msgs/msg/Vector3", "std_msgs/msg/Header"]


def test_field_type_ids_of_arrays_sequences_and_bounded_strings():
    fields = {f["name"]: f["type"] for f in type_description("sensor_msgs/msg/JointState")["type_description"]
              ["fields"]}
    assert fields["name"]["type_id"] == 17 + 144  # string[]: unbounded sequence
    assert fields["position"]["type_id"] == 11 + 144  # float64[]
    cov = {f["name"]: f["type"] for f in type_description("geometry_msgs/msg/PoseWithCovariance")
           ["type_description"]["fields"]}["covariance"]
    assert (cov["type_id"], cov["capacity"]) == (11 + 48, 36)  # float64[36]: array
    solid = {f["name"]: f["type"] for f in type_description("shape_msgs/msg/SolidPrimitive")["type_description"]
             ["fields"]}["dimensions"]
    assert (solid["type_id"], solid["capacity"]) == (11 + 96, 3)  # float64[<=3]: bounded sequence
    info = {f["name"]: f["type"] for f in type_description("rmw_dds_common/msg/NodeEntitiesInfo")
            ["type_description"]["fields"]}["node_name"]
    assert (info["type_id"], info["string_capacity"]) == (21, 256)  # string<=256
    empty = type_description("std_msgs/msg/Empty")["type_description"]["fields"]
    assert empty == [{"name": "structure_needs_at_least_one_member",
                      "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}]


def _has_char(name: str, store) -> bool:
    seen, todo = set(), [name]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen.add(n)
        for _fname, node in store.fielddefs[n][1]:
            kind, args = int(node[0]), node[1]
            if kind in (3, 4):
                kind, args = int(args[0][0]), args[0][1]
            if kind == 1 and args[0] == "char":
                return True
            if kind == 2:
                todo.append(args)
    return False


def test_every_type_in_the_jazzy_store_hashes_as_rosbags_hashes_it():
    """A second implementation over 160 definitions. rosbags (0.11) keeps `char` a type of its own; rosidl
    turns a .msg `char` into IDL `uint8` (rosidl_adapter's MSG_TYPE_TO_IDL), and independent implementations
    publish std_msgs/msg/Char as RIHS01_3ad2d04d… — so the few types with a `char` field are compared with
    that rule instead (next test)."""
    store = typestore()
    names = [n for n in store.fielddefs if not _has_char(n, store)]
    assert len(names) > 150
    assert [n for n in names if type_hash(n) != store.hash_rihs01(n)] == []


def test_char_is_hashed_as_uint8():
    char, uint8 = type_description("std_msgs/msg/Char"), type_description("std_msgs/msg/UInt8")
    uint8["type_description"]["type_name"] = "std_msgs/msg/Char"
    assert char == uint8  # `char data` and `uint8 data`: the same description but for the name
    assert type_hash("std_msgs/msg/Char") == \
        "RIHS01_3ad2d04dd29ba19d04b16659afa3ccaedd691914b02a64e82e252f2fa6a586a9"
    assert all_msgs.Char.hash_rihs01() == type_hash("std_msgs/msg/Char")  # ros2_pyterfaces agrees


@dataclass
class TFMessage(idl.IdlStruct, typename="tf2_msgs/msg/TFMessage"):
    transforms: idl.types.sequence[all_msgs.TransformStamped] = field(default_factory=list)


@pytest.mark.parametrize("cls", [all_msgs.String, all_msgs.Odometry, all_msgs.Twist, all_msgs.TwistStamped,
                                 all_msgs.JointState, TFMessage], ids=lambda c: c.get_type_name())
def test_ros2_pyterfaces_computes_the_same_hashes(cls):
    """ros2_pyterfaces builds descriptions from its own Python message classes, not from rosbags."""
    assert cls.hash_rihs01() == type_hash(cls.get_type_name()) == "RIHS01_" + PUBLISHED[cls.get_type_name()]


def test_unknown_type_is_a_key_error():
    with pytest.raises(KeyError):
        type_hash("no_msgs/msg/Nothing")
