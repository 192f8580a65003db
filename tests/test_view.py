"""The live view, checked from Foxglove's side: a plain WebSocket client speaking the Foxglove WebSocket
protocol (subprotocol ``foxglove.sdk.v1``: serverInfo, advertise, subscribe, binary message data) decodes what
``LiveView`` and ``amrbridge view`` serve. Protobuf messages are decoded with google.protobuf from the schema
the server advertises (a FileDescriptorSet), not with foxglove-sdk's own classes."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import struct
import sys
from pathlib import Path

import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
pb = pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from amrbridge.service import Bridge  # noqa: E402
from amrbridge.view.foxglove_view import LiveView  # noqa: E402
from tests.helpers import free_port, test_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 (the older servers: foxglove.websocket.v1)
TOPICS = {"/pose": "foxglove.PoseInFrame", "/path": "foxglove.PosesInFrame", "/tf": "foxglove.FrameTransforms",
          "/twist": None, "/wheels": None, "/status": None}


class FoxgloveClient:
    """The client half of the Foxglove WebSocket protocol, as far as a viewer needs it."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}  # topic → advertised channel
        self.by_sub: dict[int, dict] = {}
        self.classes: dict[str, type] = {}
        self.server_info: dict | None = None

    @classmethod
    async def connect(cls, url: str) -> FoxgloveClient:
        for _ in range(50):
            try:
                ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5)
                break
            except OSError:
                await asyncio.sleep(0.1)
        else:  # pragma: no cover
            raise AssertionError(f"no Foxglove server at {url}")
        assert ws.subprotocol == SUBPROTOCOL
        return cls(ws)

    async def until_advertised(self, topics, timeout: float = 15.0) -> None:
        async def loop() -> None:
            while not set(topics) <= set(self.channels):
                msg = await self.ws.recv()
                if isinstance(msg, str):
                    self._text(json.loads(msg))
        await asyncio.wait_for(loop(), timeout)

    def _text(self, m: dict) -> None:
        if m["op"] == "serverInfo":
            self.server_info = m
        elif m["op"] == "advertise":
            for ch in m["channels"]:
                self.channels[ch["topic"]] = ch

    async def subscribe(self, topics) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            ch = self.channels[topic]
            self.by_sub[i] = ch
            subs.append({"id": i, "channelId": ch["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def decode(self, ch: dict, payload: bytes):
        if ch["encoding"] == "json":
            return json.loads(payload)
        assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
        name = ch["schemaName"]
        if name not in self.classes:
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            self.classes[name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        return self.classes[name].FromString(payload)

    async def messages(self, wanted: dict, timeout: float = 15.0) -> dict[str, list]:
        """Collect decoded messages per topic until each topic in *wanted* has that many."""
        got: dict[str, list] = {t: [] for t in wanted}

        async def loop() -> None:
            while any(len(got[t]) < n for t, n in wanted.items()):
                msg = await self.ws.recv()
                if isinstance(msg, str):
                    self._text(json.loads(msg))
                    continue
                assert msg[0] == 0x01  # MessageData
                sub, _log_time = struct.unpack_from("<IQ", msg, 1)
                ch = self.by_sub[sub]
                if ch["topic"] in got:
                    got[ch["topic"]].append(self.decode(ch, msg[13:]))
        await asyncio.wait_for(loop(), timeout)
        return got


async def test_live_view_advertises_and_serves_decodable_messages():
    with LiveView(port=0) as view:
        assert view.url.startswith("ws://127.0.0.1:")
        client = await FoxgloveClient.connect(view.url)
        try:
            await client.until_advertised(TOPICS)
            for topic, schema in TOPICS.items():
                ch = client.channels[topic]
                if schema is None:
                    assert ch["encoding"] == "json"
                else:
                    assert ch["schemaName"] == schema
            await client.subscribe(TOPICS)
            await asyncio.sleep(0.2)  # the server learns of the subscriptions
            theta = 2.0
            view.on_pose({"x": 1.5, "y": -0.25, "theta": theta, "vx": 0.3, "vy": 0.0, "wz": 0.5})
            view.on_pose({"x": 1.6, "y": -0.25, "theta": theta, "vx": 0.3, "vy": 0.0, "wz": 0.5})
            view.on_pose({"x": 1.605, "y": -0.25, "theta": theta, "vx": 0.3, "vy": 0.0, "wz": 0.5})  # < 2 cm
            view.on_wheels([{"name": "left", "speed": 1.25, "position": 3.0, "steering": None, "age": 0.01},
                            {"name": "right", "speed": -1.5, "position": 4.0, "steering": None, "age": 0.02}])
            view.on_status({"state": "running", "last_error": None, "counters": {"commands": 3}})
            got = await client.messages({"/pose": 3, "/path": 2, "/tf": 3, "/twist": 3, "/wheels": 1,
                                         "/status": 1})
        finally:
            await client.ws.close()
    pose = got["/pose"][0]
    assert pose.frame_id == "odom"
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (1.5, -0.25, 0.0)
    q = pose.pose.orientation  # a yaw of θ about z: (0, 0, sin θ/2, cos θ/2)
    assert (q.x, q.y) == (0.0, 0.0)
    assert q.z == pytest.approx(math.sin(theta / 2)) and q.w == pytest.approx(math.cos(theta / 2))
    tf = got["/tf"][0].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("odom", "base_link")
    assert tf.translation.x == 1.5 and tf.rotation.z == pytest.approx(math.sin(theta / 2))
    assert [len(p.poses) for p in got["/path"]] == [1, 2]  # the third pose moved 5 mm: no new path point
    assert got["/path"][1].poses[1].position.x == pytest.approx(1.6)
    assert got["/twist"][0] == {"vx": 0.3, "vy": 0.0, "wz": 0.5}
    assert got["/wheels"][0]["left"] == {"speed": 1.25, "position": 3.0, "steering": None, "age": 0.01}
    assert got["/wheels"][0]["right"]["speed"] == -1.5
    assert got["/status"][0]["state"] == "running"


async def test_amrbridge_view_serves_a_running_bridge():
    """``amrbridge view`` as its own process against an in-process bridge + simulator driven forward."""
    port = free_port()
    cfg = test_config(port=port)
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "amrbridge", "view", "--port", "0", "--connect", f"tcp/127.0.0.1:{port}",
            "--prefix", cfg.key_prefix, "--duration", "60", cwd=ROOT,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        try:
            line = (await asyncio.wait_for(proc.stderr.readline(), 30)).decode()
            m = re.search(r"Foxglove at (ws://127\.0\.0\.1:\d+)", line)
            assert m, line
            client = await FoxgloveClient.connect(m.group(1))
            try:
                await client.until_advertised(TOPICS)
                await client.subscribe(TOPICS)
                from amrbridge.client import RobotClient

                async with RobotClient(cfg) as robot:
                    drive = asyncio.create_task(robot.drive(0.4, 0.0, 0.0, duration=1.0))
                    got = await client.messages({"/pose": 20, "/wheels": 1, "/status": 1, "/path": 2})
                    assert (await drive).outcome == "accepted"
                    odom_x = bridge.pose.x  # stopped (the zero came with the verdict's wait): it stays put
                    late = []  # read on through the backlog until the stopped pose comes (bounded)
                    for _ in range(3000):
                        late += (await client.messages({"/pose": 1}))["/pose"]
                        if abs(late[-1].pose.position.x - odom_x) < 0.02:
                            break
            finally:
                await client.ws.close()
        finally:
            proc.terminate()
            await asyncio.wait_for(proc.wait(), 30)
            bridge.stop()
            await runner
    assert proc.returncode in (0, -15)
    assert all(p.frame_id == "odom" for p in got["/pose"])
    assert odom_x > 0.2  # 0.4 m/s for 1 s along +x, less the ramp (1 m/s²) and the stop
    assert late[-1].pose.position.x == pytest.approx(odom_x, abs=0.02)  # what Foxglove sees is the odometry
    assert set(got["/wheels"][0]) == {"left", "right"}
    assert got["/status"][0]["robot"] == cfg.robot.name
