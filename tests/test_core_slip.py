"""Slip checks in the core on a fake clock: check 4 on the tick, a `stop` that latches (until a clear, or
after `hold` seconds of passing), the wheel named in status; check 3 on a redundant drive."""

from __future__ import annotations

import dataclasses
import json

import pytest

from amrbridge.can.protocol import compile_protocol
from amrbridge.safety import Action, StopLatch
from amrbridge.safety.slip import SlipFlag
from amrbridge.service import Fault, FaultKey, Reason, State
from amrbridge.service.core import BridgeCore
from tests.core_drive import Clock, Drive, run, started
from tests.helpers import ROOT, test_config

JSON = "application/json"
CLEAR = b'{"clear": true}'


def cmd(vx: float, vy: float = 0.0, wz: float = 0.0) -> bytes:
    return json.dumps({"vx": vx, "vy": vy, "wz": wz}).encode()


def config(name: str = "differential", check: str = "tracking", **settings):
    cfg = test_config(ROOT / "config" / f"{name}.yaml")
    sc = cfg.safety
    return dataclasses.replace(cfg, safety=dataclasses.replace(
        sc, **{check: dataclasses.replace(getattr(sc, check), **settings)}))


def make(cfg, **drive) -> tuple[BridgeCore, Drive, Clock]:
    core = BridgeCore(cfg, compile_protocol(cfg.protocol))
    d, clock = Drive(core, **drive), Clock()
    started(core, clock, d)
    return core, d, clock


def keep_commanding(twist):
    return lambda core, clock: core.on_cmd_vel(cmd(*twist), JSON, clock.t)


def test_check_4_runs_on_the_tick_only_when_odometry_moved_on():
    # stale speeds after a feedback loss must not look like a stall (the feedback timeout is set long, so that
    # only the tracking check speaks)
    cfg = dataclasses.replace(config(action=Action.WARN), control=dataclasses.replace(
        test_config().control, feedback_timeout=30.0, heartbeat_timeout=30.0))
    core, drive, clock = make(cfg, locked={0, 1})  # both wheels read 0 whatever they are told
    window = cfg.safety.tracking.window
    core.on_cmd_vel(cmd(0.5), JSON, clock.t)  # 5 rad/s commanded, cmd_vel_timeout 0.5 s: re-sent
    run(core, drive, clock, 0.1, on_tick=keep_commanding((0.5, 0, 0)))
    run(core, drive, clock, 3 * window, feedback=False, on_tick=keep_commanding((0.5, 0, 0)))
    assert "tracking" not in core.flags  # no odometry step: no verdict
    run(core, drive, clock, 3 * window, on_tick=keep_commanding((0.5, 0, 0)))
    assert core.flags["tracking"].wheel in ("left", "right")
    assert core.state is State.RUNNING  # action warn: flagged, counted, still driving
    assert core.counters.slip["tracking"] == 1


def test_the_issues_case_a_locked_wheel_with_action_stop_stays_stopped():
    # --lock-wheel left, tracking action stop (the default), commanded straight on for 3 s: before, the robot
    # went stop → clear → go three times in 2 s and pivoted about the locked wheel. The stop now latches.
    cfg = config(action=Action.STOP)
    assert cfg.safety.tracking.hold is None  # the default: latched until a clear
    core, drive, clock = make(cfg, locked={0})
    run(core, drive, clock, 3.0, on_tick=keep_commanding((0.3, 0, 0)))
    moving = [k for k in range(len(drive.sent.setpoints)) if any(drive.sent.speeds(k))]
    assert moving, "never drove"
    trip = moving[-1] + 1
    assert moving == list(range(moving[0], trip))  # one stretch of motion, then zero for good
    assert trip * core.period < 1.0  # tripped after the 0.5 s window (+ spin-up), not at the end
    assert (core.state, core.reason) == (State.FAULT, Reason.FAULT)
    assert FaultKey(Fault.SLIP, "tracking") in core.faults
    slip = core.status()["checks"]["slip"]["tracking"]
    assert slip["wheel"] == "left" and slip["latched"] is True and "left" in slip["detail"]
    assert core.counters.slip["tracking"] == 1  # raised once, held
    # a clear releases it; the command from before does not resume motion, a fresh one does
    assert core.on_estop(CLEAR, JSON, False) == []
    assert (core.state, core.reason) == (State.RUNNING, Reason.ESTOP_CLEARED) and "tracking" not in core.flags
    run(core, drive, clock, 0.1)
    assert drive.sent.speeds() == [0.0, 0.0]
    run(core, drive, clock, 0.1, on_tick=keep_commanding((0.3, 0, 0)))
    assert drive.sent.speeds()[1] > 0


