"""CDR payloads of the ROS 2 topics amrbridge publishes, one small encoder per message type, through rosbags.

* ``nav_msgs/msg/Odometry``: :class:`amrbridge.messages.OdometryEncoder` (shared with ``amr/<robot>/odom``);
* ``tf2_msgs/msg/TFMessage`` with one transform: :class:`TransformEncoder`;
* ``sensor_msgs/msg/JointState``: :class:`JointStateEncoder`.

Incoming ``cmd_vel`` (Twist, TwistStamped) is decoded by :func:`amrbridge.messages.decode_cmd_vel`, the JSON
path's own decoder. Each encoder builds its message once and only writes the changing numbers; a faster,
generated encoder would replace the body of ``encode`` and be tested byte-equal to this one.

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from amrbridge.messages import OdometryEncoder, stamp_to_ros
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
    rotation about z): the odom → base_link transform diff_drive_controller publishes on ``/tf``."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        store = typestore()
        t = store.types
        self._header = _header(t, frame_id)
        self._translation = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        self._rotation = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
        transform = t["geometry_msgs/msg/TransformStamped"](
            header=self._header, child_frame_id=child_frame_id,
            transform=t["geometry_msgs/msg/Transform"](translation=self._translation, rotation=self._rotation))
        self._msg = t[TF_TYPE](transforms=[transform])
        self._store = store

    def encode(self, stamp: float, x: float, y: float, theta: float) -> bytes:
        """Raises ProtocolError when ``stamp`` does not fit a ROS Time."""
        self._header.stamp.sec, self._header.stamp.nanosec = stamp_to_ros(stamp)
        self._translation.x = float(x)
        self._translation.y = float(y)
        half = 0.5 * float(theta)
        self._rotation.z = math.sin(half)
        self._rotation.w = math.cos(half)
        return bytes(self._store.serialize_cdr(self._msg, TF_TYPE))


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` for fixed joint names: position [rad] and velocity [rad/s] per joint, no
    effort (an empty array: unknown)."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        import numpy as np

        store = typestore()
        t = store.types
        self.names = tuple(names)
        self._np = np
        self._header = _header(t, frame_id)
        self._msg = t[JOINT_STATE_TYPE](header=self._header, name=list(self.names),
                                        position=np.zeros(len(self.names)), velocity=np.zeros(len(self.names)),
                                        effort=np.zeros(0))
        self._store = store

    def encode(self, stamp: float, positions: Sequence[float], velocities: Sequence[float]) -> bytes:
        """Raises ValueError when an array's length differs from the joint names', ProtocolError for a stamp
        that does not fit a ROS Time."""
        n = len(self.names)
        if len(positions) != n or len(velocities) != n:
            raise ValueError(f"{n} joints, got {len(positions)} positions and {len(velocities)} velocities")
        self._header.stamp.sec, self._header.stamp.nanosec = stamp_to_ros(stamp)
        self._msg.position = self._np.asarray(positions, dtype=self._np.float64)
        self._msg.velocity = self._np.asarray(velocities, dtype=self._np.float64)
        return bytes(self._store.serialize_cdr(self._msg, JOINT_STATE_TYPE))
