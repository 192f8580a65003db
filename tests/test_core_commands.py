"""Command admission and the command path in the core, on a fake clock: one feasibility rule at both places,
caps, the cmd_vel timeout, early ticks, refusals as enums."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrbridge.can.protocol import compile_protocol
from amrbridge.config import load_config_text
from amrbridge.safety import Refusal
from amrbridge.safety.config import Limits
from amrbridge.service import State
from amrbridge.service.core import BridgeCore
from tests.core_drive import Clock, Drive, run, started
from tests.helpers import ROOT, test_config

JSON = "application/json"


def cmd(vx: float, vy: float = 0.0, wz: float = 0.0) -> bytes:
    return json.dumps({"vx": vx, "vy": vy, "wz": wz}).encode()


def make(cfg, protocol=None) -> tuple[BridgeCore, Drive, Clock]:
    core = BridgeCore(cfg, protocol or compile_protocol(cfg.protocol))
    drive, clock = Drive(core), Clock()
    started(core, clock, drive)
    return core, drive, clock


def with_limits(cfg, **x):
    lx = dataclasses.replace(cfg.limits.linear.x, **x)
    return dataclasses.replace(cfg, limits=dataclasses.replace(
        cfg.limits, linear=dataclasses.replace(cfg.limits.linear, x=lx)))


def test_a_tiny_lateral_component_is_admitted_and_realised_on_every_tick():
    # The case: {"vx": 0.3, "vy": 5e-7} was counted valid, then refused on every tick (zero speeds).
    # Its sliding, √2 · 5e-7 m/s over two fixed wheels, is within 1e-3 · 0.3 m/s: admitted, and the gate
    # realises vx = 0.3 m/s, i.e. 3 rad/s on both wheels (r = 0.1 m)
    core, drive, clock = make(test_config())
    verdict = core.on_cmd_vel(cmd(0.3, 5e-7), JSON, clock.t)
    assert verdict.command is not None and verdict.refused is None
    run(core, drive, clock, 1.0, on_tick=lambda c, k: c.on_cmd_vel(cmd(0.3, 5e-7), JSON, k.t))
    assert not core.counters.refused_commands
    # the embedded default ramps at 1 m/s²: 0.3 m/s after 0.3 s (15 ticks), then it holds
    assert all(s == pytest.approx([3.0, 3.0], abs=0.006) for s in map(drive.sent.speeds, range(20, 50)))
    assert all(min(drive.sent.speeds(k)) > 0.0 for k in range(2, 50))  # never a zero (refused) tick


def unlimited(cfg):
    """The config without its limits (the embedded default ramps at 1 m/s²): the command's own speeds at once."""
    return dataclasses.replace(cfg, limits=Limits())


def test_a_clearly_lateral_command_is_refused_on_arrival_and_the_previous_one_stays():
    core, drive, clock = make(unlimited(test_config()))
    core.on_cmd_vel(cmd(0.3), JSON, clock.t)
    verdict = core.on_cmd_vel(cmd(0.3, 0.05), JSON, clock.t)  # 0.07 m/s of sliding: far outside 3e-4
    assert verdict.refused.reason is Refusal.INFEASIBLE and "'left'" in verdict.refused.detail
    assert core.counters.refused_commands == {"infeasible": 1}
    run(core, drive, clock, 0.1)
    assert drive.sent.speeds() == pytest.approx([3.0, 3.0], abs=0.006)


GENERIC = """
drive:
  type: generic
  wheels:
    - {name: left, type: fixed, alpha: 1.5708, l: 0.25, radius: 0.1, beta: 0}
    - {name: right, type: fixed, alpha: -1.5708, l: 0.25, radius: 0.1, beta: 3.1416}
protocol:
  profile: amr_drive
  wheels: {left: {node_id: 1}, right: {node_id: 2}}
"""


