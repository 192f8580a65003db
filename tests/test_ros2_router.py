"""Router mode (what ROS 2 nodes look for on tcp/localhost:7447) and the other way round: the bridge as a peer of
an existing router (rmw_zenohd), with config/ros2_rmw_zenohd.yaml."""

from __future__ import annotations

import asyncio
import dataclasses
import struct
import time

import pytest

from amrbridge import Bridge
from amrbridge.errors import ConfigError, LinkError
from amrbridge.service import State
from amrbridge.transport.zenoh_config import from_mapping, loopback_config, open_session
from tests.helpers import ROOT, free_port, poll_in_thread, test_config, wait_for
from tests.test_ros2_wire import at_rest

H_ODOM = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
H_TWIST = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def test_a_router_must_listen():
    with pytest.raises(ConfigError) as info:
        from_mapping({"mode": "router", "listen": []})
    assert info.value.path == "zenoh.listen" and "router mode needs at least one listen endpoint" in str(info.value)
    assert from_mapping({"mode": "router"}).listen == ("tcp/127.0.0.1:7447",)


def test_a_taken_router_port_says_what_to_do():
    port = free_port()
    first = open_session(loopback_config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        with pytest.raises(LinkError) as info:
            open_session(from_mapping({"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"]}))
        msg = str(info.value)
        assert "Address already in use" in msg and "rmw_zenohd" in msg and "config/ros2_rmw_zenohd.yaml" in msg
    finally:
        first.close()


async def test_the_bridge_as_a_peer_of_an_existing_router():
    """A plain zenoh router stands in for rmw_zenohd and a plain peer for a ROS node, both with rmw_zenoh's
    default session settings (gossip on, the peer listening on loopback port 0, no multicast); the bridge
    connects as config/ros2_rmw_zenohd.yaml does. Data does not go through the router: gossip tells the peers
    each other's loopback listener and they connect directly."""
    router_port = free_port()
    router = await asyncio.to_thread(open_session, from_mapping({"mode": "router",
                                                                 "listen": [f"tcp/127.0.0.1:{router_port}"]}))
    cfg = test_config(ROOT / "config" / "ros2_rmw_zenohd.yaml", cmd_vel_timeout=0.3)
    assert cfg.ros2.namespace == "/r1"
    shipped = from_mapping({"mode": "peer", "connect": [f"tcp/127.0.0.1:{router_port}"],
                            "listen": ["tcp/127.0.0.1:0"]})
    cfg = dataclasses.replace(cfg, zenoh=shipped)
    odom: list[bytes] = []
    try:
        node = await asyncio.to_thread(open_session, from_mapping({"mode": "peer", "listen": ["tcp/127.0.0.1:0"],
                                                                   "connect": [f"tcp/127.0.0.1:{router_port}"]}))
        sub = node.declare_subscriber(f"0/r1/odom/nav_msgs::msg::dds_::Odometry_/{H_ODOM}",
                                      lambda s: odom.append(s.payload.to_bytes()))
        try:
            async with Bridge(cfg, simulate=True) as bridge:
                runner = asyncio.create_task(bridge.run())
                try:
                    await wait_for(lambda: bridge.state is State.RUNNING and len(odom) > 10, 15, "odom via the router")
                    tokens = await poll_in_thread(
                        lambda: [str(r.ok.key_expr) for r in node.liveliness().get("@ros2_lv/0/**", timeout=5.0)
                                 if r.ok is not None],
                        lambda ts: any(t.endswith("/NN/%/%r1/amrbridge") for t in ts), 15, "the node's token")
                    cmd = b"\x00\x01\x00\x00" + struct.pack("<6d", 0.4, 0, 0, 0, 0, 0)  # a Twist, vx = 0.4
                    end = asyncio.get_running_loop().time() + 0.8
                    while asyncio.get_running_loop().time() < end:
                        node.put(f"0/r1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{H_TWIST}", cmd,
                                 attachment=struct.pack("<qqB16s", 1, time.time_ns(), 16, bytes(16)))
                        await asyncio.sleep(0.05)
                    await wait_for(lambda: bridge.estimator.pose.x > 0.05 and at_rest(bridge), 15, "moved, stopped")
                finally:
                    bridge.stop()
                    await runner
        finally:
            sub.undeclare()
            await asyncio.to_thread(node.close)
    finally:
        await asyncio.to_thread(router.close)
    assert any(t.endswith("/NN/%/%r1/amrbridge") for t in tokens), tokens
