"""amrbridge.client: RobotClient against a real in-process bridge, and the session errors people meet."""

from __future__ import annotations

import asyncio
import json

import pytest

from amrbridge.cli import main
from amrbridge.client import RobotClient, Verdict, client_config, endpoints_of
from amrbridge.errors import LinkError
from amrbridge.service import Bridge
from tests.helpers import free_port, test_config
from tests.zenoh_security_helpers import open_router, router_acl_config


async def test_robot_client_commands_reads_poses_status_and_liveliness():
    port = free_port()
    cfg = test_config(port=port)
    assert endpoints_of(cfg) == [f"tcp/127.0.0.1:{port}"]
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        try:
            async with RobotClient(cfg) as robot:
                assert robot.prefix == cfg.key_prefix
                assert await robot.alive()
                status = await robot.status()
                assert status is not None and status["robot"] == cfg.robot.name
                verdict = await robot.drive(0.3, 0.0, 0.0, duration=1.0)
                assert verdict.outcome == "accepted" and verdict.accepted >= 1
                poses = []
                async for pose in robot.poses():
                    poses.append(pose)
                    if len(poses) >= 5:
                        break
                assert all(set(p) >= {"x", "y", "theta", "vx", "vy", "wz"} for p in poses)
                assert poses[-1]["x"] > 0.05  # it moved forward (vx > 0 along +x from the origin)
                assert abs(poses[-1]["y"]) < 0.02
                verdict = await robot.drive(0.0, 0.4, 0.0, duration=0.2)  # sideways: a wheel on an axle cannot
                assert verdict.outcome == "refused" and "infeasible" in verdict.refused
        finally:
            bridge.stop()
            await runner


async def test_unreachable_router_one_clear_line():
    port = free_port()
    with pytest.raises(LinkError, match=rf"nothing listens at tcp/127.0.0.1:{port} \(is the bridge"):
        async with RobotClient(f"tcp/127.0.0.1:{port}"):
            pass


def test_anonymous_client_against_the_acl_router_is_told_to_authenticate(capsys):
    router, port = open_router(router_acl_config)
    try:
        code = main(["pose", "--once", "--timeout", "1", "--connect", f"tcp/127.0.0.1:{port}"])
    finally:
        router.close()
    out, err = capsys.readouterr()
    assert code == 1 and out == ""
    assert err.count("\n") == 1, err  # no Rust log line before it
    assert err.startswith(f"error: the router at tcp/127.0.0.1:{port} refused the session: authentication")
    assert "--zenoh-config" in err


def test_remote_endpoint_is_accepted_with_a_warning_without_authentication():
    warnings: list[str] = []
    config = client_config(["tcp/192.0.2.7:7447"], warn=warnings.append)  # TEST-NET-1: never opened here
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/192.0.2.7:7447"]
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert len(warnings) == 1 and "not loopback" in warnings[0] and "authentication" in warnings[0]
    warnings.clear()
    client_config(["tcp/127.0.0.1:7447", "tcp/[::1]:7447"], warn=warnings.append)
    assert warnings == []


def test_remote_endpoint_with_credentials_gets_no_warning(tmp_path):
    f = tmp_path / "op.json5"
    f.write_text('{ transport: { auth: { usrpwd: { user: "operator", password: "x" } } } }\n')
    warnings: list[str] = []
    client_config(["tcp/192.0.2.7:7447"], f, warnings.append)
    assert warnings == []


def test_verdict_rule():
    before = {"counters": {"commands": 10, "stale_commands": 0, "refused_commands": {"cap": 2}, "bad_commands": {}},
              "state": "running", "checks": {"estop": False}}
    # 5 moving samples sent: 2 admitted + the zero, 3 refused as infeasible
    after = {"counters": {"commands": 13, "stale_commands": 0, "refused_commands": {"cap": 2, "infeasible": 3},
                          "bad_commands": {}}, "state": "running", "checks": {"estop": False}}
    v = Verdict.between(before, after, 5, matched=True)
    assert (v.outcome, v.accepted, v.refused) == ("accepted", 2, {"infeasible": 3})
    after["counters"]["commands"] = 11  # only the zero
    after["counters"]["refused_commands"] = {"cap": 2, "infeasible": 5}
    v = Verdict.between(before, after, 5, matched=True)
    assert (v.outcome, v.accepted, v.refused) == ("refused", 0, {"infeasible": 5})
    assert Verdict.between(before, {**after, "state": "estop"}, 5, matched=True).outcome == "estop"
    assert Verdict.between(before, None, 5, matched=True).outcome == "unknown"
    assert Verdict.between(before, after, 5, matched=False).outcome == "unmatched"


def test_operator_credentials_open_the_session_on_the_acl_router(capsys, tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    operator = root / "config" / "zenoh" / "client_operator.json5"
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{ transport: { auth: { usrpwd: { user: "operator", password: "not-it" } } } }\n')
    router, port = open_router(router_acl_config)
    try:
        ok = main(["pose", "--once", "--timeout", "0.5", "--connect", f"tcp/127.0.0.1:{port}",
                   "--zenoh-config", str(operator)])
        _, ok_err = capsys.readouterr()
        bad = main(["pose", "--once", "--timeout", "0.5", "--connect", f"tcp/127.0.0.1:{port}",
                    "--zenoh-config", str(wrong)])
        _, bad_err = capsys.readouterr()
    finally:
        router.close()
    assert ok == 1 and "no pose on amr/r1/pose within 0.5 s" in ok_err  # in, but no bridge publishes
    assert "refused the session" not in ok_err
    assert bad == 1 and "refused the session" in bad_err and bad_err.count("\n") == 1