def test_hold_releases_after_the_check_passed_that_long_and_only_then():
    hold = 1.0
    core, drive, clock = make(config(action=Action.STOP, hold=hold), locked={0})
    run(core, drive, clock, 1.0, on_tick=keep_commanding((0.3, 0, 0)))
    assert core.state is State.FAULT
    t_trip = clock.t
    # at rest the check passes (the locked wheel follows zero) but feedback stops: no evaluation, no release
    run(core, drive, clock, 2 * hold, feedback=False)
    assert FaultKey(Fault.SLIP, "tracking") in core.faults and "tracking" in core.flags
    released = []
    run(core, drive, clock, 2 * hold,
        on_tick=lambda c, k: released.append(k.t) if not released and "tracking" not in c.flags else None)
    assert released, "never released"
    # ≥ hold after the first evaluation that passed; within hold + the time the expected speed takes to fall
    # from 3 rad/s to within 2 rad/s of 0 at 20 rad/s² (0.05 s) + a few ticks
    assert hold <= released[0] - (t_trip + 2 * hold) <= hold + 0.2
    assert core.state is State.RUNNING and not core.faults


def test_warn_and_limit_do_not_latch():
    core, drive, clock = make(config(action=Action.WARN), locked={0})
    run(core, drive, clock, 1.0, on_tick=keep_commanding((0.3, 0, 0)))
    assert core.state is State.RUNNING and core.flags["tracking"].wheel == "left"
    assert drive.sent.speeds()[1] == pytest.approx(3.0, abs=0.006)  # warn: still driving
    assert core.status()["checks"]["slip"]["tracking"]["latched"] is False
    drive.locked.clear()
    run(core, drive, clock, 0.5, on_tick=keep_commanding((0.3, 0, 0)))
    assert "tracking" not in core.flags  # the condition went away: so did the flag
    # limit: while flagged the command is scaled by limit_scale (3 → 1.5 rad/s, an error of 1.5 < the 2 rad/s
    # tolerance: the flag drops, full speed returns, and it trips again: not latched)
    core, drive, clock = make(config(action=Action.LIMIT), locked={0})
    run(core, drive, clock, 3.0, on_tick=keep_commanding((0.3, 0, 0)))
    right = {round(drive.sent.speeds(k)[1], 2) for k in range(len(drive.sent.setpoints))}
    assert {1.5, 3.0} <= right and core.state is State.RUNNING and core.counters.slip["tracking"] >= 2


def test_residual_check_with_action_stop_latches_too_on_a_redundant_drive():
    # CROMSCI: three steered wheels, one degree of freedom after the sliding constraints; a locked w2 reads 0
    # while the other two roll along the curve, so only leaving w2 out explains the residual: it is named
    cfg = config("steered", "residual", action=Action.STOP)
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, tracking=dataclasses.replace(cfg.safety.tracking, action=Action.WARN)))
    core = BridgeCore(cfg, compile_protocol(cfg.protocol))
    drive, clock = Drive(core, locked={1}), Clock()
    # the wheels already point along the curve (this fake drive steers instantly: a heading jump between two
    # encoder samples would be a transient residual of its own)
    drive.steer = list(core.model.inverse([0.3, 0.0, 0.2]).steering)
    started(core, clock, drive)
    run(core, drive, clock, 1.0, on_tick=keep_commanding((0.3, 0, 0.2)))
    assert core.state is State.FAULT and FaultKey(Fault.SLIP, "residual") in core.faults
    assert core.status()["checks"]["slip"]["residual"]["wheel"] == "w2"
    run(core, drive, clock, 1.0, on_tick=keep_commanding((0.3, 0, 0.2)))
    assert core.state is State.FAULT and drive.sent.speeds() == [0.0, 0.0, 0.0]


def test_stop_latch_rule():
    flag = SlipFlag("tracking", "left", -3.0, "stalled")
    latch = StopLatch(hold=None)
    assert latch.update(0.0, None) is None
    assert latch.update(1.0, flag) is flag
    assert latch.update(100.0, None) is flag  # no hold: only a clear releases it
    latch.clear()
    assert latch.update(101.0, None) is None
    timed = StopLatch(hold=0.5, max_gap=0.25)  # times in 1/8 s: exact in binary
    timed.update(0.0, flag)
    assert [timed.update(t, None) for t in (0.125, 0.25, 0.375)] == [flag] * 3  # 0.375 s of passing
    assert timed.update(0.5, flag) is flag  # failed again: the count restarts
    assert [timed.update(t, None) for t in (0.625, 0.75, 0.875)] == [flag] * 3  # 0.375 s
    assert timed.update(1.0, None) is None  # 0.5 s of passing since 0.5
    timed.update(2.0, flag)
    assert timed.update(2.25, None) is flag
    assert timed.update(3.0, None) is flag  # 0.75 s without an evaluation: not evidence, the count restarts
    assert timed.update(3.25, None) is flag and timed.update(3.5, None) is None  # 0.25 + 0.25 s
