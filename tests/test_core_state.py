"""The bridge core's state machine on a fake clock: states and reasons, fault timers, the e-stop, the link,
what each tick sends. No bus, no asyncio, no private access (tests/core_drive.py is the drive)."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import can
import pytest

from amrbridge.can.protocol import CommandKind, compile_protocol
from amrbridge.service import Fault, FaultKey, Reason, State
from amrbridge.service.core import BridgeCore
from tests.core_drive import Clock, Drive, run, started
from tests.helpers import ROOT, test_config

MOVE = json.dumps({"vx": 0.3, "vy": 0.0, "wz": 0.0}).encode()


def make(name: str = "differential", **control) -> tuple[BridgeCore, Drive, Clock]:
    cfg = test_config(ROOT / "config" / f"{name}.yaml", **control)
    core = BridgeCore(cfg, compile_protocol(cfg.protocol))
    return core, Drive(core), Clock()


def test_start_wait_for_feedback_run():
    core, drive, clock = make()
    assert core.state is State.STOPPED and core.reason is None
    core.start(clock.t)
    assert (core.state, core.reason) == (State.STARTING, Reason.START)
    run(core, drive, clock, 0.1, feedback=False)  # no feedback yet: zero setpoints only
    assert core.state is State.STARTING and all(s == [0.0, 0.0] for s in map(drive.sent.speeds, range(5)))
    core.on_frames(drive.feedback(clock.t, 0.0), clock.t)  # the first set only baselines the encoders
    assert core.state is State.STARTING
    core.on_frames(drive.feedback(clock.t + 0.01, 0.01), clock.t + 0.01)
    assert (core.state, core.reason) == (State.RUNNING, Reason.FEEDBACK)
    assert core.status()["state"] == "running" and core.status()["state_reason"] == "feedback"


def test_entering_running_enables_the_drives_on_the_next_tick_and_again_after_a_fault():
    # ODrive (mecanum.yaml): a separate Set_Axis_State frame per axis
    core, drive, clock = make("mecanum")
    started(core, clock, drive)
    run(core, drive, clock, 0.1)
    assert drive.sent.enables == [(i, True) for i in range(4)]  # once, on the first running tick
    run(core, drive, clock, 0.5, feedback=False)  # feedback lost: fault
    assert core.state is State.FAULT
    run(core, drive, clock, 0.1)
    assert core.state is State.RUNNING and drive.sent.enables == [(i, True) for i in range(4)] * 2


def test_feedback_timeout_is_a_fault_per_wheel_and_recovery_is_running_again():
    core, drive, clock = make()
    started(core, clock, drive)
    timeout = core.config.control.feedback_timeout
    run(core, drive, clock, timeout - 0.05, feedback=False)  # not yet
    assert core.state is State.RUNNING
    run(core, drive, clock, 0.1, feedback=False)
    assert (core.state, core.reason) == (State.FAULT, Reason.FAULT)
    assert set(core.faults) == {FaultKey(Fault.FEEDBACK, "left"), FaultKey(Fault.FEEDBACK, "right")}
    assert core.status()["faults"].keys() == {"feedback:left", "feedback:right"}
    assert core.status()["checks"]["feedback_ok"] is False
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.1, feedback=False)
    assert drive.sent.speeds() == [0.0, 0.0]  # a command does not move a faulted robot
    run(core, drive, clock, 0.04)  # feedback back: the next tick recovers
    assert (core.state, core.reason) == (State.RUNNING, Reason.RECOVERED) and not core.faults


def test_heartbeat_loss_is_a_fault_even_with_encoder_feedback():
    core, drive, clock = make()
    drive.heartbeats = False
    started(core, clock, drive)
    run(core, drive, clock, core.config.control.heartbeat_timeout + 0.1)
    assert core.state is State.FAULT
    assert {k.kind for k in core.faults} == {Fault.HEARTBEAT}
    drive.heartbeats = True
    run(core, drive, clock, 0.1)
    assert core.state is State.RUNNING


def test_estop_latches_sends_at_once_and_only_a_clear_releases_it():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.2)
    assert drive.sent.speeds()[0] > 0
    frames = core.on_estop(b"anything", "text/plain", False)  # any sample engages
    drive.receive(frames)
    assert drive.sent.estops == 1 and drive.sent.speeds() == [0.0, 0.0]  # at once, not at the next tick
    assert (core.state, core.reason) == (State.ESTOP, Reason.ESTOP)
    for payload in (b'{"clear": false}', b'{"clear": "true"}', b"clear"):
        drive.receive(core.on_estop(payload, "application/json", False))
    assert core.state is State.ESTOP and core.counters.estops == 1  # engaged once, held
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.2)
    assert drive.sent.speeds() == [0.0, 0.0] and drive.sent.estops > 5  # e-stop frames every tick
    assert core.on_estop(b'{"clear": true}', "application/json", False) == []
    assert (core.state, core.reason) == (State.RUNNING, Reason.ESTOP_CLEARED)
    run(core, drive, clock, 0.2)
    assert drive.sent.speeds() == [0.0, 0.0]  # the command from before the e-stop does not resume motion
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.1)
    assert drive.sent.speeds()[0] > 0


def test_a_zenoh_delete_on_estop_engages_it():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_estop(b"", "", True)
    assert core.state is State.ESTOP


def test_a_fault_during_the_estop_is_recorded_and_shown_after_the_clear():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_estop(b"stop", "", False)
    run(core, drive, clock, 0.5, feedback=False)
    assert core.state is State.ESTOP and core.faults  # the e-stop wins
    core.on_estop(b'{"clear": true}', "", False)
    assert (core.state, core.reason) == (State.FAULT, Reason.ESTOP_CLEARED)


def test_link_down_and_up():
    core, drive, clock = make()
    started(core, clock, drive)
    run(core, drive, clock, 0.1)
    x = core.estimator.pose.x
    core.on_link_down("CAN bus failed: gone")
    assert (core.state, core.reason) == (State.FAULT, Reason.FAULT)
    assert core.status()["checks"]["bus_ok"] is False and core.status()["faults"]["bus"] == "CAN bus failed: gone"
    core.on_link_retry_failed("cannot open CAN bus virtual:x: no")
    assert core.last_error.startswith("cannot open")
    drive.pos = [p + 100.0 for p in drive.pos]  # the wheels moved while the link was down
    core.on_link_up()
    assert core.counters.reconnects == 1
    run(core, drive, clock, 0.1)
    assert core.state is State.RUNNING
    assert core.estimator.pose.x == pytest.approx(x, abs=1e-9)  # re-baselined: no jump


def test_shutdown():
    core, drive, clock = make()
    started(core, clock, drive)
    drive.receive(core.zero_frames() + core.disable_frames())
    core.shutdown()
    assert (core.state, core.reason) == (State.STOPPED, Reason.SHUTDOWN)
    assert drive.sent.speeds() == [0.0, 0.0]


def test_frames_never_cause_setpoints_and_garbage_is_counted():
    core, drive, clock = make()
    started(core, clock, drive)
    stamp = clock.t + 0.01
    good = drive.feedback(stamp, 0.01)
    bad = [can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, timestamp=m.timestamp,
                       data=bytes(m.data[:-1]) + bytes([m.data[-1] ^ 0xFF])) for m in good]  # CRC byte
    core.on_frames(bad + good + good, stamp)  # corrupted, then valid, then the same set again
    c = core.counters
    assert c.bad_frames["crc"] == len(bad)
    assert c.bad_frames["counter"] == len(good)  # the duplicate repeats every rolling counter
    assert c.setpoint_frames == 0 and not any(core.commanded)


def test_clock_steps_earn_no_bigger_step():
    # max_acceleration 1.5 m/s²: at most 0.03 m/s = 0.3 rad/s more per 20 ms tick, whatever the clock does
    cfg = test_config(ROOT / "config" / "differential.yaml")
    x = dataclasses.replace(cfg.limits.linear.x, max_acceleration=1.5)
    cfg = dataclasses.replace(cfg, limits=dataclasses.replace(
        cfg.limits, linear=dataclasses.replace(cfg.limits.linear, x=x)))
    core, clock = BridgeCore(cfg, compile_protocol(cfg.protocol)), Clock()
    drive = Drive(core)
    started(core, clock, drive)
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.1)
    before = drive.sent.speeds()[0]
    assert before == pytest.approx(1.5, abs=0.011)  # 5 ticks of 0.3 rad/s
    late = clock.advance(0.2)  # the loop stalled for 0.2 s: one period's worth, not 0.2 s
    core.on_cmd_vel(MOVE, "application/json", late)
    drive.receive(core.tick(late))
    assert drive.sent.speeds()[0] - before == pytest.approx(0.3, abs=0.011)
    back = late - 5.0  # the clock steps backwards: the smallest step, nothing raised
    drive.receive(core.tick(back))
    assert drive.sent.speeds()[0] - before == pytest.approx(0.3, abs=0.011)
    assert core.state is State.RUNNING


def test_state_is_assigned_in_one_place():
    """``state`` is initialised in BridgeCore.__init__ and changed only in BridgeCore._update_state (the shell
    and every tool only read it)."""
    places = []
    for path in sorted((ROOT / "amrbridge" / "service").glob("*.py")):
        tree = ast.parse(Path(path).read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef):
                continue
            for node in ast.walk(fn):
                targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
                for t in targets:
                    elts = t.elts if isinstance(t, ast.Tuple) else [t]
                    if any(isinstance(e, ast.Attribute) and e.attr == "state" for e in elts):
                        places.append((path.name, fn.name))
    assert places == [("core.py", "__init__"), ("core.py", "_update_state")], places


def test_commanded_kinds_are_setpoints_only_while_running():
    core, drive, clock = make("mecanum")
    core.start(clock.t)
    kinds = {core.protocol.decode_command(m).kind for m in core.tick(clock.t)}
    assert kinds == {CommandKind.SETPOINT}  # zero setpoints, no enable while starting
