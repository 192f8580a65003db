"""The shipped configs' limits: within what their (simulated) drives can do, and what they promise.

Expected values are derived from geometry here, not taken from the gate: the contact point P of a wheel at
distance l from the centre moves at v_P = v + ω × p in the robot frame, so its rate of change is bounded by
|a| + |α|·l; a wheel's rolling speed is (a projection of) v_P over r (over r·cos γ for a Swedish wheel), so
its angular acceleration is at most (|a| + |α|·l) / (r·|cos γ|).
"""

import math
from pathlib import Path

import numpy as np
import pytest

from amrbridge.config import load_config
from amrbridge.safety.gate import CommandGate

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [None, *sorted((ROOT / "config").glob("*.yaml"))]


def ident(p):
    return "embedded-default" if p is None else p.stem


def _axis_acceleration(axis) -> float:
    values = [axis.max_acceleration, axis.max_deceleration, axis.max_acceleration_reverse,
              axis.max_deceleration_reverse]
    given = [v for v in values if v is not None]
    return max(given) if given else math.inf


def _moves(model, unit) -> bool:
    return float(np.linalg.norm(model.project_feasible(unit))) > 1e-9


@pytest.mark.parametrize("path", CONFIGS, ids=ident)
def test_limits_are_set_and_within_the_simulated_drives(path):
    cfg = load_config(path)
    model, lim = cfg.drive.model, cfg.limits
    assert lim.max_wheel_speed is not None and lim.linear.x.max_velocity is not None
    a_x = _axis_acceleration(lim.linear.x)
    a_y = _axis_acceleration(lim.linear.y) if _moves(model, (0, 1, 0)) else 0.0
    alpha = _axis_acceleration(lim.angular.z) if _moves(model, (0, 0, 1)) else 0.0
    assert math.isfinite(a_x) and math.isfinite(a_y) and math.isfinite(alpha), "every motion has a limit"
    for w in model.wheels:
        worst = (math.hypot(a_x, a_y) + alpha * w.l) / (w.radius * abs(math.cos(w.gamma)))
        assert worst <= cfg.sim.max_acceleration, (w.name, worst)
    if model.steerable:
        assert lim.steering.max_rate is not None and lim.steering.max_rate <= cfg.sim.max_steering_rate


def test_embedded_default_big_command_from_rest_ramps_up():
    """Issue 11: {"vx": 9.99, "wz": 19.99} is a valid command (under safety.commands' caps) and used to put
    150 rad/s on the bus at once. With the default's limits every tick moves each wheel by at most the
    simulated drive's 20 rad/s² · dt, and never beyond max_wheel_speed."""
    cfg = load_config(None)
    assert abs(9.99) <= cfg.safety.commands.max_linear and abs(19.99) <= cfg.safety.commands.max_angular
    gate = CommandGate(cfg.drive.model, cfg.limits, cfg.safety)
    dt = 1.0 / cfg.control.control_rate
    prev = np.zeros(2)
    for _ in range(200):
        out = gate.step(np.array([9.99, 0.0, 19.99]), dt)
        assert out.refused is None
        assert np.all(np.abs(out.wheel_speeds - prev) <= cfg.sim.max_acceleration * dt + 1e-9)
        assert np.all(np.abs(out.wheel_speeds) <= cfg.limits.max_wheel_speed + 1e-9)
        prev = out.wheel_speeds
    # steady: both axes at their velocity limits (v = 1, ω = 2: wheels (1 ∓ 2·0.25)/0.1 = 5 and 15 rad/s)
    assert sorted(np.abs(prev)) == pytest.approx([5.0, 15.0])


def _refused_within(cfg, twist, ticks: int = 150) -> bool:
    gate = CommandGate(cfg.drive.model, cfg.limits, cfg.safety)
    return any(gate.step(np.array(twist), 0.02).refused is not None for _ in range(ticks))


def test_ackermann_example_cannot_turn_in_place_but_drives_its_tightest_curve():
    cfg = load_config(ROOT / "config" / "ackermann.yaml")
    lim = cfg.limits.steering
    assert _refused_within(cfg, (0.0, 0.0, 0.5), ticks=1)
    # the inner front wheel of a turn about a point R left of the rear axle centre: tan δ = wheelbase / (R − d/2);
    # at the limit angle R = wheelbase / tan(max_angle) + d/2. From rest, the ramps (each axis limited on its
    # own) must stay within that curvature too: a slightly wider curve is driven on every tick, forward and
    # backward, a tighter one is refused.
    wheelbase, track = cfg.drive.params["wheelbase"], cfg.drive.params["track_width"]
    radius = wheelbase / math.tan(lim.max_angle) + track / 2
    assert radius == pytest.approx(1.78, abs=0.01)
    for v in (0.5, 2.0, -1.0):
        for side in (1, -1):
            assert not _refused_within(cfg, (v, 0.0, side * abs(v) / (radius * 1.05))), (v, side)
    assert _refused_within(cfg, (0.5, 0.0, 0.5 / (radius * 0.9)))
