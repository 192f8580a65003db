"""CDR payloads of the ROS 2 topics amrbridge publishes, one small encoder per message type, through rosbags.

* ``nav_msgs/msg/Odometry``: :class:`amrbridge.messages.OdometryEncoder` (shared with ``amr/<robot>/odom``);
* ``tf2_msgs/msg/TFMessage`` with one transform: :class:`TransformEncoder`;
* ``sensor_msgs/msg/JointState``: :class:`JointStateEncoder`.

Incoming ``cmd_vel`` (Twist, TwistStamped) is decoded by :func:`amrbridge.messages.decode_cmd_vel`, the JSON
path's own decoder. Each encoder is compiled once from rosbags' message definition (amrbridge/ros2/compiled.py) into a
preallocated buffer and only packs the changing numbers: ``write`` returns that buffer (valid until the next
write), ``encode`` a copy; both byte-equal to rosbags' ``serialize_cdr`` (tests/test_cdr_compiled.py).

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from amrbridge.messages import OdometryEncoder, stamp_to_ros
from amrbridge.ros2.compiled import CompiledMessage
from amrbridge.ros2.type_hash import typestore

__all__ = ["JOINT_STATE_TYPE", "ODOMETRY_TYPE", "TF_TYPE", "JointStateEncoder", "OdometryEncoder",
           "TransformEncoder"]

ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"


def _header(t: Any, frame_id: str) -> Any:
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=frame_id)


class TransformEncoder:
    """``tf2_msgs/msg/TFMessage`` holding one ``frame_id → child_frame_id`` transform in the plane (z = 0, a
    rotation about z): the odom → base_link transform diff_drive_controller publishes on ``/tf``.

    Compiled once (:class:`~amrbridge.ros2.compiled.CompiledMessage`); :meth:`write` packs stamp, x, y and
    the rotation into the encoder's buffer."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        store = typestore()
        t = store.types
        transform = t["geometry_msgs/msg/TransformStamped"](
            header=_header(t, frame_id), child_frame_id=child_frame_id,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                rotation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        self._compiled = CompiledMessage(store, TF_TYPE, t[TF_TYPE](transforms=[transform]))
        tf = "transforms[0]."
        self._write = self._compiled.writer(
            [tf + f for f in ("header.stamp.sec", "header.stamp.nanosec", "transform.translation.x",
                              "transform.translation.y", "transform.rotation.z", "transform.rotation.w")])

    def write(self, stamp: float, x: float, y: float, theta: float) -> bytearray:
        """The message in the encoder's own buffer (valid until the next write). Raises ProtocolError when
        ``stamp`` does not fit a ROS Time."""
        sec, nanosec = stamp_to_ros(stamp)
        half = 0.5 * theta
        self._write(sec, nanosec, x, y, math.sin(half), math.cos(half))
        return self._compiled.buffer

    def encode(self, stamp: float, x: float, y: float, theta: float) -> bytes:
        return bytes(self.write(stamp, x, y, theta))


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` for fixed joint names: position [rad] and velocity [rad/s] per joint, no
    effort (an empty array: unknown). Compiled once; :meth:`write` packs the stamp and both arrays."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        import numpy as np

        store = typestore()
        t = store.types
        self.names = tuple(names)
        n = len(self.names)
        template = t[JOINT_STATE_TYPE](header=_header(t, frame_id), name=list(self.names),
                                       position=np.zeros(n), velocity=np.zeros(n), effort=np.zeros(0))
        self._compiled = CompiledMessage(store, JOINT_STATE_TYPE, template)
        self._write = self._compiled.writer(
            ["header.stamp.sec", "header.stamp.nanosec"] + [f"position[{i}]" for i in range(n)]
            + [f"velocity[{i}]" for i in range(n)])

    def write(self, stamp: float, positions: Sequence[float], velocities: Sequence[float]) -> bytearray:
        """The message in the encoder's own buffer (valid until the next write). Raises ValueError when an
        array's length differs from the joint names', ProtocolError for a stamp that does not fit a ROS Time."""
        n = len(self.names)
        if len(positions) != n or len(velocities) != n:
            raise ValueError(f"{n} joints, got {len(positions)} positions and {len(velocities)} velocities")
        sec, nanosec = stamp_to_ros(stamp)
        self._write(sec, nanosec, *positions, *velocities)
        return self._compiled.buffer

    def encode(self, stamp: float, positions: Sequence[float], velocities: Sequence[float]) -> bytes:
        return bytes(self.write(stamp, positions, velocities))
