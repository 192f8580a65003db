"""Wire formats: JSON out, ROS 2 CDR Odometry/Twist, cmd_vel and e-stop decoding."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from amrbridge.errors import ConfigError, ProtocolError
from amrbridge.messages import (
    CDR_BE_HEADER,
    CDR_LE_HEADER,
    CMD_VEL_MAX_BYTES,
    REASONS,
    TWIST_CDR_SIZE,
    Command,
    EstopAction,
    OdometryEncoder,
    PayloadError,
    decode_cmd_vel,
    decode_estop,
    decode_twist_cdr,
    encode_effective_config,
    encode_json,
    encode_odometry_cdr,
    encode_pose_json,
    encode_twist_cdr,
    encoding_kind,
    stamp_to_ros,
    yaw_to_quaternion,
)

TS = get_typestore(Stores.ROS2_HUMBLE)
FINITE = st.floats(allow_nan=False, allow_infinity=False)


def reason_of(payload: bytes, encoding: str | None = None) -> str:
    with pytest.raises(ProtocolError) as info:
        decode_cmd_vel(payload, encoding)
    assert isinstance(info.value, PayloadError)
    assert info.value.reason in REASONS
    return info.value.reason


# ----------------------------------------------------------------------------- JSON out


def test_pose_json():
    out = encode_pose_json(12.5, 7, 1.0, -2.0, 0.25, 0.1, 0.0, -0.3)
    assert out == b'{"stamp":12.5,"seq":7,"x":1.0,"y":-2.0,"theta":0.25,"vx":0.1,"vy":0.0,"wz":-0.3}'
    assert list(json.loads(out)) == ["stamp", "seq", "x", "y", "theta", "vx", "vy", "wz"]


def test_pose_json_non_finite_is_null():
    doc = json.loads(encode_pose_json(1.0, 1, math.nan, math.inf, -math.inf, np.float64(0.5), 0, 0))
    assert doc["x"] is None and doc["y"] is None and doc["theta"] is None
    assert doc["vx"] == 0.5


def test_encode_json_compact_and_finite():
    out = encode_json({"wheels": [{"rpm": 1.5, "temp": math.nan}, {"rpm": math.inf}], "ok": True,
                       "names": ("fl", "fr"), "np": np.array([1.0, np.nan]), "f32": np.float32(0.5)})
    assert b" " not in out
    assert json.loads(out) == {"wheels": [{"rpm": 1.5, "temp": None}, {"rpm": None}], "ok": True,
                               "names": ["fl", "fr"], "np": [1.0, None], "f32": 0.5}
    assert encode_json("é") == '"é"'.encode()
    with pytest.raises(TypeError):
        encode_json(object())


def test_effective_config():
    @dataclass(frozen=True)
    class Drive:
        wheels: tuple[float, ...]
        bus: str

    out = encode_effective_config({"zenoh": {"mode": "peer", "listen": ("tcp/127.0.0.1:7447",)},
                                   "drive": Drive((0.1, math.nan), "vcan0"), "dbc": Path("/etc/a.dbc"),
                                   "auth": {"password": "hunter2", "user": "amr", "token": None}})
    doc = json.loads(out)
    assert doc == {"auth": {"password": "***", "token": None, "user": "amr"}, "dbc": "/etc/a.dbc",
                   "drive": {"bus": "vcan0", "wheels": [0.1, None]},
                   "zenoh": {"listen": ["tcp/127.0.0.1:7447"], "mode": "peer"}}
    assert out.startswith(b'{"auth"')  # sorted keys: stable output


def test_effective_config_uses_as_dict():
    from amrbridge.transport import from_mapping

    doc = json.loads(encode_effective_config({"zenoh": from_mapping({"connect": ["tcp/127.0.0.1:1"]})}))
    assert doc["zenoh"] == {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "connect": ["tcp/127.0.0.1:1"],
                            "config_file": None, "key_prefix": None}


# ----------------------------------------------------------------------------- Odometry CDR


def test_stamp_to_ros():
    assert stamp_to_ros(12.5) == (12, 500_000_000)
    assert stamp_to_ros(0.0) == (0, 0)
    assert stamp_to_ros(1.9999999999) == (2, 0)
    assert stamp_to_ros(-0.25) == (-1, 750_000_000)
    for bad in (math.nan, math.inf, 2.0**31):
        with pytest.raises(ProtocolError):
            stamp_to_ros(bad)


@pytest.mark.parametrize("theta", [0.0, 0.5, -1.0, math.pi / 2, math.pi, -3.0, 7.0])
def test_quaternion_matches_yaw(theta):
    qx, qy, qz, qw = yaw_to_quaternion(theta)
    assert (qx, qy) == (0.0, 0.0)
    assert math.isclose(qx * qx + qy * qy + qz * qz + qw * qw, 1.0)
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    assert math.isclose(math.remainder(yaw - theta, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_odometry_roundtrip_through_rosbags():
    enc = OdometryEncoder("odom", "base_link", pose_covariance=[0.01, 0.02, 1e6, 1e6, 1e6, 0.03])
    data = enc.encode(1_700_000_000.25, 1.5, -2.5, 0.75, 0.4, -0.1, 0.2)
    assert data[:4] == CDR_LE_HEADER == b"\x00\x01\x00\x00"
    assert len(data) == enc.size
    msg = TS.deserialize_cdr(data, "nav_msgs/msg/Odometry")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 250_000_000)
    assert msg.header.frame_id == "odom"
    assert msg.child_frame_id == "base_link"
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.5, -2.5, 0.0)
    assert (q.x, q.y, q.z, q.w) == pytest.approx(yaw_to_quaternion(0.75))
    assert math.isclose(2 * math.atan2(q.z, q.w), 0.75)
    t = msg.twist.twist
    twist = (t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z)
    assert twist == (0.4, -0.1, 0, 0, 0, 0.2)
    cov = msg.pose.covariance.reshape(6, 6)
    assert np.array_equal(cov, np.diag([0.01, 0.02, 1e6, 1e6, 1e6, 0.03]))
    assert np.count_nonzero(msg.twist.covariance) == 6  # default diagonal
    # identical to rosbags' own serializer, and the reused message object does not leak old values
    assert data == bytes(TS.serialize_cdr(enc.message, "nav_msgs/msg/Odometry", little_endian=True))
    again = TS.deserialize_cdr(enc.encode(1.0, 0, 0, 0, 0, 0, 0), "nav_msgs/msg/Odometry")
    assert again.pose.pose.position.x == 0.0 and again.pose.pose.orientation.w == 1.0


def test_odometry_full_covariance_and_frames():
    full = np.arange(36, dtype=float)
    data = encode_odometry_cdr(5.0, 0, 0, 0, 0, 0, 0, frame_id="map", child_frame_id="robot1/base",
                               twist_covariance=full)
    msg = TS.deserialize_cdr(data, "nav_msgs/msg/Odometry")
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "robot1/base")
    assert np.array_equal(msg.twist.covariance, full)
    assert encode_odometry_cdr(5.0, 0, 0, 0, 0, 0, 0, frame_id="map", child_frame_id="robot1/base",
                               twist_covariance=full) == data


@pytest.mark.parametrize("cov", [[1, 2, 3], [-1, 0, 0, 0, 0, 0], [math.nan] * 6, ["a"] * 6, [0.0] * 35])
def test_bad_covariance_is_config_error(cov):
    with pytest.raises(ConfigError) as info:
        OdometryEncoder(pose_covariance=cov)
    assert info.value.path == "odometry.pose_covariance"


def test_bad_frame_is_config_error():
    with pytest.raises(ConfigError) as info:
        OdometryEncoder(child_frame_id="a\x00b")
    assert info.value.path == "odometry.child_frame_id"


# ----------------------------------------------------------------------------- Twist CDR


def test_twist_cdr_bytes():
    data = encode_twist_cdr(0.5, -0.25, 1.0)
    assert len(data) == TWIST_CDR_SIZE == 52
    assert data[:4] == b"\x00\x01\x00\x00"
    assert struct.unpack("<6d", data[4:]) == (0.5, -0.25, 0.0, 0.0, 0.0, 1.0)
    msg = TS.deserialize_cdr(data, "geometry_msgs/msg/Twist")
    assert (msg.linear.x, msg.linear.y, msg.angular.z) == (0.5, -0.25, 1.0)
    assert decode_twist_cdr(data) == (0.5, -0.25, 1.0)


def test_twist_cdr_big_endian():
    data = encode_twist_cdr(0.5, -0.25, 1.0, little_endian=False)
    assert data[:4] == CDR_BE_HEADER
    assert decode_twist_cdr(data) == (0.5, -0.25, 1.0)
    assert decode_cmd_vel(data, None) == Command(0.5, -0.25, 1.0)


@pytest.mark.parametrize("data", [
    b"", CDR_LE_HEADER, encode_twist_cdr(1, 2, 3)[:-1], encode_twist_cdr(1, 2, 3) + b"\0",
    b"\x00\x07\x00\x00" + bytes(48), b"\x01\x01\x00\x00" + bytes(48),
])
def test_bad_twist_cdr(data):
    with pytest.raises(PayloadError) as info:
        decode_twist_cdr(data)
    assert info.value.reason == "cdr"


# ----------------------------------------------------------------------------- cmd_vel rules


@pytest.mark.parametrize("encoding", ["application/json", "text/json", "text/plain", "text/plain;utf-8",
                                      "zenoh/string", "zenoh/bytes", "application/octet-stream", "", None])
def test_cmd_vel_json(encoding):
    assert decode_cmd_vel(b'{"vx": 0.5, "vy": -0.1, "wz": 2}', encoding) == Command(0.5, -0.1, 2.0)


def test_cmd_vel_missing_axes_are_zero():
    assert decode_cmd_vel(b'{"wz":1}', "application/json") == Command(0.0, 0.0, 1.0)
    assert decode_cmd_vel(b' {"vx":-1e-3}\n', None) == Command(-0.001, 0.0, 0.0)
    cmd = decode_cmd_vel(b'{"vx":1}', None)
    assert all(isinstance(v, float) for v in (cmd.vx, cmd.vy, cmd.wz))


@pytest.mark.parametrize("encoding", ["application/cdr", "application/cdr;geometry_msgs/msg/Twist",
                                      None, "zenoh/bytes"])
def test_cmd_vel_cdr(encoding):
    assert decode_cmd_vel(encode_twist_cdr(0.3, 0.2, -0.1), encoding) == Command(0.3, 0.2, -0.1)


def test_cmd_vel_sniffing():
    cdr = encode_twist_cdr(0.3, 0.2, -0.1)
    # the CDR header + 52 bytes means CDR only when the encoding is unset ...
    assert reason_of(cdr, "application/json") == "not_json"
    # ... and anything else unset is tried as JSON
    assert reason_of(cdr[:-4], None) == "not_json"
    assert reason_of(b"\x00\x01\x00\x00" + b"x" * 52, None) == "not_json"
    # explicit CDR with a wrong length
    assert reason_of(b'{"vx":1}', "application/cdr") == "cdr"
    assert reason_of(cdr + bytes(4), "application/cdr") == "cdr"


@pytest.mark.parametrize(("payload", "encoding", "reason"), [
    (b"x" * (CMD_VEL_MAX_BYTES + 1), None, "too_large"),
    (b" " * (CMD_VEL_MAX_BYTES - 1) + b"{", "application/json", "not_json"),
    (b"", None, "not_json"),
    (b"\xff\xfe{}", None, "not_json"),
    (b'{"vx": 1', None, "not_json"),
    (b"\xef\xbb\xbf" + b'{"vx":1}', None, "not_json"),
    (b"[" * 2000 + b"]" * 2000, None, "not_json"),
    (b'{"vx":1}{"vx":2}', None, "not_json"),
    (b"[0.1, 0, 0]", None, "schema"),
    (b"0.5", None, "schema"),
    (b"null", None, "schema"),
    (b"{}", None, "schema"),
    (b'{"vx":1,"vz":0}', None, "schema"),
    (b'{"linear":{"x":1}}', None, "schema"),
    (b'{"vx":"1"}', None, "schema"),
    (b'{"vx":true}', None, "schema"),
    (b'{"vx":null}', None, "schema"),
    (b'{"vx":[1]}', None, "schema"),
    (b'{"vx":1,"vx":2}', None, "schema"),
    (b'{"vx":NaN}', None, "not_finite"),
    (b'{"wz":Infinity}', None, "not_finite"),
    (b'{"vy":-Infinity}', None, "not_finite"),
    (b'{"vx":1e999}', None, "not_finite"),
    (b'{"vx":' + b"9" * 400 + b"}", None, "not_finite"),
    (CDR_LE_HEADER + struct.pack("<6d", math.nan, 0, 0, 0, 0, 0), None, "not_finite"),
    (CDR_LE_HEADER + struct.pack("<6d", 0, 0, 0, 0, 0, math.inf), "application/cdr", "not_finite"),
    (b'{"vx":1}', "application/cbor", "encoding"),
    (b'{"vx":1}', "application/protobuf", "encoding"),
])
def test_cmd_vel_errors(payload, encoding, reason):
    assert reason_of(payload, encoding) == reason


def test_cmd_vel_unused_cdr_axes_are_ignored():
    data = CDR_LE_HEADER + struct.pack("<6d", 0.1, 0.2, 9.0, 9.0, 9.0, 0.3)
    assert decode_cmd_vel(data, "application/cdr") == Command(0.1, 0.2, 0.3)


def test_encoding_kind():
    assert encoding_kind(None) == "unset"
    assert encoding_kind("zenoh/bytes") == "unset"
    assert encoding_kind("APPLICATION/JSON") == "json"
    assert encoding_kind("application/cdr;x") == "cdr"
    assert encoding_kind("image/png") == "other"


def test_zenoh_encoding_strings_match():
    """What str(sample.encoding) gives for zenoh's named encodings."""
    import zenoh

    assert encoding_kind(str(zenoh.Encoding.APPLICATION_JSON)) == "json"
    assert encoding_kind(str(zenoh.Encoding.TEXT_JSON)) == "json"
    assert encoding_kind(str(zenoh.Encoding.TEXT_PLAIN)) == "json"
    assert encoding_kind(str(zenoh.Encoding.ZENOH_STRING)) == "json"
    assert encoding_kind(str(zenoh.Encoding.APPLICATION_CDR)) == "cdr"
    assert encoding_kind(str(zenoh.Encoding.ZENOH_BYTES)) == "unset"
    assert encoding_kind(str(zenoh.Encoding(None))) == "unset"  # Encoding() needs an argument


