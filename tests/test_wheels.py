"""Wheel constraint rows, checked against the geometry they come from (not against the formulas)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import (
    Wheel,
    WheelType,
    beta_from_heading,
    heading_from_beta,
    rolling_gain,
    rolling_row,
    sliding_row,
    wrap_angle,
)

angles = st.floats(-math.pi, math.pi)
lengths = st.floats(0.0, 2.0)
speeds = st.floats(-3.0, 3.0)


def mount_velocity(alpha, l, twist):
    """v_A = v_P + ω × p_A, written from scratch: p_A = l(cos α, sin α), ω = θ̇ ẑ."""
    vx, vy, wz = twist
    px, py = l * math.cos(alpha), l * math.sin(alpha)
    return np.array([vx - wz * py, vy + wz * px])


def rolling_dir(heading):
    return np.array([math.cos(heading), math.sin(heading)])


@settings(max_examples=200)
@given(alpha=angles, beta=angles, l=lengths, vx=speeds, vy=speeds, wz=speeds)
def test_standard_rows_are_projections_of_the_mount_velocity(alpha, beta, l, vx, vy, wz):
    w = Wheel("w", WheelType.STEERABLE, alpha=alpha, l=l, radius=0.1, beta=beta)
    twist = (vx, vy, wz)
    v = mount_velocity(alpha, l, twist)
    h = heading_from_beta(alpha, beta)
    e_roll = rolling_dir(h)
    e_slide = rolling_dir(h + math.pi / 2)
    assert rolling_row(w) @ twist == pytest.approx(v @ e_roll, abs=1e-12)
    assert sliding_row(w) @ twist == pytest.approx(v @ e_slide, abs=1e-12)


def test_differential_rows_match_the_seed():
    # Seed: α_l = 90°, β_l = 0 → ẋ − dθ̇ = r ψ̇_l, ẏ = 0; α_r = −90°, β_r = 180° → ẋ + dθ̇ = r ψ̇_r.
    d = 0.25
    left = Wheel("l", WheelType.FIXED, alpha=math.pi / 2, l=d, radius=0.1, beta=0.0)
    right = Wheel("r", WheelType.FIXED, alpha=-math.pi / 2, l=d, radius=0.1, beta=math.pi)
    np.testing.assert_allclose(rolling_row(left), [1, 0, -d], atol=1e-15)
    np.testing.assert_allclose(sliding_row(left), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rolling_row(right), [1, 0, d], atol=1e-15)
    np.testing.assert_allclose(sliding_row(right), [0, 1, 0], atol=1e-15)


@settings(max_examples=200)
@given(alpha=angles, beta=angles, l=lengths, gamma=st.floats(-1.2, 1.2), vx=speeds, vy=speeds, wz=speeds)
def test_swedish_rolling_row_splits_velocity_into_wheel_and_rollers(alpha, beta, l, gamma, vx, vy, wz):
    # The contact point moves as r·ψ̇ along the rolling direction plus a free roller speed s along the
    # roller's free direction n (⟂ to u = e_roll turned by γ). Solve v = rψ̇·e_roll + s·n for ψ̇, then the
    # rolling row must give r·ψ̇·cos γ.
    w = Wheel("s", WheelType.SWEDISH, alpha=alpha, l=l, radius=0.05, beta=beta, gamma=gamma)
    twist = (vx, vy, wz)
    v = mount_velocity(alpha, l, twist)
    h = heading_from_beta(alpha, beta)
    e_roll = rolling_dir(h)
    n = rolling_dir(h + gamma + math.pi / 2)
    r_psi, _s = np.linalg.solve(np.column_stack([e_roll, n]), v)
    assert rolling_row(w) @ twist == pytest.approx(r_psi * math.cos(gamma), abs=1e-9)
    assert rolling_gain(w) == pytest.approx(0.05 * math.cos(gamma))


@settings(max_examples=100)
@given(alpha=angles, beta0=angles, l=st.floats(0.1, 1.0), dc=st.floats(0.02, 0.3),
       vx=speeds, vy=speeds, wz=st.floats(-3.0, 3.0).filter(lambda w: abs(w) > 0.1))
def test_castor_sliding_includes_body_rotation(alpha, beta0, l, dc, vx, vy, wz):
    # Simulate the castor's contact point C = A + d_c·e_roll(β) in the *world* while the robot moves with a
    # constant twist and β changes at the rate inverse kinematics gives. C must not move sideways. The seed's
    # form (perpendicular speed = −d_c·β̇ only) would leave a sideways speed d_c·θ̇.
    w = Wheel("c", WheelType.CASTOR, alpha=alpha, l=l, radius=0.05, beta=beta0, offset=dc, measured=False)
    model = DriveModel(wheels=(w,))
    twist = np.array([vx, vy, wz])
    beta_rate = model.inverse(twist, castor_angles=[beta0]).castor_rates[0]

    def contact_world(t):
        theta = wz * t  # robot pose at t, starting at the origin: integrate the twist exactly
        if abs(wz) > 1e-12:
            px = (vx * math.sin(theta) + vy * (math.cos(theta) - 1)) / wz
            py = (vx * (1 - math.cos(theta)) + vy * math.sin(theta)) / wz
        else:
            px, py = vx * t, vy * t
        beta = beta0 + beta_rate * t
        heading = theta + heading_from_beta(alpha, beta)
        ax = px + l * math.cos(theta + alpha)
        ay = py + l * math.sin(theta + alpha)
        return np.array([ax + dc * math.cos(heading), ay + dc * math.sin(heading)]), heading

    h = 1e-6
    (c1, _), (_, head0), (c2, _) = contact_world(h), contact_world(0.0), contact_world(-h)
    v_c = (c1 - c2) / (2 * h)
    sideways = v_c @ rolling_dir(head0 + math.pi / 2)
    assert abs(sideways) < 1e-5
    # and the seed's version really is different: it ignores d_c·θ̇
    seed_rate = -float((sliding_row(w) - np.array([0, 0, dc])) @ twist) / dc
    assert abs(seed_rate - beta_rate) == pytest.approx(abs(wz), rel=1e-6)


@given(alpha=angles, heading=angles)
def test_heading_beta_roundtrip(alpha, heading):
    beta = beta_from_heading(alpha, heading)
    assert wrap_angle(heading_from_beta(alpha, beta) - heading) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    ({"radius": 0.0}, "radius"),
    ({"l": -1.0}, "l must be"),
    ({"alpha": float("nan")}, "alpha must be finite"),
    ({"type": WheelType.CASTOR}, "offset d_c > 0"),
    ({"type": WheelType.SWEDISH, "gamma": math.pi / 2}, "undriveable"),
    ({"gamma": 0.3}, "only for swedish"),
])
def test_invalid_wheels_are_refused(kwargs, message):
    base = {"name": "w", "type": WheelType.FIXED, "alpha": 0.0, "l": 0.2, "radius": 0.1}
    with pytest.raises(ValueError, match=message):
        Wheel(**{**base, **kwargs})


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
