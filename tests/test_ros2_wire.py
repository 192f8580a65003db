"""The bridge on the wire as a ROS 2 node, seen by a plain zenoh session that knows only rmw_zenoh's format:
keys, liveliness tokens, attachments and CDR (decoded by rosbags) — and cmd_vel from the ROS keys taking the
JSON key's path, refusals and counters included.

Expected keys and tokens are written out here from rmw_zenoh's rules (docs/design.md), hashes from the issue."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct
import threading
import time
from collections.abc import Callable

import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from amrbridge import Bridge
from amrbridge.service import State
from amrbridge.transport.zenoh_config import loopback_config
from tests.helpers import free_port, poll_in_thread, test_config, wait_for

TS = get_typestore(Stores.ROS2_JAZZY)
H_ODOM = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
H_TF = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
H_JS = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
H_TWIST = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
H_STAMPED = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
# rosbags' and ros2_pyterfaces' own hashing agree on it (tests/test_ros2_set_pose.py)
H_POSE = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"
# domain 3, namespace /r1, node amrbridge; tf stays absolute
KEYS = {"odom": f"3/r1/odom/nav_msgs::msg::dds_::Odometry_/{H_ODOM}",
        "tf": f"3/tf/tf2_msgs::msg::dds_::TFMessage_/{H_TF}",
        "joint_states": f"3/r1/joint_states/sensor_msgs::msg::dds_::JointState_/{H_JS}"}
CMD_TWIST = f"3/r1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{H_TWIST}"
CMD_STAMPED = f"3/r1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/{H_STAMPED}"


def ros_config(port: int, **ros2):
    cfg = test_config(port=port, cmd_vel_timeout=0.3)
    return dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, mode="router"),
                               ros2=dataclasses.replace(cfg.ros2, enabled=True, **ros2))




class RosPeer:
    """A plain zenoh peer of the bridge's router, as a ROS node's session would be."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(loopback_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
        self.samples: dict[str, list[tuple[bytes, bytes | None, int]]] = {k: [] for k in KEYS}
        self._lock = threading.Lock()
        self._recording = True
        self._subs = [self.session.declare_subscriber(key, lambda s, k=k: self._on(k, s)) for k, key in KEYS.items()]
        self.gid = bytes(range(16))
        self.seq = 0

    def _on(self, which: str, sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            if self._recording:
                self.samples[which].append((sample.payload.to_bytes(), att, time.time_ns()))

    def stop_recording(self) -> None:
        """Keep what arrived until now, on every key at one instant. Closing undeclares the subscribers one by
        one, and under load the later ones go on receiving for a while (seconds were seen) after the earlier
        ones stopped: without this cut, the last joint_states could be of a step whose odometry came after the
        odom subscriber had gone."""
        with self._lock:
            self._recording = False

    def count(self, which: str) -> int:
        with self._lock:
            return len(self.samples[which])

    def tokens(self) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get("@ros2_lv/**", timeout=5.0)
                      if r.ok is not None)

    def put(self, key: str, payload: bytes) -> None:
        """As an rmw_zenoh publisher puts: with the 33-byte attachment."""
        self.seq += 1
        self.session.put(key, payload, attachment=struct.pack("<qqB16s", self.seq, time.time_ns(), 16, self.gid))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def twist_stamped(vx: float, vy: float, wz: float) -> bytes:
    t = TS.types
    vec = t["geometry_msgs/msg/Vector3"]
    now = time.time()
    msg = t["geometry_msgs/msg/TwistStamped"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=int(now), nanosec=int(now % 1 * 1e9)), frame_id="base_link"),
        twist=t["geometry_msgs/msg/Twist"](linear=vec(x=vx, y=vy, z=0.0), angular=vec(x=0.0, y=0.0, z=wz)))
    return bytes(TS.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))


