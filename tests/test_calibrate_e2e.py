"""Both calibrations end to end: the bridge runs the configured robot (r = 0.1 m, b = 0.5 m) while the
firmware simulator on the same virtual bus moves the true one (left wheel 1 % larger, separation 2 % wider:
the simulator takes its geometry from its own config). Commands and poses go over Zenoh."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import time

import pytest

from amrbridge.can.recorder import CanRecorder
from amrbridge.cli import main
from amrbridge.cli.calibrate_cmd import guided_runs, relative, sides_of, umbmark_report
from amrbridge.config import load_config_text
from amrbridge.service import Bridge, State
from amrbridge.sim.firmware import Firmware
from tests.helpers import ROOT, free_port, test_config

pytestmark = pytest.mark.slow
TRUTH = {"left": 0.101, "right": 0.100, "wheel_separation": 0.51}


def truth_config(cfg):
    text = (ROOT / "amrbridge" / "data" / "default.yaml").read_text()
    text = text.replace("wheel_separation: 0.5 ", "wheel_separation: 0.51\n  wheels: [{name: left, radius: 0.101}]\n ")
    truth = dataclasses.replace(load_config_text(text), can=cfg.can)
    assert [w.radius for w in truth.drive.model.wheels] == [0.101, 0.1]
    return truth


class TruthPlant:
    """The firmware's plant with each step's true pose kept, stamped as the feedback frames that follow it."""

    def __init__(self, plant):
        self._plant = plant
        self.rows: list[tuple[float, float, float, float]] = []

    def step(self, dt: float) -> None:
        self._plant.step(dt)
        p = self._plant.truth_pose
        self.rows.append((time.time(), p.x, p.y, p.theta))

    def __getattr__(self, name):
        return getattr(self._plant, name)


async def running(bridge):
    runner = asyncio.create_task(bridge.run())
    end = time.monotonic() + 15
    while bridge.state is not State.RUNNING:
        assert time.monotonic() < end, bridge.last_error
        await asyncio.sleep(0.05)
    return runner


async def test_umbmark_guided_runs_recover_the_true_geometry():
    port = free_port()
    cfg = test_config(None, port=port)
    async with Firmware(truth_config(cfg)) as fw, Bridge(cfg) as bridge:
        runner = await running(bridge)
        starts = {}

        def ready(name):
            starts[name] = fw.truth_pose

        def measured(name, odometry):  # what the tape measure says: the true end in the true start frame
            s, e = starts[name], fw.truth_pose
            return relative((s.x, s.y, s.theta), (e.x, e.y, e.theta))[:2]

        args = argparse.Namespace(runs=1, with_straight=True, side=0.6, speed=0.8, turn_rate=2.0, robot=None,
                                  prefix=cfg.key_prefix, connect=[f"tcp/127.0.0.1:{port}"], zenoh_config=None)
        guided = await guided_runs(args, ready, measured)
        bridge.stop()
        await runner
    assert [r["run"] for r in guided.runs] == ["cw run 1/1", "ccw run 1/1", "straight"]
    # under odometric control the odometry closes the square (within centimetres on a loaded machine: the
    # controller stops late when its samples are late; the offsets are taken from where it stopped) ...
    for run in guided.runs[:2]:
        assert abs(run["odometry"][0]) < 0.05 and abs(run["odometry"][1]) < 0.05
    report = umbmark_report(cfg, sides_of(cfg.drive.model), guided.cw, guided.ccw, guided.straight, 0.6,
                            guided.runs, guided.straight_side)
    # ... while the robot did not: several centimetres, explained by E_d and E_b to a millimetre
    assert report["e_max_syst_before"] > 0.04
    assert report["e_max_syst_after"] < 0.002
    corrected = report["corrected"]
    assert corrected["radius"]["left"] == pytest.approx(TRUTH["left"], rel=1e-3)
    assert corrected["radius"]["right"] == pytest.approx(TRUTH["right"], rel=1e-3)
    assert corrected["wheel_separation"] == pytest.approx(TRUTH["wheel_separation"], rel=1e-3)


async def test_fit_on_a_recorded_run_recovers_the_true_geometry(tmp_path, capsys):
    import zenoh

    from amrbridge.transport.zenoh_config import loopback_config

    port = free_port()
    cfg = test_config(None, port=port)
    fw = Firmware(truth_config(cfg))
    fw.plant = truth = TruthPlant(fw.plant)
    log = tmp_path / "run.log"
    async with CanRecorder(log, cfg.can) as recorder, fw, Bridge(cfg) as bridge:
        runner = await running(bridge)
        session = await asyncio.to_thread(zenoh.open, loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
        pub = session.declare_publisher(f"{cfg.key_prefix}/cmd_vel")
        try:
            for vx, wz, seconds in ((0.6, 0.0, 2.5), (0.0, 1.5, 2.0), (0.5, 0.8, 3.0), (0.4, -1.0, 3.0),
                                    (0.0, -1.5, 1.5), (0.0, 0.0, 0.5)):
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    pub.put(json.dumps({"vx": vx, "wz": wz}))
                    await asyncio.sleep(0.05)
        finally:
            pub.undeclare()
            await asyncio.to_thread(session.close)
        bridge.stop()
        await runner
    assert recorder.frames > 1000
    csv = tmp_path / "truth.csv"
    rows = "".join(f"{t:.6f},{x:.12g},{y:.12g},{th:.12g}\n" for t, x, y, th in truth.rows[::2])
    csv.write_text("t,x,y,theta\n" + rows)
    code = main(["calibrate", "fit", "--log", str(log), "--truth", str(csv)])
    out, err = capsys.readouterr()
    assert code == 0, err
    p = json.loads(out)["parameters"]
    assert p["radius[left]"]["fitted"] == pytest.approx(TRUTH["left"], rel=1e-3)
    assert p["radius[right]"]["fitted"] == pytest.approx(TRUTH["right"], rel=1e-3)
    assert p["wheel_separation"]["fitted"] == pytest.approx(TRUTH["wheel_separation"], rel=1e-3)
