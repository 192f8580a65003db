"""CDR in and out of the ROS 2 topics: what we encode decodes with rosbags (and with ros2_pyterfaces, an
independent CDR implementation) to the values put in; TwistStamped cmd_vel decodes into the same Command as
JSON, and its garbage is refused with the JSON path's reasons."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from ros2_pyterfaces.cyclone import all_msgs

from amrbridge.messages import REASONS, Command, PayloadError, decode_cmd_vel, encode_twist_cdr
from amrbridge.ros2.cdr import JOINT_STATE_TYPE, TF_TYPE, JointStateEncoder, TransformEncoder
from amrbridge.ros2.type_hash import typestore

STAMPED = "application/cdr;geometry_msgs/msg/TwistStamped"
TWIST = "application/cdr;geometry_msgs/msg/Twist"
FINITE = st.floats(-1e6, 1e6, allow_nan=False)


def twist_stamped(vx: float, vy: float, wz: float, *, frame_id: str = "base_link", little_endian: bool = True,
                  sec: int = 1_700_000_000) -> bytes:
    t = typestore().types
    vec = t["geometry_msgs/msg/Vector3"]
    msg = t["geometry_msgs/msg/TwistStamped"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=5),
                                        frame_id=frame_id),
        twist=t["geometry_msgs/msg/Twist"](linear=vec(x=vx, y=vy, z=9.0), angular=vec(x=8.0, y=7.0, z=wz)))
    return bytes(typestore().serialize_cdr(msg, "geometry_msgs/msg/TwistStamped", little_endian=little_endian))


@pytest.mark.parametrize("little_endian", [True, False])
def test_twist_stamped_is_the_same_command_as_json(little_endian):
    cmd = decode_cmd_vel(twist_stamped(0.5, -0.1, 0.25, little_endian=little_endian), STAMPED)
    assert cmd == decode_cmd_vel(b'{"vx": 0.5, "vy": -0.1, "wz": 0.25}', "application/json") == \
        Command(0.5, -0.1, 0.25)


def test_twist_stamped_from_an_independent_encoder():
    msg = all_msgs.TwistStamped(header=all_msgs.Header(frame_id="base_link"),
                                twist=all_msgs.Twist(linear=all_msgs.Vector3(x=0.3), angular=all_msgs.Vector3(z=-1.0)))
    assert decode_cmd_vel(msg.serialize(), STAMPED) == Command(0.3, 0.0, -1.0)


def test_twist_with_its_schema_named():
    assert decode_cmd_vel(encode_twist_cdr(0.1, 0.0, 0.2), TWIST) == Command(0.1, 0.0, 0.2)


def _reason(payload: bytes, encoding: str) -> str:
    with pytest.raises(PayloadError) as info:
        decode_cmd_vel(payload, encoding)
    assert info.value.reason in REASONS
    return info.value.reason


def test_twist_stamped_garbage_is_cdr_error():
    good = twist_stamped(0.5, 0.0, 0.1)
    for bad in (b"", good[:4], good[:-1], good + b"\0" * 8, b"\x01\x00\x00\x00" + good[4:],
                good[:12] + b"\xff\xff\xff\x7f" + good[16:], encode_twist_cdr(0.1, 0, 0)):
        assert _reason(bad, STAMPED) == "cdr", bad.hex()
    assert _reason(twist_stamped(0.5, 0.0, 0.1), TWIST) == "cdr"  # a TwistStamped is not a Twist


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_twist_stamped_non_finite(axis, value):
    v = [0.0, 0.0, 0.0]
    v[axis] = value
    assert _reason(twist_stamped(*v), STAMPED) == "not_finite"


def test_unknown_cdr_schema_and_size_cap():
    assert _reason(twist_stamped(0, 0, 0), "application/cdr;geometry_msgs/msg/Wrench") == "encoding"
    assert _reason(twist_stamped(0, 0, 0, frame_id="x" * 5000), STAMPED) == "too_large"


@given(st.binary(max_size=200))
def test_twist_stamped_fuzz(data):
    try:
        cmd = decode_cmd_vel(data, STAMPED)
    except PayloadError as exc:
        assert exc.reason in REASONS
    else:
        assert all(math.isfinite(v) for v in (cmd.vx, cmd.vy, cmd.wz))


@given(FINITE, FINITE, FINITE)
def test_twist_stamped_roundtrip(vx, vy, wz):
    assert decode_cmd_vel(twist_stamped(vx, vy, wz), STAMPED) == Command(vx, vy, wz)


@given(st.floats(0, 2e9), FINITE, FINITE, st.floats(-10, 10))
def test_transform_roundtrip(stamp, x, y, theta):
    data = TransformEncoder("odom", "base_link").encode(stamp, x, y, theta)
    m = typestore().deserialize_cdr(data, TF_TYPE)
    (tr,) = m.transforms
    assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
    assert tr.header.stamp.sec + tr.header.stamp.nanosec * 1e-9 == pytest.approx(stamp, abs=1e-6)
    t, q = tr.transform.translation, tr.transform.rotation
    assert (t.x, t.y, t.z) == (x, y, 0.0)
    # a rotation by theta about +z: (0, 0, sin θ/2, cos θ/2), unit length
    assert (q.x, q.y) == (0.0, 0.0)
    assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(math.remainder(theta, math.tau), abs=1e-9)
    assert q.z * q.z + q.w * q.w == pytest.approx(1.0)


def test_joint_state_roundtrip_and_an_independent_decoder():
    enc = JointStateEncoder(["left_wheel_joint", "right_wheel_joint", "front_steering_joint"])
    data = enc.encode(12.25, [1.5, -2.0, 0.3], [10.0, -4.0, math.nan])
    m = typestore().deserialize_cdr(data, JOINT_STATE_TYPE)
    assert m.name == ["left_wheel_joint", "right_wheel_joint", "front_steering_joint"]
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (12, 250_000_000)
    assert list(m.position) == [1.5, -2.0, 0.3] and list(m.velocity[:2]) == [10.0, -4.0]
    assert math.isnan(m.velocity[2]) and len(m.effort) == 0
    other = all_msgs.JointState.deserialize(data)
    assert list(other.name) == m.name and np.allclose(other.position, m.position)
    with pytest.raises(ValueError):
        enc.encode(1.0, [1.0], [1.0, 2.0, 3.0])
