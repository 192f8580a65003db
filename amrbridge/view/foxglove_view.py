"""Serve a robot's pose, path, wheels and status to Foxglove over its WebSocket protocol (foxglove-sdk).

Topics (frame ids as on the ROS 2 side: ``odom`` fixed, ``base_link`` the robot)::

    /pose      foxglove.PoseInFrame       (protobuf)  the odometry pose, in odom
    /path      foxglove.PosesInFrame      (protobuf)  the poses so far (one every PATH_STEP m or rad), in odom
    /tf        foxglove.FrameTransforms   (protobuf)  odom → base_link, so the 3D panel follows the robot
    /twist     JSON {vx, vy, wz}                      body twist [m/s, rad/s] for the Plot panel
    /wheels    JSON {<wheel>: {speed, position, steering, age}}   per wheel [rad/s, rad, rad, s]
    /status    JSON, the bridge's …/status as it is (state, state_reason, counters, last_error, faults)

The server listens on loopback only unless told otherwise; each :class:`LiveView` has its own foxglove
``Context``, so several can run in one process (tests). Feeding it is plain method calls with the JSON the
bridge publishes: :meth:`on_pose`, :meth:`on_wheels`, :meth:`on_status` (the CLI feeds it from a
:class:`~amrbridge.client.RobotClient`; ``run --view`` could feed it in-process the same way).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import foxglove
from foxglove import channels, messages

PATH_STEP = 0.02  # m (or rad of heading): a new path point when the robot moved this far
PATH_MAX = 5000  # points kept; the oldest go first

TWIST_SCHEMA = {"type": "object", "properties": {k: {"type": "number"} for k in ("vx", "vy", "wz")}}
WHEELS_SCHEMA = {"type": "object", "additionalProperties": {"type": "object", "properties": {
    k: {"type": ["number", "null"]} for k in ("speed", "position", "steering", "age")}}}
STATUS_SCHEMA = {"type": "object", "properties": {"state": {"type": "string"}, "state_reason": {"type": "string"},
                                                  "last_error": {"type": ["object", "string", "null"]},
                                                  "counters": {"type": "object"}, "faults": {"type": "object"}}}


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def _yaw_quaternion(theta: float) -> messages.Quaternion:
    return messages.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _stamp(ns: int) -> messages.Timestamp:
    return messages.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


class LiveView:
    """A Foxglove WebSocket server with the robot's topics. ``port=0``: any free port (see :attr:`port`)."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8765, name: str = "amrbridge",
                 odom_frame: str = "odom", base_frame: str = "base_link") -> None:
        self.context = foxglove.Context()
        self.odom_frame, self.base_frame = odom_frame, base_frame
        ctx = self.context
        self.pose_ch = channels.PoseInFrameChannel("/pose", context=ctx)
        self.path_ch = channels.PosesInFrameChannel("/path", context=ctx)
        self.tf_ch = channels.FrameTransformsChannel("/tf", context=ctx)
        self.twist_ch = foxglove.Channel("/twist", schema=TWIST_SCHEMA, context=ctx)
        self.wheels_ch = foxglove.Channel("/wheels", schema=WHEELS_SCHEMA, context=ctx)
        self.status_ch = foxglove.Channel("/status", schema=STATUS_SCHEMA, context=ctx)
        self.path: list[messages.Pose] = []
        self._last_path: tuple[float, float, float] | None = None
        self.server = foxglove.start_server(name=name, host=host, port=port, context=ctx)
        self.host = host

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- feeding

    def on_pose(self, pose: Mapping[str, Any], now_ns: int | None = None) -> bool:
        """One ``…/pose`` dict → /pose, /tf, /twist and (when it moved) /path; False if it is not a pose."""
        x, y, theta = (_finite(pose.get(k)) for k in ("x", "y", "theta"))
        if x is None or y is None or theta is None:
            return False
        ns = time.time_ns() if now_ns is None else now_ns
        stamp = _stamp(ns)
        p = messages.Pose(position=messages.Vector3(x=x, y=y, z=0.0), orientation=_yaw_quaternion(theta))
        self.pose_ch.log(messages.PoseInFrame(timestamp=stamp, frame_id=self.odom_frame, pose=p), log_time=ns)
        self.tf_ch.log(messages.FrameTransforms(transforms=[messages.FrameTransform(
            timestamp=stamp, parent_frame_id=self.odom_frame, child_frame_id=self.base_frame,
            translation=messages.Vector3(x=x, y=y, z=0.0), rotation=_yaw_quaternion(theta))]), log_time=ns)
        twist = {k: _finite(pose.get(k)) for k in ("vx", "vy", "wz")}
        if all(v is not None for v in twist.values()):
            self.twist_ch.log(twist, log_time=ns)
        last = self._last_path
        if last is None or math.hypot(x - last[0], y - last[1]) >= PATH_STEP or abs(theta - last[2]) >= PATH_STEP:
            self._last_path = (x, y, theta)
            self.path.append(p)
            del self.path[:-PATH_MAX]
            self.path_ch.log(messages.PosesInFrame(timestamp=stamp, frame_id=self.odom_frame, poses=self.path),
                             log_time=ns)
        return True

    def on_wheels(self, wheels: Sequence[Any], now_ns: int | None = None) -> bool:
        """One ``…/wheels`` list → /wheels keyed by wheel name (so a Plot path reads ``/wheels.left.speed``)."""
        out = {str(w["name"]): {k: _finite(w.get(k)) for k in ("speed", "position", "steering", "age")}
               for w in wheels if isinstance(w, Mapping) and isinstance(w.get("name"), str)}
        if not out:
            return False
        self.wheels_ch.log(out, log_time=time.time_ns() if now_ns is None else now_ns)
        return True

    def on_status(self, status: Mapping[str, Any], now_ns: int | None = None) -> bool:
        self.status_ch.log(dict(status), log_time=time.time_ns() if now_ns is None else now_ns)
        return True
