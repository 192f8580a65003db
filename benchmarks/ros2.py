"""ROS 2 topics: the CPU each pose costs to publish odom, tf and joint_states (rmw_zenoh format) on top of today's
pose JSON + ``amr/<robot>/odom`` CDR, with a subscriber on every key so that nothing is skipped as unmatched.

- ``publish.today.cpu_per_pose``: ``Publisher.pose`` (the bridge's one publishing step) with the ROS 2
  endpoints off (pose JSON + odom CDR, two puts); ``publish.ros2.cpu_per_pose``: the same call with them on
  (+ Odometry, TFMessage, JointState, three
  puts with attachments); ``publish.ros2_extra.cpu_per_pose`` is the difference, ``ratio.ros2_over_today``.
  Process CPU (Zenoh's threads included), back to back (``max``) and one pose per ms (``paced``, where each put
  also pays Zenoh's cross-thread hand-off).
- ``encode.<msg>.rosbags`` vs ``encode.<msg>.compiled``: the CDR encoders alone (this thread's CPU per message),
  OLD (a rosbags message's fields set, ``serialize_cdr``) and NEW (amrbridge/ros2/compiled.py) in one run.

The bridge's own session is a router on a free loopback port; the subscriber is a separate process
(benchmarks/peer.py, a zenoh client) so that its work is not counted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import common
import numpy as np
from common import CpuClock, Peer, Reporter

from amrbridge.messages import stamp_to_ros


def steps(n: int) -> list:
    from amrbridge.feedback import OdometryStep
    from amrbridge.odometry import Pose2D, Twist2D

    t0 = time.time()
    return [OdometryStep(t0 + 0.01 * k, k, Pose2D(0.01 * k, 0.002 * k, math.remainder(0.003 * k, math.tau)),
                         Twist2D(0.5, 0.0, 0.3), 0.01, 0.0, None, (5.0, 5.3)) for k in range(n)]


def encoders(ros) -> list:
    """(message, "rosbags" | "compiled", encode one step) for odom, tf, joint_states (two joints): OLD, the
    message object built once, its fields set and ``serialize_cdr`` per pose (what amrbridge did before the
    compiled encoders); NEW, the compiled encoders' ``write``."""
    from amrbridge.ros2.cdr import JOINT_STATE_TYPE, ODOMETRY_TYPE, TF_TYPE
    from amrbridge.ros2.type_hash import typestore

    store = typestore()
    odom, tf, js = ros.odom_encoder, ros.tf_encoder, ros.joint_states_encoder
    n = len(js.names)
    m_odom = store.deserialize_cdr(odom.encode(1.0, 0, 0, 0, 0, 0, 0), ODOMETRY_TYPE)
    m_tf = store.deserialize_cdr(tf.encode(1.0, 0, 0, 0), TF_TYPE)
    m_js = store.deserialize_cdr(js.encode(1.0, [0.0] * n, [0.0] * n), JOINT_STATE_TYPE)
    pos, vel = [1.0 + 0.1 * i for i in range(n)], [5.0 + 0.3 * i for i in range(n)]

    def old_odom(s):
        m = m_odom
        m.header.stamp.sec, m.header.stamp.nanosec = stamp_to_ros(s.stamp)
        m.pose.pose.position.x, m.pose.pose.position.y = s.pose.x, s.pose.y
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(s.pose.theta / 2), math.cos(s.pose.theta / 2)
        m.twist.twist.linear.x, m.twist.twist.angular.z = 0.5, 0.3
        return bytes(store.serialize_cdr(m, ODOMETRY_TYPE))

    def old_tf(s):
        t = m_tf.transforms[0]
        t.header.stamp.sec, t.header.stamp.nanosec = stamp_to_ros(s.stamp)
        t.transform.translation.x, t.transform.translation.y = s.pose.x, s.pose.y
        t.transform.rotation.z, t.transform.rotation.w = math.sin(s.pose.theta / 2), math.cos(s.pose.theta / 2)
        return bytes(store.serialize_cdr(m_tf, TF_TYPE))

    def old_js(s):
        m_js.header.stamp.sec, m_js.header.stamp.nanosec = stamp_to_ros(s.stamp)
        m_js.position, m_js.velocity = np.asarray(pos, dtype=np.float64), np.asarray(vel, dtype=np.float64)
        return bytes(store.serialize_cdr(m_js, JOINT_STATE_TYPE))

    return [("odometry", "rosbags", old_odom),
            ("odometry", "compiled", lambda s: odom.write(s.stamp, s.pose.x, s.pose.y, s.pose.theta, 0.5, 0, 0.3)),
            ("tf", "rosbags", old_tf),
            ("tf", "compiled", lambda s: tf.write(s.stamp, s.pose.x, s.pose.y, s.pose.theta)),
            ("joint_states", "rosbags", old_js), ("joint_states", "compiled", lambda s: js.write(s.stamp, pos, vel))]


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--poses", type=int, default=None, help="poses per run")
    args = p.parse_args(argv)
    args.runs = args.runs or (1 if args.quick else 5)
    return asyncio.run(bench(args, args.poses or (200 if args.quick else 3000)))


