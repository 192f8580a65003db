"""``amrbridge cmd`` against a real bridge (``Bridge(cfg, simulate=True)`` on its own virtual channel and
loopback port): the verdict it prints comes from the bridge's own counters and state.

The differential default refuses vy (a sliding constraint: the independent derivation is that a wheel on a
fixed axle cannot move sideways) and anything above ``safety.commands.max_linear``; an engaged e-stop latches.
"""

from __future__ import annotations

import asyncio
import json

import pytest

from amrbridge.cli import main
from amrbridge.service import Bridge
from tests.helpers import free_port, test_config


async def cli(capsys, *argv: str) -> tuple[int, dict, str]:
    code = await asyncio.to_thread(main, list(argv))
    out, err = capsys.readouterr()
    return code, (json.loads(out) if out.strip() else {}), err


@pytest.fixture
async def bridge():
    port = free_port()
    cfg = test_config(port=port)
    async with Bridge(cfg, simulate=True) as b:
        runner = asyncio.create_task(b.run())
        b.endpoint = f"tcp/127.0.0.1:{port}"  # type: ignore[attr-defined]
        try:
            yield b
        finally:
            b.stop()
            await runner


def argv(b, *extra: str) -> list[str]:
    return ["cmd", "--connect", b.endpoint, "--prefix", b.config.key_prefix, *extra]


async def test_accepted_command_exits_0(bridge, capsys):
    code, out, err = await cli(capsys, *argv(bridge, "--vx", "0.2", "--for", "0.3"))
    assert code == 0, err
    v = out["verdict"]
    assert v["outcome"] == "accepted" and v["accepted"] >= 1 and v["refused"] == {}
    assert out["matched"] is True


async def test_sideways_on_a_differential_drive_is_refused_exit_1(bridge, capsys):
    code, out, err = await cli(capsys, *argv(bridge, "--vy", "0.3", "--for", "0.3"))
    assert code == 1
    v = out["verdict"]
    assert v["outcome"] == "refused" and v["accepted"] == 0
    assert v["refused"].get("infeasible", 0) == out["sent"]  # every moving sample; the zero was admitted
    assert err.startswith("error: refused: infeasible ×") and err.count("\n") == 1


async def test_over_the_cap_is_refused(bridge, capsys):
    cap = bridge.config.safety.commands.max_linear
    assert cap is not None
    code, out, err = await cli(capsys, *argv(bridge, "--vx", f"{cap * 2:g}", "--for", "0.2"))
    assert code == 1
    assert out["verdict"]["outcome"] == "refused" and "cap" in out["verdict"]["refused"]


async def test_estopped_bridge_says_so(bridge, capsys):
    code, out, err = await cli(capsys, *argv(bridge, "--estop"))
    assert code == 0, err
    assert out["verdict"]["outcome"] == "estop" and out["verdict"]["state"] == "estop"
    code, out, err = await cli(capsys, *argv(bridge, "--vx", "0.2", "--for", "0.2"))
    assert code == 1
    assert out["verdict"]["outcome"] == "estop"
    assert err.startswith("error: the bridge is e-stopped") and "--clear-estop" in err
    code, out, err = await cli(capsys, *argv(bridge, "--clear-estop"))
    assert code == 0, err
    assert out["verdict"]["state"] != "estop"
    code, out, err = await cli(capsys, *argv(bridge, "--vx", "0.2", "--for", "0.2"))
    assert code == 0, err
    assert out["verdict"]["outcome"] == "accepted"


async def test_pose_goes_offline_when_the_bridge_stops(capsys):
    """The plain pose lines say live while the bridge runs and offline once its liveliness token is gone
    (stopping the bridge undeclares it); the clients's own session stays up (a router would, too)."""
    port = free_port()
    cfg = test_config(port=port)
    async with Bridge(cfg, simulate=True) as b:
        runner = asyncio.create_task(b.run())
        watch = asyncio.create_task(asyncio.to_thread(
            main, ["pose", "--timeout", "6", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", cfg.key_prefix]))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 4.0
        while b.counters.poses < 50 and loop.time() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # a few plain lines at ~5 per second
        b.stop()
        await runner
    code = await watch
    out, err = capsys.readouterr()
    assert code == 0, err
    links = [line.split()[0] for line in out.splitlines()]
    assert "link=live" in links
    assert links[-1] == "link=offline"
    assert links.index("link=live") < len(links) - 1
