"""REP-2011 type hashes (RIHS01), computed from rosbags' message definitions.

rmw_zenoh puts the type hash into every data key and liveliness token: a subscriber only hears a publisher
whose definition hashes the same. The rules are rosidl's (``rosidl_generator_type_description``):

* each type is described by its name (``pkg/msg/Name``) and its fields in order, constants left out; a field
  is ``{name, type: {type_id, capacity, string_capacity, nested_type_name}}`` (the default value is dropped
  before hashing);
* the description of a type is ``{"type_description": <the type>, "referenced_type_descriptions": <every
  type it reaches through nested fields, sorted by name>}``;
* the hash is SHA-256 over that JSON written with ``", "`` and ``": "`` separators, keys in that order,
  ASCII only; the string is ``RIHS01_`` + 64 hex digits.

Field types are those of the IDL the ``.msg`` file is converted to first (rosidl_adapter): ``byte`` is an
octet, ``char`` is a ``uint8``, ``float32``/``float64`` are ``float``/``double``. An array ``T[N]`` adds 48 to
T's id (capacity N), a bounded sequence ``T[<=N]`` 96 (capacity N), an unbounded ``T[]`` 144.

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from typing import Any

__all__ = ["KNOWN_HASHES", "type_description", "type_hash", "typestore"]

#: The hashes ROS 2 Jazzy, Kilted and Rolling compute for the types amrbridge speaks (issue 12; the String
#: one is the example in rmw_zenoh's design doc). tests/test_ros2_type_hash.py checks ours against these.
KNOWN_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
}

# type_description_interfaces/msg/FieldType ids of the IDL types each .msg base type becomes
_BASE_IDS = {
    "int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
    "float32": 10, "float64": 11, "bool": 15, "byte": 16, "string": 17, "wstring": 18,
}
_NESTED = 1
_BOUNDED_STRING = {"string": 21, "wstring": 22}
_ARRAY, _BOUNDED_SEQUENCE, _UNBOUNDED_SEQUENCE = 48, 96, 144
# rosidl gives an empty structure this one member (definition.EMPTY_STRUCTURE_REQUIRED_MEMBER_NAME)
_EMPTY_MEMBER = ("structure_needs_at_least_one_member", "uint8")

# rosbags' Nodetype values (rosbags.typesys.base.Nodetype): plain ints keep this module free of its internals
_BASE, _NAME, _ARRAY_NODE, _SEQUENCE_NODE = 1, 2, 3, 4


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy typestore (its message definitions are Kilted's and Rolling's for our types)."""
    from rosbags.typesys import Stores, get_typestore  # ~0.2 s to import

    return get_typestore(Stores.ROS2_JAZZY)


def _field_type(node: tuple[Any, Any]) -> dict[str, Any]:
    kind, args = int(node[0]), node[1]
    offset, capacity = 0, 0
    if kind in (_ARRAY_NODE, _SEQUENCE_NODE):  # args: ((element kind, element args), count)
        (element, count), outer = args, kind
        kind, args = int(element[0]), element[1]
        if outer == _ARRAY_NODE:
            offset, capacity = _ARRAY, count
        elif count:
            offset, capacity = _BOUNDED_SEQUENCE, count
        else:
            offset = _UNBOUNDED_SEQUENCE
    if kind == _NAME:
        return {"type_id": _NESTED + offset, "capacity": capacity, "string_capacity": 0, "nested_type_name": args}
    if kind != _BASE:  # pragma: no cover - rosbags has no other kinds of field
        raise ValueError(f"unknown field node {node!r}")
    name, string_capacity = args
    type_id = _BOUNDED_STRING[name] if string_capacity else _BASE_IDS[name]
    return {"type_id": type_id + offset, "capacity": capacity, "string_capacity": string_capacity,
            "nested_type_name": ""}


def _individual(name: str, store: Any) -> dict[str, Any]:
    _consts, fields = store.fielddefs[name]
    if not fields:
        fields = [(_EMPTY_MEMBER[0], (_BASE, (_EMPTY_MEMBER[1], 0)))]
    return {"type_name": name,
            "fields": [{"name": fname, "type": _field_type(node)} for fname, node in fields]}


def type_description(name: str, store: Any = None) -> dict[str, Any]:
    """The hashed form of ``name``'s type description (fields without default values), as rosidl builds it.

    Raises:
        KeyError: ``name`` (or a type it refers to) is not in the typestore.
    """
    store = store if store is not None else typestore()
    top = _individual(name, store)
    seen: dict[str, dict[str, Any]] = {}
    pending = [f["type"]["nested_type_name"] for f in top["fields"] if f["type"]["nested_type_name"]]
    while pending:
        ref = pending.pop()
        if ref in seen:
            continue
        seen[ref] = desc = _individual(ref, store)
        pending.extend(f["type"]["nested_type_name"] for f in desc["fields"] if f["type"]["nested_type_name"])
    return {"type_description": top, "referenced_type_descriptions": [seen[k] for k in sorted(seen)]}


@lru_cache(maxsize=64)
def _cached_hash(name: str) -> str:
    return _hash(type_description(name))


def _hash(description: dict[str, Any]) -> str:
    text = json.dumps(description, ensure_ascii=True, allow_nan=False, indent=None, separators=(", ", ": "),
                      sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def type_hash(name: str, store: Any = None) -> str:
    """``RIHS01_<sha256>`` of message type ``name`` (e.g. ``nav_msgs/msg/Odometry``) from ``store``'s
    definitions (default: rosbags' Jazzy store, cached).

    Raises:
        KeyError: the type is not in the typestore.
    """
    if store is None:
        return _cached_hash(name)
    return _hash(type_description(name, store))
