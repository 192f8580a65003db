"""Safety rules (pure): axis limits, the command gate's stages, slip checks 3 and 4."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrbridge.config import load_config_text
from amrbridge.errors import ConfigError
from amrbridge.kinematics import drives
from amrbridge.safety import Action, AxisLimits, CommandGate, Infeasible, Limits, Safety, TrackingCheck
from amrbridge.safety.admission import Refusal
from amrbridge.safety.config import (
    AngularLimits,
    LinearLimits,
    SteeringLimits,
    TractionSettings,
)
from amrbridge.safety.gate import G
from amrbridge.safety.limits import limit, limit_acceleration, limit_jerk, limit_velocity
from amrbridge.safety.slip import redundancy, residual_check

DT = 0.02


# ------------------------------------------------------------------------------------------- axis limits
def test_velocity_limit_and_mirrored_minimum():
    lim = AxisLimits(max_velocity=1.0)
    assert limit_velocity(2.0, lim) == 1.0
    assert limit_velocity(-2.0, lim) == -1.0  # min defaults to −max
    assert limit_velocity(-2.0, AxisLimits(max_velocity=1.0, min_velocity=-0.5)) == -0.5
    assert limit_velocity(5.0, AxisLimits()) == 5.0  # off


def test_acceleration_and_deceleration_forward_and_reverse():
    lim = AxisLimits(max_acceleration=1.0, max_deceleration=4.0, max_acceleration_reverse=0.5)
    # forward, speeding up: +1 m/s² · 0.02 s = +0.02
    assert limit_acceleration(1.0, 0.0, DT, lim) == pytest.approx(0.02)
    # forward, slowing down: 4 m/s² → 0.08 per period
    assert limit_acceleration(0.0, 1.0, DT, lim) == pytest.approx(0.92)
    # reverse, speeding up (more negative): 0.5 m/s² → 0.01
    assert limit_acceleration(-1.0, -0.5, DT, lim) == pytest.approx(-0.51)
    # reverse, slowing down: deceleration_reverse unset → forward deceleration (4 m/s²)
    assert limit_acceleration(0.0, -0.5, DT, lim) == pytest.approx(-0.42)


def test_jerk_limit():
    lim = AxisLimits(max_jerk=10.0)
    # previous acceleration 0 (v1 = v0 = 0); jerk ≤ 10 m/s³ → Δv ≤ 10·dt² = 0.004
    assert limit_jerk(1.0, 0.0, 0.0, DT, lim) == pytest.approx(0.004)


@settings(max_examples=200)
@given(v=st.floats(-5, 5), v0=st.floats(-2, 2), v1=st.floats(-2, 2))
def test_limited_values_respect_every_limit(v, v0, v1):
    lim = AxisLimits(max_velocity=1.5, max_acceleration=2.0, max_deceleration=3.0)
    out = limit(v, v0, v1, DT, lim)
    assert -1.5 - 1e-12 <= out <= 1.5 + 1e-12
    if abs(v0) <= 1.5:  # from a legal state the step is bounded by the larger of the two rates
        assert abs(out - v0) <= 3.0 * DT + 1e-12


def test_limits_yaml_uses_ros_names_and_null_means_off():
    base = "drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5}\n"
    cfg = load_config_text(base + "limits: {linear: {x: {max_velocity: 1.0, max_jerk: null}}, "
                                  "angular: {z: {max_acceleration: 3.0}}}\n")
    assert cfg.limits.linear.x.max_velocity == 1.0 and cfg.limits.linear.x.max_jerk is None
    assert cfg.limits.angular.z.max_acceleration == 3.0
    with pytest.raises(ConfigError, match=r"limits\.linear\.x\.max_velocitty"):
        load_config_text(base + "limits: {linear: {x: {max_velocitty: 1.0}}}\n")
    with pytest.raises(ConfigError, match="min_velocity 1.0 > max_velocity 0.5"):
        load_config_text(base + "limits: {linear: {x: {max_velocity: 0.5, min_velocity: 1.0}}}\n")


# ------------------------------------------------------------------------------------------- the gate
def gate(model, limits=None, safety=None):
    return CommandGate(model, limits or Limits(), safety or Safety())


def test_no_command_is_zero_and_resets():
    g = gate(drives.differential(0.1, 0.5))
    out = g.step(None, DT)
    assert not out.wheel_speeds.any() and out.refused is None


def test_infeasible_twist_rejected_or_projected():
    model = drives.differential(0.1, 0.5)
    out = gate(model).step(np.array([0.2, 0.3, 0.0]), DT)
    assert out.refused.reason is Refusal.INFEASIBLE and not out.wheel_speeds.any()
    assert "'left'" in out.refused.detail and "slide sideways" in out.refused.detail
    out = gate(model, safety=Safety(infeasible=Infeasible.PROJECT)).step(np.array([0.2, 0.3, 0.0]), DT)
    assert out.refused is None and "projected" in out.notes
    np.testing.assert_allclose(out.twist, [0.2, 0.0, 0.0], atol=1e-12)


def test_wheel_saturation_keeps_curvature():
    model = drives.differential(0.1, 0.5)
    g = gate(model, Limits(max_wheel_speed=10.0))
    out = g.step(np.array([2.0, 0.0, 2.0]), DT)  # right wheel would need (2 + 0.25·2)/0.1 = 25 rad/s
    assert np.max(np.abs(out.wheel_speeds)) == pytest.approx(10.0)
    assert out.twist[2] / out.twist[0] == pytest.approx(1.0)  # curvature ω/v unchanged
    assert "saturation" in out.notes


def test_traction_limits_centripetal_and_acceleration():
    model = drives.differential(0.1, 0.5)
    mu = 0.2
    g = gate(model, safety=Safety(traction=TractionSettings(mu=mu)))
    out = None
    for _ in range(200):  # ramp up under the acceleration limit
        out = g.step(np.array([2.0, 0.0, 2.0]), DT)
    v, w = out.twist[0], out.twist[2]
    assert v * w <= mu * G + 1e-9  # centripetal
    assert w / v == pytest.approx(1.0)  # curvature kept
    g2 = gate(model, safety=Safety(traction=TractionSettings(mu=mu)))
    first = g2.step(np.array([1.0, 0.0, 0.0]), DT)
    assert first.twist[0] <= mu * G * DT + 1e-12  # body acceleration ≤ μ g


def test_flagged_actions_limit_and_stop():
    model = drives.differential(0.1, 0.5)
    out = gate(model).step(np.array([0.4, 0.0, 0.0]), DT, flagged=(Action.LIMIT,))
    assert out.twist[0] == pytest.approx(0.2)
    out = gate(model).step(np.array([0.4, 0.0, 0.0]), DT, flagged=(Action.STOP,))
    assert not out.wheel_speeds.any()


def test_steering_rate_limit_and_speed_reduction():
    model = drives.steered(0.1, 0.4)
    g = gate(model, Limits(steering=SteeringLimits(max_rate=1.0)))
    out = g.step(np.array([0.0, 0.5, 0.0]), DT)  # sideways: every wheel must turn to +90° (or flip)
    # the wheels turn at most 1 rad/s · 0.02 s per period, and drive at cos(error) of their speed
    assert np.all(np.abs(out.steering) <= 0.02 + 1e-12)
    assert np.all(np.abs(out.wheel_speeds) < 0.05 * 5.0)
    for _ in range(200):
        out = g.step(np.array([0.0, 0.5, 0.0]), DT)
    np.testing.assert_allclose(np.abs(out.steering), math.pi / 2, atol=1e-9)
    np.testing.assert_allclose(np.abs(out.wheel_speeds), 5.0, atol=1e-9)


def test_steering_angle_limits_refuse_unreachable_headings():
    model = drives.ackermann(0.15, 1.0, 0.7)
    g = gate(model, Limits(steering=SteeringLimits(min_angle=-0.5, max_angle=0.5)))
    ok = g.step(np.array([1.0, 0.0, 0.2]), DT)
    assert ok.refused is None
    tight = g.step(np.array([0.2, 0.0, 2.0]), DT)  # ICR inside the track: front wheels near ±90°
    assert tight.refused is not None and tight.refused.reason is Refusal.STEERING
    assert "outside" in tight.refused.detail
    assert not tight.wheel_speeds.any()


def test_axis_limits_in_the_gate():
    lim = Limits(linear=LinearLimits(x=AxisLimits(max_velocity=0.5, max_acceleration=1.0)),
                 angular=AngularLimits(z=AxisLimits(max_velocity=1.0)))
    g = gate(drives.differential(0.1, 0.5), lim)
    xs = [g.step(np.array([2.0, 0.0, 3.0]), DT).twist for _ in range(60)]
    assert xs[0][0] == pytest.approx(0.02)  # 1 m/s² · 0.02 s
    assert xs[-1][0] == pytest.approx(0.5) and xs[-1][2] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------- slip checks
def test_residual_check_names_the_slipping_wheel():
    model = drives.steered(0.1, 0.4)
    assert redundancy(model) == 2  # sliding rows fix 2 of 3 DOF; 3 rolling rows measure the last one
    inv = model.inverse([0.4, 0.1, 0.3])
    speeds = inv.wheel_speeds.copy()
    speeds[2] *= 1.6  # wheel w3 spins 60 % too fast
    fk = model.forward(speeds, inv.steering)
    flag = residual_check(model, speeds, inv.steering, fk.residual, 0.05)
    assert flag is not None and flag.wheel == "w3"
    ok = model.forward(inv.wheel_speeds, inv.steering)
    assert residual_check(model, inv.wheel_speeds, inv.steering, ok.residual, 0.05) is None


def test_residual_check_on_mecanum_sees_slip_but_cannot_name_it():
    model = drives.mecanum(0.05, 0.5, 0.5)
    assert redundancy(model) == 1
    speeds = model.inverse([0.3, 0.2, 0.1]).wheel_speeds
    speeds[0] += 3.0
    fk = model.forward(speeds)
    flag = residual_check(model, speeds, None, fk.residual, 0.05)
    assert flag is not None and flag.wheel is None


def test_differential_has_no_redundancy():
    assert redundancy(drives.differential(0.1, 0.5)) == 0


def test_tracking_check_needs_the_error_to_last_the_window():
    tc = TrackingCheck(("left", "right"), tolerance=1.0, window=0.5)
    cmd = np.array([5.0, 5.0])
    meas = np.array([5.0, 0.0])  # right wheel locked
    assert tc.update(0.0, cmd, meas) == []
    assert tc.update(0.4, cmd, meas) == []
    flags = tc.update(0.6, cmd, meas)
    assert [f.wheel for f in flags] == ["right"] and "stall" in flags[0].detail
    assert tc.update(0.7, cmd, np.array([5.0, 4.5])) == []  # recovered within tolerance


def test_tracking_check_allows_a_healthy_spin_up():
    # command step 0 → 20 rad/s; the wheel follows at 20 rad/s² (1 s to reach it): not slip
    tc = TrackingCheck(("w",), tolerance=1.0, window=0.3, acceleration=20.0)
    flags = []
    for k in range(150):
        t = k * 0.01
        flags += tc.update(t, np.array([20.0]), np.array([min(20.0, 20.0 * t)]))
    assert flags == []
    # the same wheel stuck at 0 is flagged
    tc.reset()
    flags = [f for k in range(150) for f in tc.update(k * 0.01, np.array([20.0]), np.array([0.0]))]
    assert flags and flags[0].wheel == "w"


def test_residual_check_does_not_name_a_wheel_when_two_removals_explain_it():
    # CROMSCI, all headings 0, w2 reads 0 while w1 and w3 read 3 rad/s: without w2 the others agree on
    # vx = 0.3 m/s; without w1, w2 and w3 agree too (on vx 0.15, vy 0.087, wz 0.433: a turn about a point
    # off the robot). Both removals leave only rounding noise: a tie, so no wheel is named.
    model = drives.steered(0.1, 0.4)
    speeds, steering = np.array([3.0, 0.0, 3.0]), np.zeros(3)
    res = model.forward(speeds, steering).residual
    flag = residual_check(model, speeds, steering, res, 0.05)
    assert flag is not None and flag.wheel is None


def test_steering_a_wheel_measured_outside_the_limits_is_commanded_inside_them():
    # CROMSCI with limits ±1.0, wheels measured at 2.0 (e.g. at start-up): zero setpoints hold the nearer
    # limit 1.0, and a command turns them from there (3 rad/s · 0.02 s = 0.06 rad per period)
    model = drives.steered(0.1, 0.4)
    g = gate(model, Limits(steering=SteeringLimits(min_angle=-1.0, max_angle=1.0, max_rate=3.0)))
    g.headings = np.full(3, 2.0)
    np.testing.assert_allclose(g.step(None, DT).steering, 1.0)
    g.headings = np.full(3, 2.0)
    out = g.step(np.array([0.3, 0.0, 0.0]), DT)  # straight ahead: heading 0
    np.testing.assert_allclose(out.steering, 1.0 - 0.06, atol=1e-12)
    # 0.94 rad from its heading the wheel drives at cos(0.94) of its speed, along the command
    np.testing.assert_allclose(out.wheel_speeds, 3.0 * math.cos(0.94), atol=1e-9)