def test_hand_written_geometry_admits_and_realises_turning():
    # α written as 1.5708 (π/2 + 3.7e-6): a turn breaks the sliding constraints by ~1e-6 of its speed. The
    # old absolute 1e-9 refused every turning command; the scale-aware rule admits them, at both places
    base = test_config()
    cfg = dataclasses.replace(load_config_text(GENERIC), can=base.can, zenoh=base.zenoh)
    assert cfg.drive.model.infeasibility([0.3, 0.0, 1.0]) > 1e-9
    core, drive, clock = make(cfg)
    assert core.on_cmd_vel(cmd(0.3, 0.0, 1.0), JSON, clock.t).command is not None
    run(core, drive, clock, 0.2)
    # v ∓ ω·l over r: (0.3 − 0.25) / 0.1 = 0.5 and (0.3 + 0.25) / 0.1 = 5.5 rad/s (the right wheel's β = π
    # mounts it backwards: its setpoint has the opposite sign)
    left, right = drive.sent.speeds()
    assert (abs(left), abs(right)) == (pytest.approx(0.5, abs=0.006), pytest.approx(5.5, abs=0.006))
    assert not core.counters.refused_commands


CONFIGS = {n: test_config(ROOT / "config" / f"{n}.yaml")
           for n in ("differential", "skid_steer", "synchro", "tricycle", "ackermann", "steered", "mecanum")}
PROTOCOLS = {n: compile_protocol(cfg.protocol) for n, cfg in CONFIGS.items()}
speed = st.floats(-1.0, 1.0, allow_nan=False)
tiny = st.sampled_from([0.0, 1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 1e-2]) | st.floats(-1e-3, 1e-3)


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(sorted(CONFIGS)), v=st.tuples(speed, speed, speed), noise=st.tuples(tiny, tiny, tiny))
def test_admitted_on_arrival_means_never_refused_as_infeasible_on_a_tick(name, v, noise):
    """Feasible twists plus small noise, right at the tolerance's edge: whatever admission decides, the gate
    agrees (an admitted command is never refused as infeasible; a refused one never reaches the gate)."""
    cfg = CONFIGS[name]
    model = cfg.drive.model
    twist = model.project_feasible(np.array(v)) + np.array(noise)
    core, drive, clock = make(cfg, PROTOCOLS[name])
    verdict = core.on_cmd_vel(cmd(*twist), JSON, clock.t)
    run(core, drive, clock, 0.1)
    refused = core.counters.refused_commands
    if verdict.command is not None:
        assert refused.get("infeasible", 0) == 0, (name, twist)
    else:
        assert verdict.refused.reason is Refusal.INFEASIBLE and not any(core.commanded)


def test_caps_refuse_with_an_enum():
    core, _, clock = make(test_config())
    for payload in (cmd(10.5), cmd(0.0, 0.0, 21.0)):
        assert core.on_cmd_vel(payload, JSON, clock.t).refused.reason is Refusal.CAP
    assert core.counters.refused_commands == {"cap": 2} and core.command is None


def test_bad_payloads_are_counted_by_reason():
    core, _, clock = make(test_config())
    for payload in (b'{"vx": "fast"}', b'{"vx": NaN}', b"\x00\x01garbage", b"x" * 5000):
        assert core.on_cmd_vel(payload, JSON, clock.t).bad is not None
    assert sum(core.counters.bad_commands.values()) == 4 and core.command is None
    assert set(core.counters.bad_commands) <= {"too_large", "not_json", "schema", "not_finite", "cdr", "encoding"}


def test_a_flood_of_commands_is_latest_wins_and_one_setpoint_per_tick():
    core, drive, clock = make(unlimited(test_config()))
    for k in range(1000):
        core.on_cmd_vel(cmd(0.001 * k), JSON, clock.t)
    run(core, drive, clock, 0.02)
    assert core.counters.commands == 1000 and len(drive.sent.setpoints) == 1
    assert drive.sent.speeds() == pytest.approx([9.99, 9.99], abs=0.006)  # 0.999 m/s: the last one


@pytest.mark.parametrize("timeout", [0.0, 0.3])
def test_cmd_vel_timeout_zeroes_within_the_timeout_plus_a_period(timeout):
    core, drive, clock = make(test_config(cmd_vel_timeout=timeout))
    t0 = clock.t
    core.on_cmd_vel(cmd(0.3), JSON, t0)
    period = core.period
    ticks = []
    for _ in range(50):  # 1 s of ticks
        now = clock.advance(period)
        drive.receive(core.tick(now))
        core.on_frames(drive.feedback(now, period), now)
        ticks.append((now, drive.sent.speeds()[0]))
    moving = [t for t, s in ticks if s != 0.0]
    if timeout == 0.0:  # 0 disables the timeout, as in ros2_controllers: the last command holds
        assert len(moving) == len(ticks)
    else:
        assert moving and max(moving) - t0 <= timeout
        assert all(s == 0.0 for t, s in ticks if t - t0 > timeout + period)


