"""Setting the pose on a live bridge (issue 14 item 1): the ``…/set_pose`` queryable, ``RobotClient.set_pose`` and
``amrbridge pose --set/--reset``, on the in-process virtual bus with the simulator.

The robot drives straight while the pose is set: the poses published after the set must start at the set pose
and run along its heading at the speed the robot had before — checked by geometry from the published poses
themselves (a line through the set pose, the distance by the speed before the set times the stamps), not
against the estimator's own numbers — with ``seq`` going on unbroken."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import pytest

from amrbridge import Bridge, RobotClient
from amrbridge.service import State
from tests.helpers import free_port, query_set_pose, running_bridge, test_config, wait_for
from tests.test_bridge_e2e import Client

V = 0.3  # m/s straight ahead


async def keep_driving(client: Client, stop: asyncio.Event) -> None:
    payload = json.dumps({"vx": V, "vy": 0.0, "wz": 0.0})
    while not stop.is_set():
        client.cmd.put(payload)
        await asyncio.sleep(0.05)


async def test_poses_continue_from_the_set_pose_along_its_heading_with_seq_unbroken():
    port = free_port()
    cfg = test_config(port=port, cmd_vel_timeout=2.0)  # a starved test loop must not let the robot slow down
    x0, y0, theta0 = 2.0, -1.0, 2.0
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        client = await asyncio.to_thread(Client, port, cfg.key_prefix)
        stop = asyncio.Event()
        driver = asyncio.create_task(keep_driving(client, stop))
        try:
            await wait_for(lambda: bridge.state is State.RUNNING, 15, "running")
            before = await asyncio.to_thread(client.get, "status")
            # up to speed: the last 20 poses all at about V
            await wait_for(lambda: len(client.poses) > 30 and client.poses[-1]["vx"] > 0.95 * V, 15, "cruising")
            await asyncio.sleep(0.5)
            reply = await asyncio.to_thread(query_set_pose, client, json.dumps({"x": x0, "y": y0, "theta": theta0}),
                                              timeout=5.0)
            n_at_set = len(client.poses)
            await wait_for(lambda: len(client.poses) > n_at_set + 60, 15, "poses after the set")
            stop.set()
            await driver
            after = await asyncio.to_thread(client.get, "status")
        finally:
            stop.set()
            await asyncio.to_thread(client.close)
            bridge.stop()
            await runner

    assert reply["ok"] is True, reply
    assert reply["pose"] == {"x": x0, "y": y0, "theta": theta0} and reply["pose_resets"] == 1
    poses = list(client.poses)
    seqs = [p["seq"] for p in poses]
    # (a) seq strictly increasing across the set: the set restarted nothing
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)), seqs
    old = [p for p in poses if p["seq"] <= reply["seq"]]
    new = [p for p in poses if p["seq"] > reply["seq"]]
    assert len(old) > 30 and len(new) > 50
    # before: straight along x from the origin (heading 0; on a loaded machine the two wheels' setpoints now
    # and then reach the drives a tick apart, so a small drift is allowed)
    assert all(abs(p["y"]) < 0.01 and abs(p["theta"]) < 0.02 for p in old)

    def speed(a: dict, b: dict) -> float:  # from the published poses' own positions and stamps
        return math.hypot(b["x"] - a["x"], b["y"] - a["y"]) / (b["stamp"] - a["stamp"])

    def in_set_frame(p: dict) -> tuple[float, float, float]:  # along and across theta0 from the set pose
        dx, dy = p["x"] - x0, p["y"] - y0
        return (dx * math.cos(theta0) + dy * math.sin(theta0), -dx * math.sin(theta0) + dy * math.cos(theta0),
                math.remainder(p["theta"] - theta0, math.tau))

    v_before = speed(old[-6], old[-1])
    assert v_before > 0.8 * V  # cruising
    # (b) the first step after the set integrates the wheels' motion since the step before it, from the set
    # pose: the speed the robot had times that step's time, none lost and none counted twice (a step is 3 mm)
    along, across, turn = in_set_frame(new[0])
    assert along == pytest.approx(v_before * (new[0]["stamp"] - old[-1]["stamp"]), rel=0.1, abs=1e-3), new[0]
    assert abs(across) < 1e-3 and abs(turn) < 2e-3, new[0]
    # then along the set heading: forward all the way, off the line through the set pose by at most the distance
    # times the largest heading error, at the speed it had before
    cruise = new[:40]
    drift = max(abs(in_set_frame(p)[2]) for p in cruise)
    assert drift < 0.02
    previous = 0.0
    for p in cruise:
        along, across, _ = in_set_frame(p)
        assert along > previous and abs(across) <= along * math.sin(drift) + 1e-3, (p, along, across)
        previous = along
    assert speed(cruise[0], cruise[-1]) == pytest.approx(v_before, rel=0.1)
    # (c) …/status counted it once
    assert before["counters"]["pose_resets"] == 0 and after["counters"]["pose_resets"] == 1


async def test_robot_client_and_the_cli_set_and_reset_the_pose_and_name_refusals():
    port = free_port()
    cfg = test_config(port=port)
    endpoint = f"tcp/127.0.0.1:{port}"
    async with running_bridge(cfg) as bridge:
        async with RobotClient(endpoint) as robot:
            reply = await robot.set_pose(1.5, -0.25, 3 * math.pi / 2)
            assert reply is not None and reply["ok"] is True
            # theta wrapped into (−π, π]: 3π/2 is −π/2
            assert reply["pose"] == pytest.approx({"x": 1.5, "y": -0.25, "theta": -math.pi / 2})
            await wait_for(lambda: bridge.counters.poses > 0 and abs(bridge.pose.x - 1.5) < 1e-3, 5, "the set")
            refused = await robot.set_pose(2e7, 0.0, 0.0)  # beyond MAX_POSE_COORDINATE: the core's rule
            assert refused == {"ok": False, "reason": "range", "detail": refused["detail"]}
            assert "x" in refused["detail"]
            with pytest.raises(ValueError, match="theta"):
                await robot.set_pose(0.0, 0.0, math.nan)  # refused before it leaves the client
        cli = [sys.executable, "-m", "amrbridge", "pose", "--connect", endpoint]
        run = await asyncio.create_subprocess_exec(*cli, "--set=-1,2,90deg", stdout=subprocess.PIPE,
                                                   stderr=subprocess.PIPE)
        out, err = await asyncio.wait_for(run.communicate(), 60)
        assert run.returncode == 0, err.decode()
        printed = json.loads(out)
        assert printed["ok"] is True and printed["pose"] == pytest.approx({"x": -1.0, "y": 2.0,
                                                                           "theta": math.pi / 2})
        await wait_for(lambda: abs(bridge.pose.y - 2.0) < 1e-3, 5, "the CLI's set")
        run = await asyncio.create_subprocess_exec(*cli, "--reset", stdout=subprocess.PIPE,
                                                   stderr=subprocess.PIPE)
        out, err = await asyncio.wait_for(run.communicate(), 60)
        assert run.returncode == 0, err.decode()
        assert json.loads(out)["pose"] == {"x": 0.0, "y": 0.0, "theta": 0.0}
        await wait_for(lambda: math.hypot(bridge.pose.x, bridge.pose.y) < 1e-3, 5, "the reset")
        run = await asyncio.create_subprocess_exec(*cli, "--set=1e8,0,0", stdout=subprocess.PIPE,
                                                   stderr=subprocess.PIPE)
        out, err = await asyncio.wait_for(run.communicate(), 60)
        assert run.returncode == 1 and out == b"" and "refused (range)" in err.decode(), err.decode()
        counters = bridge.status_dict()["counters"]
    assert counters["pose_resets"] == 3 and counters["refused_poses"] == {"range": 2}
    # nothing answers once the bridge is gone: exit 1, naming the key
    run = await asyncio.create_subprocess_exec(sys.executable, "-m", "amrbridge", "pose", "--connect", endpoint,
                                               "--reset", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = await asyncio.wait_for(run.communicate(), 60)
    assert run.returncode == 1 and "error:" in err.decode()