def twist(vx: float, vy: float, wz: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<6d", vx, vy, 0.0, 0.0, 0.0, wz)


async def drive(peer: RosPeer, key: str, payload: bytes | Callable[[], bytes], seconds: float) -> None:
    """Put ``payload`` every 50 ms (a callable is called each time: a TwistStamped's header stamp is its age)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.put(key, payload() if callable(payload) else payload)
        await asyncio.sleep(0.05)


def at_rest(bridge) -> bool:
    tw, est = bridge.firmware.truth_twist, bridge.estimator.twist
    return max(abs(tw.vx), abs(tw.wz), abs(est.vx), abs(est.wz)) < 1e-6


async def test_keys_tokens_attachments_and_cdr_as_a_ros_node_sees_them():
    port = free_port()
    cfg = ros_config(port, domain_id=3, namespace="/r1")
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        peer = await asyncio.to_thread(RosPeer, port)
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, 15, "running")
            (zid,) = [str(z) for z in peer.session.info.routers_zid()]
            tokens = await poll_in_thread(peer.tokens, lambda ts: sum(t.split("/")[2] == zid for t in ts) >= 7, 15,
                                          "the node's token and its six endpoints'")
            await drive(peer, CMD_STAMPED, lambda: twist_stamped(0.4, 0.0, 0.6), 1.5)  # a ROS node turning the robot
            await wait_for(lambda: at_rest(bridge), 15, "the robot at rest")
            n = {k: peer.count(k) for k in KEYS}
            await wait_for(lambda: all(peer.count(k) > n[k] + 5 for k in KEYS), 10, "samples at rest")
            pose = bridge.estimator.pose
        finally:
            peer.stop_recording()
            await asyncio.to_thread(peer.close)
            bridge.stop()
            await runner

    # ---- the graph: one node, three publishers, three subscriptions, every part as rmw_zenoh writes it
    ours = [t for t in tokens if t.split("/")[2] == zid]
    node = f"@ros2_lv/3/{zid}/0/0/NN/%/%r1/amrbridge"
    assert node in ours
    endpoints = {"/".join(t.split("/")[5:]): t.split("/")[4] for t in ours if t != node}
    qos, tf_qos = "1:2:1,10:,:,:,,", "1:2:1,100:,:,:,,"
    assert set(endpoints) == {
        f"MP/%/%r1/amrbridge/%r1%odom/nav_msgs::msg::dds_::Odometry_/{H_ODOM}/{qos}",
        f"MP/%/%r1/amrbridge/%tf/tf2_msgs::msg::dds_::TFMessage_/{H_TF}/{tf_qos}",
        f"MP/%/%r1/amrbridge/%r1%joint_states/sensor_msgs::msg::dds_::JointState_/{H_JS}/{qos}",
        f"MS/%/%r1/amrbridge/%r1%cmd_vel/geometry_msgs::msg::dds_::Twist_/{H_TWIST}/{qos}",
        f"MS/%/%r1/amrbridge/%r1%cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/{H_STAMPED}/{qos}",
        f"MS/%/%r1/amrbridge/%r1%set_pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{H_POSE}/{qos}"}
    ids = [int(e) for e in endpoints.values()]
    assert len(set(ids)) == 6 and 0 not in ids  # entity ids unique within the node, not the node's
    assert all(t.startswith(f"@ros2_lv/3/{zid}/0/") for t in ours)

    # ---- attachments: 33 bytes, sequence +1 per sample, a source time close to the receive time, one GID each
    gids = set()
    for which, samples in peer.samples.items():
        assert len(samples) > 50, which
        atts = [a for _, a, _ in samples]
        assert all(a is not None and len(a) == 33 and a[16] == 0x10 for a in atts), which
        seqs = [struct.unpack_from("<q", a)[0] for a in atts]
        assert seqs[0] >= 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs))), which
        for _, a, received in samples:
            stamp = struct.unpack_from("<q", a, 8)[0]
            assert -0.01e9 < received - stamp < 2e9, (which, received - stamp)  # put before received, recently
        (gid,) = {a[17:] for a in atts}
        gids.add(gid)
    assert len(gids) == 3

    # ---- CDR: rosbags decodes what the bridge sent; odometry, tf and wheel angles tell the same story
    odom = [TS.deserialize_cdr(p, "nav_msgs/msg/Odometry") for p, _, _ in peer.samples["odom"]]
    tf = [TS.deserialize_cdr(p, "tf2_msgs/msg/TFMessage") for p, _, _ in peer.samples["tf"]]
    js = [TS.deserialize_cdr(p, "sensor_msgs/msg/JointState") for p, _, _ in peer.samples["joint_states"]]
    last = odom[-1]
    assert (last.header.frame_id, last.child_frame_id) == ("odom", "base_link")
    assert last.pose.pose.position.x == pytest.approx(pose.x, abs=1e-9)
    theta = 2 * math.atan2(last.pose.pose.orientation.z, last.pose.pose.orientation.w)
    assert theta == pytest.approx(pose.theta, abs=1e-9) and theta > 0.5  # it turned
    assert list(last.pose.covariance[::7]) == list(cfg.drive.odometry.pose_covariance_diagonal)
    (tr,) = tf[-1].transforms
    assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
    assert (tr.transform.translation.x, tr.transform.translation.y) == pytest.approx((pose.x, pose.y), abs=1e-9)
    # each step puts odom, tf, joint_states in turn, and they arrive in that order; recording may stop between
    # two of them (stop_recording), so the last tf and joint_states are matched with the odometry of the same
    # step by stamp
    stamps = {(o.header.stamp.sec, o.header.stamp.nanosec) for o in odom}
    assert (tr.header.stamp.sec, tr.header.stamp.nanosec) in stamps
    j = js[-1]
    assert j.name == ["left_wheel_joint", "right_wheel_joint"]
    assert (j.header.stamp.sec, j.header.stamp.nanosec) in stamps
    # differential drive from rest: θ = r / b · (φ_right − φ_left), path length = r · (φ_left + φ_right) / 2
    r, b = 0.1, 0.5
    assert r / b * (j.position[1] - j.position[0]) == pytest.approx(pose.theta, abs=1e-6)
    assert list(j.velocity) == [0.0, 0.0]  # at rest


async def test_ros_cmd_vel_takes_the_json_path_refusals_and_counters_included():
    port = free_port()
    cfg = ros_config(port)  # root namespace, domain 0
    twist_key, stamped_key = (k.replace("3/r1/", "0/", 1) for k in (CMD_TWIST, CMD_STAMPED))
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        peer = await asyncio.to_thread(RosPeer, port)
        json_cmd = peer.session.declare_publisher(f"{cfg.key_prefix}/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON)
        c = bridge.counters
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, 15, "running")
            # each bad command, one at a time (latest wins), from the ROS keys and from the JSON key: the same
            # counter moves by one, and the robot does not move
            cases = [("cdr", stamped_key, b"\x00\x01\x00\x00garbage", None),
                     ("cdr", twist_key, b"\x00\x01\x00\x00" + b"\0" * 20, None),
                     ("not_finite", stamped_key, twist_stamped(math.nan, 0, 0), b'{"vx": NaN}'),
                     ("not_finite", twist_key, twist(0, 0, math.inf), b'{"wz": Infinity}'),
                     ("cap", stamped_key, twist_stamped(1e3, 0, 0), b'{"vx": 1000}'),
                     ("cap", twist_key, twist(0, 0, -1e3), b'{"wz": -1000}')]
            for reason, key, ros_payload, json_payload in cases:
                # a payload that does not decode is a bad command; one beyond the caps is refused (admission)
                counts = c.refused_commands if reason == "cap" else c.bad_commands
                before = counts[reason]
                peer.put(key, ros_payload)
                await wait_for(lambda r=reason, b=before, n=counts: n[r] == b + 1, 5, f"{reason} via {key}")
                if json_payload is not None:
                    json_cmd.put(json_payload)
                    await wait_for(lambda r=reason, b=before, n=counts: n[r] == b + 2, 5, f"{reason} via JSON")
            for key, payload in ((stamped_key, twist_stamped(0, 0.4, 0)), (twist_key, twist(0, 0.4, 0))):
                before = c.refused_commands["infeasible"]  # sideways on a differential drive
                peer.put(key, payload)
                await wait_for(lambda b=before: c.refused_commands["infeasible"] == b + 1, 5, f"infeasible via {key}")
            assert c.commands == 0
            assert at_rest(bridge) and bridge.estimator.pose.x == 0.0

            # a valid Twist moves the robot; when the commands stop, cmd_vel_timeout stops it
            await drive(peer, twist_key, twist(0.5, 0, 0), 0.8)
            assert c.commands > 5 and bridge.estimator.pose.x > 0.05
            await wait_for(lambda: at_rest(bridge), 15, "stop after cmd_vel_timeout")
            x_stop = bridge.estimator.pose.x

            # a flood: 3000 TwistStamped back to back. Latest wins (the rest is counted stale), and after it the
            # timeout still stops the robot. Each is stamped as it is put: a header stamp is the command's age, and
            # on a loaded machine the flood can last longer than cmd_vel_timeout (then its first stamp is too old
            # to move the robot, rightly)
            for _ in range(3000):
                peer.put(stamped_key, twist_stamped(0.3, 0, 0))
            await wait_for(lambda: at_rest(bridge) and bridge.estimator.pose.x > x_stop + 0.01, 15,
                           "motion, then the stop after the flood")
            assert c.stale_commands > 0
            status_counters = bridge.status_dict()["counters"]
        finally:
            json_cmd.undeclare()
            await asyncio.to_thread(peer.close)
            bridge.stop()
            await runner
    assert status_counters["bad_commands"] == {"cdr": 2, "not_finite": 4}
    assert status_counters["refused_commands"] == {"cap": 4, "infeasible": 2}


async def test_tokens_go_when_the_bridge_stops_and_ros2_off_declares_nothing():
    port = free_port()
    cfg = ros_config(port, domain_id=3, namespace="/r1")
    seen: dict[str, list[str]] = {}
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        peer = await asyncio.to_thread(RosPeer, port)
        sub = peer.session.liveliness().declare_subscriber(
            "@ros2_lv/**", lambda s: seen.setdefault(str(s.key_expr), []).append(str(s.kind)), history=True)
        try:
            await wait_for(lambda: len(seen) == 7, 10, "node + 6 endpoint tokens")
            await wait_for(lambda: all(peer.count(k) > 0 for k in KEYS), 10, "samples on the ROS keys")
        finally:
            bridge.stop()
            await runner
    try:
        await wait_for(lambda: all(kinds[-1].endswith("DELETE") for kinds in seen.values()), 10, "tokens removed")
    finally:
        sub.undeclare()
        await asyncio.to_thread(peer.close)
    # the same robot with ros2 disabled: no token, nothing on the ROS keys
    off = dataclasses.replace(cfg, ros2=dataclasses.replace(cfg.ros2, enabled=False))
    async with Bridge(off, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        peer = await asyncio.to_thread(RosPeer, port)
        try:
            await wait_for(lambda: bridge.state is State.RUNNING and bridge.counters.poses > 20, 15, "poses")
            assert await asyncio.to_thread(peer.tokens) == []
            assert all(peer.count(k) == 0 for k in KEYS)
        finally:
            await asyncio.to_thread(peer.close)
            bridge.stop()
            await runner


# ---- matching status: the listener's report is the one truth


class _RacingPublisher:
    """A zenoh publisher stand-in whose subscriber arrives just after the listener is declared: the listener
    hears of it on its own thread (``deliver``), and a read of ``matching_status`` racing that report returns
    the status from just before while the report lands."""

    def __init__(self) -> None:
        self.listeners: list[Callable] = []
        self.pending = True  # the subscriber's arrival, not yet reported

    def declare_matching_listener(self, cb):
        self.listeners.append(cb)
        return self

    def deliver(self) -> None:
        if self.pending:
            self.pending = False
            for cb in self.listeners:
                cb(type("MatchingStatus", (), {"matching": True})())

    @property
    def matching_status(self):
        self.deliver()
        return type("MatchingStatus", (), {"matching": False})()

    def undeclare(self) -> None:
        pass


class _Session:
    def __init__(self) -> None:
        self.publishers: list[_RacingPublisher] = []

    def declare_publisher(self, key, **_):
        self.publishers.append(_RacingPublisher())
        return self.publishers[-1]

    def declare_subscriber(self, key, cb):
        return _RacingPublisher()

    declare_queryable = declare_subscriber

    def liveliness(self):
        return type("Liveliness", (), {"declare_token": lambda _, key: _RacingPublisher()})()


def test_a_subscriber_that_comes_while_a_publisher_is_declared_is_not_lost():
    """A status read racing the listener must not overwrite its newer report (it did: odom and pose were then
    never put for a subscriber that came at start-up, until it left and came back)."""
    from amrbridge.ros2.endpoints import RosPublisher
    from amrbridge.ros2.keys import Qos
    from amrbridge.service.zenoh_io import ZenohEndpoints

    session = _Session()
    pub = RosPublisher(session, "k", "t", Qos())  # type: ignore[arg-type]
    zio = ZenohEndpoints(session, "amr/r")  # type: ignore[arg-type]
    zio.declare(on_cmd_vel=lambda *a: None, on_estop=lambda *a: None, status_reply=bytes, config_reply=bytes)
    for p in session.publishers:  # the listener thread runs
        p.deliver()
    assert pub.matched and zio.pose_matched and zio.odom_matched


def test_the_listener_alone_reports_a_subscriber_that_was_there_first():
    """zenoh reports the status at declaration through the listener: nothing else needs to read it."""
    from amrbridge.ros2.endpoints import RosPublisher
    from amrbridge.ros2.keys import Qos
    from amrbridge.service.zenoh_io import ZenohEndpoints
    from tests.helpers import wait_until

    port = free_port()
    router = zenoh.open(loopback_config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    peer = zenoh.open(loopback_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    subs = [peer.declare_subscriber(k, lambda s: None) for k in ("amr/r/pose", "amr/r/odom", "ros/odom")]
    try:
        probe = router.declare_publisher("ros/odom")
        assert wait_until(lambda: probe.matching_status.matching, 10)  # the subscribers are there first
        probe.undeclare()
        pub = RosPublisher(router, "ros/odom", "@ros2_lv/t", Qos())
        zio = ZenohEndpoints(router, "amr/r")
        zio.declare(on_cmd_vel=lambda *a: None, on_estop=lambda *a: None, status_reply=bytes, config_reply=bytes)
        assert wait_until(lambda: pub.matched and zio.pose_matched and zio.odom_matched, 10)
        pub.undeclare()
        zio.close()
    finally:
        for s in subs:
            s.undeclare()
        peer.close()
        router.close()