@settings(max_examples=500, deadline=None)
@given(payload=st.one_of(
    st.binary(max_size=CMD_VEL_MAX_BYTES + 8),
    st.binary(min_size=48, max_size=48).map(lambda b: CDR_LE_HEADER + b),
    st.binary(min_size=48, max_size=48).map(lambda b: CDR_BE_HEADER + b),
    st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
                 lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
                     st.sampled_from(["vx", "vy", "wz", "x"]), inner, max_size=4),
                 max_leaves=10).map(lambda v: json.dumps(v).encode()),
), encoding=st.sampled_from([None, "zenoh/bytes", "application/json", "application/cdr", "text/plain",
                             "x/y"]))
def test_cmd_vel_fuzz(payload, encoding):
    try:
        cmd = decode_cmd_vel(payload, encoding)
    except PayloadError as err:
        assert err.reason in REASONS
        return
    assert isinstance(cmd, Command)
    assert all(isinstance(v, float) and math.isfinite(v) for v in (cmd.vx, cmd.vy, cmd.wz))


@settings(max_examples=200, deadline=None)
@given(vx=FINITE, vy=FINITE, wz=FINITE)
def test_cmd_vel_roundtrip(vx, vy, wz):
    assert decode_cmd_vel(encode_twist_cdr(vx, vy, wz), None) == Command(vx, vy, wz)
    as_json = encode_json({"vx": vx, "vy": vy, "wz": wz})
    assert decode_cmd_vel(as_json, "application/json") == Command(vx, vy, wz)