def test_an_early_tick_and_the_next_share_the_acceleration_budget():
    # 1.5 m/s² → 0.03 m/s (0.3 rad/s) per 20 ms: an early tick 5 ms after a tick may add 0.075 rad/s, the
    # scheduled tick after it the remaining 0.225 rad/s
    core, drive, clock = make(with_limits(test_config(), max_acceleration=1.5))
    run(core, drive, clock, 0.04)
    t_tick = clock.t
    verdict = core.on_cmd_vel(cmd(1.0), JSON, t_tick + 0.005)
    assert verdict.wake and core.immediate_commands
    drive.receive(core.tick(t_tick + 0.005))
    assert drive.sent.speeds()[0] == pytest.approx(0.075, abs=0.006)
    drive.receive(core.tick(t_tick + core.period))
    assert drive.sent.speeds()[0] == pytest.approx(0.3, abs=0.006)


def test_no_wake_with_a_jerk_limit_or_when_not_running():
    core, _, clock = make(with_limits(test_config(), max_jerk=50.0, max_acceleration=5.0))
    assert not core.immediate_commands and not core.on_cmd_vel(cmd(0.2), JSON, clock.t).wake
    cfg = test_config()
    idle = BridgeCore(cfg, compile_protocol(cfg.protocol))
    idle.start(0.0)
    assert idle.state is State.STARTING and not idle.on_cmd_vel(cmd(0.2), JSON, 0.0).wake


def test_a_setpoint_the_dbc_cannot_carry_is_a_range_refusal_naming_the_wheel():
    # r = 1 cm: 4 m/s (within the caps) is 400 rad/s, VelocityCmd goes to ±327.67
    base = unlimited(test_config())
    cfg = dataclasses.replace(base, drive=dataclasses.replace(
        base.drive, model=type(base.drive.model)(
            tuple(dataclasses.replace(w, radius=0.01) for w in base.drive.model.wheels),
            base.drive.model.groups, base.drive.model.name)))
    core, drive, clock = make(cfg)
    core.on_cmd_vel(cmd(4.0), JSON, clock.t)
    run(core, drive, clock, 0.02)
    assert drive.sent.speeds() == [0.0, 0.0] and core.command is None  # a stop, not a clip
    assert core.counters.refused_commands == {"range": 1}
    assert "'left'" in core.last_error and "400 rad/s" in core.last_error


def test_refusal_detail_is_for_people_the_reason_for_counting():
    core, _, clock = make(test_config())
    refused = core.on_cmd_vel(cmd(0.0, 0.4), JSON, clock.t).refused
    assert refused.reason is Refusal.INFEASIBLE and str(refused).startswith("infeasible: ")
    assert math.isclose(core.model.infeasibility([0.0, 0.4, 0.0]), 0.4 * math.sqrt(2))


def test_last_error_has_a_source_and_an_age_and_clears_when_its_condition_clears():
    # a refused command sets it (source cmd_vel, aged by the core's clock); an admitted command clears it
    core, drive, clock = make(unlimited(test_config()))
    assert core.status()["last_error"] is None
    core.on_cmd_vel(cmd(0.3, 0.05), JSON, clock.t)  # sideways on a differential drive: refused
    err = core.status()["last_error"]
    assert err["source"] == "cmd_vel" and "refused" in err["text"]
    run(core, drive, clock, 0.5)  # no command: the error stays, 0.5 s older
    assert core.status()["last_error"]["age"] == pytest.approx(0.5, abs=0.03)
    core.on_cmd_vel(cmd(0.3), JSON, clock.t)
    assert core.status()["last_error"] is None
    # a corrupted frame sets it (source frame); the next odometry step clears it
    frames = drive.feedback(clock.advance(0.02), 0.02)
    bad = frames[0]
    bad.data = bytearray(bad.data)
    bad.data[-1] ^= 0xFF  # amr_drive's CRC no longer matches
    core.on_frames([bad], clock.t)
    assert core.status()["last_error"]["source"] == "frame"
    run(core, drive, clock, 0.1)
    assert core.status()["last_error"] is None