async def bench(args, n: int) -> int:
    from amrbridge.config import load_config
    from amrbridge.feedback import WheelState
    from amrbridge.ros2.endpoints import Ros2Endpoints
    from amrbridge.service.publisher import Publisher
    from amrbridge.service.zenoh_io import ZenohEndpoints
    from amrbridge.transport.zenoh_config import loopback_config, open_session

    cfg = load_config()  # the embedded default: differential, ROS 2 on
    port = common.free_port()
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",)))
    rep = Reporter("ros2", args.out)
    session = open_session(loopback_config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    peer = None
    zio = ZenohEndpoints(session, cfg.key_prefix)
    ros = Ros2Endpoints(session, cfg)
    try:
        zio.declare(on_cmd_vel=lambda *a: None, on_estop=lambda *a: None, status_reply=lambda: b"{}",
                    config_reply=lambda: b"{}")
        ros.declare(on_cmd_vel=lambda *a: None)
        keys = [zio.key("pose"), zio.key("odom"), *(pub.key for pub in ros.publishers.values())]
        peer = await Peer.start("count", "--connect", f"tcp/127.0.0.1:{port}", *(a for k in keys for a in ("--key", k)))
        deadline = time.monotonic() + 10
        while not (zio.pose_matched and zio.odom_matched and all(p.matched for p in ros.publishers.values())):
            if time.monotonic() > deadline:
                raise SystemExit("the subscriber never matched every key")
            time.sleep(0.01)
        wheels = [WheelState("left", position=1.0, velocity=5.0), WheelState("right", position=1.1, velocity=5.3)]
        publisher = Publisher(zio, cfg.control, wheels)  # the bridge's one publishing step, on sessions made here
        batch = steps(n)
        out: dict[str, list[float]] = {}
        for _ in range(args.runs):
            for mode, pause in (("max", 0.0), ("paced", 0.001)):
                for variant, endpoints in (("today", None), ("ros2", ros)):
                    publisher.ros2 = endpoints
                    publish = publisher.pose
                    with CpuClock() as c:
                        for step in batch:
                            publish(step)
                            if pause:
                                time.sleep(pause)
                    out.setdefault(f"{mode}.{variant}", []).append(c.process / n * 1e6)
            for name, variant, fn in encoders(ros):
                with CpuClock() as c:
                    for step in batch:
                        fn(step)
                out.setdefault(f"encode.{name}.{variant}", []).append(c.thread / n * 1e6)
        publisher.ros2 = None
        for mode in ("max", "paced"):
            today, ros2 = out[f"{mode}.today"], out[f"{mode}.ros2"]
            note = "process CPU / pose" + (", back to back" if mode == "max" else ", one pose per ms")
            rep.figure(f"publish.today.{mode}.cpu_per_pose", today, "us", note=note + ": pose JSON + amr odom")
            rep.figure(f"publish.ros2.{mode}.cpu_per_pose", ros2, "us", note=note + ": + odom, tf, joint_states")
            rep.figure(f"publish.ros2_extra.{mode}.cpu_per_pose", [r - t for r, t in zip(ros2, today, strict=True)],
                       "us", note="what the ROS 2 topics add")
            rep.figure(f"ratio.{mode}.ros2_over_today", [r / t for r, t in zip(ros2, today, strict=True)], "x")
        for name in ("odometry", "tf", "joint_states"):
            old, new = out[f"encode.{name}.rosbags"], out[f"encode.{name}.compiled"]
            rep.figure(f"encode.{name}.rosbags", old, "us", note="OLD: fields set on a rosbags message + "
                       "serialize_cdr, thread CPU")
            rep.figure(f"encode.{name}.compiled", new, "us", note="NEW: compiled encoder write (pack_into)")
            rep.figure(f"encode.{name}.ratio", [o / max(1e-9, w) for o, w in zip(old, new, strict=True)], "x",
                       note="rosbags over compiled, same run")
        await asyncio.sleep(0.3)
        counts = (await peer.ask("r"))["counts"]
        rep.figure("check.received", sum(counts.values()), "samples",
                   note=f"by the subscriber process, of {args.runs * 2 * n * (2 + 5)} puts")
    finally:
        if peer is not None:
            await peer.close()
        ros.close()
        zio.close()
        session.close()
    rep.table("ros2: CPU per pose of the ROS 2 topics on top of today's publishing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