# ----------------------------------------------------------------------------- e-stop


@pytest.mark.parametrize("encoding", [None, "zenoh/bytes", "application/json", "text/plain"])
def test_estop_clear(encoding):
    assert decode_estop(b'{"clear": true}', encoding) is EstopAction.CLEAR
    assert decode_estop(b' {"clear":true}\n', encoding) is EstopAction.CLEAR


@pytest.mark.parametrize(("payload", "encoding"), [
    (b"", None), (None, None), (b"garbage", None), (b"\xff\x00", None), (b"{}", None),
    (b'{"estop": true}', None), (b'{"estop": false}', None), (b'{"clear": false}', None),
    (b'{"clear": 1}', None), (b'{"clear": "true"}', None),
    (b'{"clear": true, "estop": false}', None), (b'{"clear": false, "clear": true}', None),
    (b'[{"clear": true}]', None), (b"true", None), (b'{"clear": true}', "application/cdr"),
    (b'{"clear": true}', "application/cbor"), (b" " * 5000 + b'{"clear": true}', None),
    (encode_twist_cdr(0, 0, 0), None),
])
def test_estop_engages(payload, encoding):
    assert decode_estop(payload, encoding) is EstopAction.ENGAGE


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=64),
       encoding=st.sampled_from([None, "application/json", "zenoh/bytes", "a/b"]))
def test_estop_never_raises_and_rarely_clears(payload, encoding):
    action = decode_estop(payload, encoding)
    if action is EstopAction.CLEAR:
        assert json.loads(payload) == {"clear": True}


@given(st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 7), st.integers(0, 2**40))
def test_pose_json_fast_path_writes_what_json_dumps_writes(v, seq):
    import math as _m

    out = encode_pose_json(v[0], seq, *v[1:])
    expected = {"stamp": v[0], "seq": seq, "x": v[1], "y": v[2], "theta": v[3], "vx": v[4], "vy": v[5], "wz": v[6]}
    expected = {k: (None if isinstance(x, float) and not _m.isfinite(x) else x) for k, x in expected.items()}
    assert out == json.dumps(expected, separators=(",", ":")).encode()
