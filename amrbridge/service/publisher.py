"""Everything the bridge puts on Zenoh, in one place: poses per odometry step, status and wheels documents,
and the status snapshot its queryable answers from.

The snapshot is immutable bytes, swapped by one attribute store on the loop; a Zenoh thread answering a
``…/status`` query reads that attribute and nothing else, so it never sees state the loop is changing.
With ROS 2 enabled, every published pose also goes out as odom, tf and joint_states (amrbridge/ros2).
"""

from __future__ import annotations

from typing import Any

from amrbridge import messages
from amrbridge.config import ControlSection
from amrbridge.feedback import OdometryStep


class Publisher:
    def __init__(self, zio: Any, control: ControlSection, wheels: Any = None) -> None:
        self.zio = zio  # service.zenoh_io.ZenohEndpoints
        self.wheels = wheels  # the estimator's wheel states (joint_states)
        self.ros2: Any = None  # amrbridge.ros2.endpoints.Ros2Endpoints when ros2.enabled
        self.odom = messages.OdometryEncoder(control.frame_id, control.child_frame_id)
        self.status_snapshot: bytes = b"{}"

    def pose(self, step: OdometryStep) -> None:
        """``…/pose`` (JSON) and ``…/odom`` (CDR nav_msgs/Odometry), each only while someone subscribes."""
        zio = self.zio
        p, t = step.pose, step.twist
        if zio.pose_matched:
            zio.pose.put(messages.encode_pose_json(step.stamp, step.seq, p.x, p.y, p.theta, t.vx, t.vy, t.wz))
        if zio.odom_matched:  # the CDR encode is ~5 µs: skip it while nobody listens
            zio.odom.put(self.odom.encode(step.stamp, p.x, p.y, p.theta, t.vx, t.vy, t.wz))
        if self.ros2 is not None:  # odom, tf, joint_states, each only while someone subscribes
            self.ros2.publish_step(step, self.wheels)

    def snapshot(self, status: bytes) -> None:
        """What ``…/status`` queries are answered with from now on."""
        self.status_snapshot = status

    def status(self, status: bytes, wheels: bytes) -> None:
        """Publish ``…/status`` and ``…/wheels``; the status becomes the snapshot."""
        self.status_snapshot = status
        self.zio.status.put(status)
        self.zio.wheels.put(wheels)

    def close(self) -> None:
        if self.ros2 is not None:  # its tokens go with the amr key space's
            self.ros2.close()
            self.ros2 = None
        self.zio.close()
