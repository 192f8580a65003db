"""Tests for amrbridge.odometry: each expected value is derived in the comment next to it."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from amrbridge.errors import ProtocolError
from amrbridge.odometry import (
    SMALL_ANGLE,
    EncoderCounter,
    Integration,
    Pose2D,
    Twist2D,
    WheelOdometryInput,
    geometric_differential_step,
    integrate,
    integrate_many,
    normalize_angle,
    wrap_delta,
)

PI = math.pi
speeds = st.floats(-5.0, 5.0, allow_nan=False)
rates = st.floats(-10.0, 10.0, allow_nan=False)
durations = st.floats(1e-4, 2.0)
poses = st.builds(Pose2D, st.floats(-100.0, 100.0), st.floats(-100.0, 100.0), st.floats(-PI, PI))
twists = st.builds(Twist2D, speeds, speeds, rates)


def angle_diff(a: float, b: float) -> float:
    return (a - b + PI) % (2 * PI) - PI


def assert_pose(p: Pose2D, x: float, y: float, theta: float, tol: float = 1e-12) -> None:
    assert p.x == pytest.approx(x, abs=tol)
    assert p.y == pytest.approx(y, abs=tol)
    assert angle_diff(p.theta, theta) == pytest.approx(0.0, abs=tol)
    assert -PI < p.theta <= PI


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """a ⊕ b: the pose b given in a's frame, expressed in the world."""
    c, s = math.cos(a.theta), math.sin(a.theta)
    return Pose2D(a.x + c * b.x - s * b.y, a.y + s * b.x + c * b.y, a.theta + b.theta)


# --- angle wrapping -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (1e-300, 1e-300),  # tiny angles pass unchanged (math.remainder is exact)
        (PI, PI),  # (−π, π]: +π stays
        (-PI, PI),  # and −π becomes +π
        (3.5, 3.5 - 2 * PI),
        (-3.5, 2 * PI - 3.5),
        (7.0, 7.0 - 2 * PI),
        (-20.0, -20.0 + 6 * PI),
    ],
)
def test_normalize_angle(angle: float, expected: float) -> None:
    assert normalize_angle(angle) == pytest.approx(expected, abs=1e-15)


@given(st.floats(-1e6, 1e6))
def test_normalize_angle_range_and_congruence(a: float) -> None:
    r = normalize_angle(a)
    assert -PI < r <= PI
    assert math.sin(r) == pytest.approx(math.sin(a), abs=1e-9)
    assert math.cos(r) == pytest.approx(math.cos(a), abs=1e-9)


# --- integrate: worked examples -------------------------------------------------------------------------

R_Q = 2.0 / PI  # radius of the quarter circle driven at 1 m/s, π/2 rad/s for 1 s: R = v/ω


@pytest.mark.parametrize(
    ("pose", "twist", "dt", "method", "expected"),
    [
        # Straight ahead, 1 m/s for 2 s along x.
        (Pose2D(), Twist2D(1.0, 0.0, 0.0), 2.0, Integration.EXACT, (2.0, 0.0, 0.0)),
        # Facing +y (θ = π/2), forward is world +y.
        (Pose2D(0.0, 0.0, PI / 2), Twist2D(1.0, 0.0, 0.0), 1.0, Integration.EXACT, (0.0, 1.0, PI / 2)),
        # Holonomic sideways: vy = 1 m/s is world +y at θ = 0.
        (Pose2D(), Twist2D(0.0, 1.0, 0.0), 1.0, Integration.EXACT, (0.0, 1.0, 0.0)),
        # Spin on the spot: position unchanged, θ = 3 + 1 = 4 → 4 − 2π.
        (Pose2D(1.0, 2.0, 3.0), Twist2D(0.0, 0.0, 1.0), 1.0, Integration.EXACT, (1.0, 2.0, 4.0 - 2 * PI)),
        # Quarter circle left: centre (0, R), end (R, R) heading π/2.
        (Pose2D(), Twist2D(1.0, 0.0, PI / 2), 1.0, Integration.EXACT, (R_Q, R_Q, PI / 2)),
        # Sideways while turning: world velocity (−sin ωt, cos ωt) integrates to ((cos ω − 1)/ω, sin ω/ω)
        # = (−2/π, 2/π) for ω = π/2.
        (Pose2D(), Twist2D(0.0, 1.0, PI / 2), 1.0, Integration.EXACT, (-R_Q, R_Q, PI / 2)),
        # The same quarter circle, Euler: straight along the start heading, 1 m along x.
        (Pose2D(), Twist2D(1.0, 0.0, PI / 2), 1.0, Integration.EULER, (1.0, 0.0, PI / 2)),
        # RK2: straight along the mid heading π/4, 1 m → (√½, √½).
        (Pose2D(), Twist2D(1.0, 0.0, PI / 2), 1.0, Integration.RK2, (0.5**0.5, 0.5**0.5, PI / 2)),
    ],
)
def test_integrate_worked_examples(pose, twist, dt, method, expected) -> None:
    assert_pose(integrate(pose, twist, dt, method), *expected)


def test_integrate_seed_differential_drive_example() -> None:
    # Seed: θ = π/2, ξ̇_R = (3, 0, 1) gives ξ̇_W = (0, 3, 1); over a short dt the pose moves by ≈ ξ̇_W·dt.
    dt = 1e-6
    p = integrate(Pose2D(0.0, 0.0, PI / 2), Twist2D(3.0, 0.0, 1.0), dt)
    assert p.x == pytest.approx(0.0, abs=1e-11)  # the curvature term is ≈ −3·dt²/2
    assert p.y == pytest.approx(3.0 * dt, rel=1e-9)
    assert p.theta == pytest.approx(PI / 2 + dt, abs=1e-15)


def test_integrate_wraps_heading() -> None:
    # 3 rad + 1 rad/s · 0.5 s = 3.5 rad → 3.5 − 2π
    p = integrate(Pose2D(0.0, 0.0, 3.0), Twist2D(0.0, 0.0, 1.0), 0.5)
    assert p.theta == pytest.approx(3.5 - 2 * PI, abs=1e-15)


def test_integrate_full_circle_returns_to_start() -> None:
    # v = 0.5 m/s, R = 2 m → ω = 0.25 rad/s, one lap takes 2π/ω = 8π s.
    p = integrate(Pose2D(1.0, -1.0, 0.4), Twist2D(0.5, 0.0, 0.25), 8 * PI)
    assert_pose(p, 1.0, -1.0, 0.4, tol=1e-12)


# --- integrate: the small-angle switch ------------------------------------------------------------------


def _reference_coeffs(x: float) -> tuple[float, float]:
    """sin(x)/x and (1 − cos x)/x from their Taylor series in exact rational arithmetic, rounded once."""
    q = Fraction(x)
    a = b = Fraction(0)
    term_a, term_b = Fraction(1), q / 2  # x⁰/1!, x¹/2!
    for k in range(40):
        a += term_a
        b += term_b
        term_a *= -q * q / ((2 * k + 2) * (2 * k + 3))
        term_b *= -q * q / ((2 * k + 3) * (2 * k + 4))
    return float(a), float(b)


SWITCH_GRID = [
    1e-12, 1e-8, 1e-6, 1e-4, 5e-4, 9e-4, math.nextafter(SMALL_ANGLE, 0.0), SMALL_ANGLE,
    math.nextafter(SMALL_ANGLE, 1.0), 2e-3, 1e-2, 0.05, 0.1, 1.0, 3.0, -1e-6, -SMALL_ANGLE, -0.5,
]


@pytest.mark.parametrize("vectorised", [False, True])
@pytest.mark.parametrize("dth", SWITCH_GRID)
def test_exact_coefficients_are_accurate_on_both_sides_of_the_switch(dth: float, vectorised: bool) -> None:
    # From θ₀ = 0 with (vx, vy) = (1, 0) and dt = 1 the displacement is exactly (a, b) = (sin Δθ/Δθ,
    # (1 − cos Δθ)/Δθ). The naive (1 − cos Δθ)/Δθ would lose ~all digits at 1e-8 (1 − cos = 5e-17 < ulp(1)).
    a_ref, b_ref = _reference_coeffs(dth)
    if vectorised:
        x, y, _ = integrate_many(Pose2D(), [[1.0, 0.0, dth]], [1.0])[1]
    else:
        p = integrate(Pose2D(), Twist2D(1.0, 0.0, dth), 1.0)
        x, y = p.x, p.y
    # Both branches are correctly rounded or 1 ulp off; allow 2 ulp for other platforms' libm.
    assert abs(x - a_ref) <= 2 * math.ulp(a_ref)
    assert abs(y - b_ref) <= 2 * math.ulp(b_ref)


@pytest.mark.parametrize("vy", [0.0, 1.0])
def test_exact_is_continuous_across_the_switch(vy: float) -> None:
    # Step wz·dt from just below to just above SMALL_ANGLE: the true change is ~1e-19 m, so any jump
    # bigger than a few ulp would be the series and the closed form disagreeing.
    below, above = math.nextafter(SMALL_ANGLE, 0.0), SMALL_ANGLE
    p0 = integrate(Pose2D(0.2, 0.3, 1.0), Twist2D(2.0, vy, below), 1.0)
    p1 = integrate(Pose2D(0.2, 0.3, 1.0), Twist2D(2.0, vy, above), 1.0)
    assert abs(p1.x - p0.x) <= 1e-15
    assert abs(p1.y - p0.y) <= 1e-15


# --- integrate: properties ------------------------------------------------------------------------------


@given(pose=poses, twist=twists, dt1=durations, dt2=durations)
def test_exact_is_a_flow(pose: Pose2D, twist: Twist2D, dt1: float, dt2: float) -> None:
    # Holding a constant twist for dt1 then dt2 is the same as holding it for dt1 + dt2.
    two = integrate(integrate(pose, twist, dt1), twist, dt2)
    one = integrate(pose, twist, dt1 + dt2)
    assert_pose(two, one.x, one.y, one.theta, tol=1e-9)


@given(pose=poses, twist=twists, dt=durations)
def test_exact_reverses(pose: Pose2D, twist: Twist2D, dt: float) -> None:
    back = integrate(integrate(pose, twist, dt), Twist2D(-twist.vx, -twist.vy, -twist.wz), dt)
    assert_pose(back, pose.x, pose.y, pose.theta, tol=1e-9)


@pytest.mark.parametrize("method", list(Integration))
@given(pose=poses, twist=twists, dt=durations)
def test_integration_is_frame_equivariant(
    method: Integration, pose: Pose2D, twist: Twist2D, dt: float
) -> None:
    # The body-frame step does not depend on where it starts: pose ⊕ step(origin).
    expected = compose(pose, integrate(Pose2D(), twist, dt, method))
    assert_pose(integrate(pose, twist, dt, method), expected.x, expected.y, expected.theta, tol=1e-9)


@pytest.mark.parametrize("method", list(Integration))
@given(pose=poses, vx=speeds, vy=speeds, dt=durations)
def test_all_methods_agree_without_rotation(method, pose: Pose2D, vx: float, vy: float, dt: float) -> None:
    # wz = 0: every scheme moves straight by R(θ)·(vx, vy)·dt.
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    p = integrate(pose, Twist2D(vx, vy, 0.0), dt, method)
    assert_pose(p, pose.x + dt * (c * vx - s * vy), pose.y + dt * (s * vx + c * vy), pose.theta, tol=1e-9)


@pytest.mark.parametrize(("method", "order"), [(Integration.EULER, 1.0), (Integration.RK2, 2.0)])
def test_approximate_methods_converge_to_exact(method: Integration, order: float) -> None:
    # Over a fixed 1 s horizon split into N steps the global error scales as N^-order, so doubling N
    # divides it by 2^order: the log2 of successive error ratios estimates the order.
    start, twist = Pose2D(0.5, -0.2, 0.3), Twist2D(1.0, 0.3, 2.0)
    exact = integrate(start, twist, 1.0)
    errors = []
    for n in (64, 128, 256, 512):
        p = start
        for _ in range(n):
            p = integrate(p, twist, 1.0 / n, method)
        errors.append(math.hypot(p.x - exact.x, p.y - exact.y))
    observed = [math.log2(e0 / e1) for e0, e1 in zip(errors, errors[1:], strict=False)]
    assert observed == pytest.approx([order] * 3, abs=0.05)
    assert errors[-1] < (1e-2 if method is Integration.EULER else 1e-5)


# --- integrate: argument errors -------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf, -math.inf])
def test_integrate_rejects_bad_dt(dt: float) -> None:
    with pytest.raises(ValueError, match=r"dt must be a finite duration > 0 s, got"):
        integrate(Pose2D(), Twist2D(1.0, 0.0, 0.0), dt)


@pytest.mark.parametrize(
    ("pose", "twist", "name"),
    [
        (Pose2D(math.nan, 0.0, 0.0), Twist2D(), "pose.x"),
        (Pose2D(0.0, math.inf, 0.0), Twist2D(), "pose.y"),
        (Pose2D(0.0, 0.0, -math.inf), Twist2D(), "pose.theta"),
        (Pose2D(), Twist2D(math.nan, 0.0, 0.0), "twist.vx"),
        (Pose2D(), Twist2D(0.0, math.inf, 0.0), "twist.vy"),
        (Pose2D(), Twist2D(0.0, 0.0, math.nan), "twist.wz"),
    ],
)
def test_integrate_rejects_non_finite_input(pose: Pose2D, twist: Twist2D, name: str) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must be finite"):
        integrate(pose, twist, 0.01)


def test_integrate_huge_but_finite_values_are_not_rejected() -> None:
    # Finite means finite: 1e308 + 1e308 would overflow, but nothing here adds pose.x to pose.y.
    p = integrate(Pose2D(1e308, 1e308, 0.0), Twist2D(), 1.0)
    assert p.x == 1e308


def test_integrate_rejects_unknown_method() -> None:
    with pytest.raises(ValueError, match="method"):
        integrate(Pose2D(), Twist2D(), 0.1, "exact")  # type: ignore[arg-type]


# --- integrate_many -------------------------------------------------------------------------------------

steps = st.lists(st.tuples(speeds, speeds, rates, durations), max_size=40)


@pytest.mark.parametrize("method", list(Integration))
@given(pose0=poses, seq=steps)
def test_integrate_many_matches_scalar_loop(method: Integration, pose0: Pose2D, seq: list) -> None:
    tw = np.array([s[:3] for s in seq]).reshape(-1, 3)
    dts = np.array([s[3] for s in seq])
    traj = integrate_many(pose0, tw, dts, method)
    assert traj.shape == (len(seq) + 1, 3)
    expected = [pose0]
    for (vx, vy, wz, dt) in seq:
        expected.append(integrate(expected[-1], Twist2D(vx, vy, wz), dt, method))
    for row, p in zip(traj, expected, strict=True):
        assert row[0] == pytest.approx(p.x, abs=1e-9)
        assert row[1] == pytest.approx(p.y, abs=1e-9)
        assert angle_diff(row[2], p.theta) == pytest.approx(0.0, abs=1e-9)
        assert -PI < row[2] <= PI


def test_integrate_many_long_replay_matches_loop() -> None:
    # A 10 000-frame log (about 1 s of a full bus): summation order differs, results must not drift.
    rng = np.random.default_rng(7)
    n = 10_000
    tw = np.column_stack([rng.uniform(-1, 2, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-3, 3, n)])
    dts = rng.uniform(50e-6, 2e-3, n)
    traj = integrate_many(Pose2D(1.0, 2.0, -3.0), tw, dts)
    p = Pose2D(1.0, 2.0, -3.0)
    for (vx, vy, wz), dt in zip(tw.tolist(), dts.tolist(), strict=True):
        p = integrate(p, Twist2D(vx, vy, wz), dt)
    np.testing.assert_allclose(traj[-1, :2], [p.x, p.y], atol=1e-9)
    assert angle_diff(traj[-1, 2], p.theta) == pytest.approx(0.0, abs=1e-9)


def test_integrate_many_empty_is_the_start_pose() -> None:
    traj = integrate_many(Pose2D(1.0, 2.0, -PI), np.zeros((0, 3)), np.zeros(0))
    np.testing.assert_array_equal(traj, [[1.0, 2.0, PI]])  # θ wrapped to (−π, π]


@pytest.mark.parametrize(
    ("twists", "dts", "match"),
    [
        (np.zeros((3, 2)), np.ones(3), r"twists must have shape \(N, 3\)"),
        (np.zeros((3, 3)), np.ones(2), r"dts must have shape \(3,\)"),
        (np.array([[0, 0, 0], [0, np.nan, 0]]), np.ones(2), r"twists\[1, 1\] must be finite"),
        (np.zeros((3, 3)), np.array([0.1, 0.0, 0.1]), r"dts\[1\] must be a finite duration > 0"),
        (np.zeros((2, 3)), np.array([0.1, np.inf]), r"dts\[1\] must be a finite duration > 0"),
    ],
)
def test_integrate_many_argument_errors(twists, dts, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        integrate_many(Pose2D(), twists, dts)


def test_integrate_many_rejects_non_finite_start() -> None:
    with pytest.raises(ValueError, match="pose0.theta"):
        integrate_many(Pose2D(0.0, 0.0, math.nan), np.zeros((1, 3)), np.ones(1))


# --- geometric differential step ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("ds_left", "ds_right", "d", "expected"),
    [
        # Equal wheels: straight ahead, R = ∞ (the straight-line branch).
        (0.1, 0.1, 0.2, (0.1, 0.0, 0.0)),
        # Opposite wheels: pivot, R = 0, Δθ = (0.1 + 0.1)/(2·0.2) = 0.5.
        (-0.1, 0.1, 0.2, (0.0, 0.0, 0.5)),
        # Left quarter circle, R = 1, d = 0.5: wheels roll (R ∓ d)·π/2. On the circle centred (0, R) the
        # end point after φ = π/2 is (R sin φ, R(1 − cos φ)) = (1, 1).
        (0.25 * PI, 0.75 * PI, 0.5, (1.0, 1.0, PI / 2)),
        # Mirror image: right quarter circle.
        (0.75 * PI, 0.25 * PI, 0.5, (1.0, -1.0, -PI / 2)),
        # Gentle left curve, R = 2, d = 0.5, φ = π/6: (2·½, 2(1 − √3/2)) = (1, 2 − √3). Here the seed's
        # literal Δx = Δs·sin(Δθ/2) would give 0.268 forward: its y is forward, ours is left.
        (1.5 * PI / 6, 2.5 * PI / 6, 0.5, (1.0, 2.0 - math.sqrt(3.0), PI / 6)),
        # Reversing straight.
        (-0.3, -0.3, 0.25, (-0.3, 0.0, 0.0)),
    ],
)
def test_geometric_step_worked_examples(ds_left, ds_right, d, expected) -> None:
    assert geometric_differential_step(ds_left, ds_right, d) == pytest.approx(expected, abs=1e-15)


@given(
    v_l=speeds, v_r=speeds, d=st.floats(0.05, 1.0), dt=st.floats(1e-4, 0.5),
    pose=poses,
)
def test_geometric_step_agrees_with_exact_integration(v_l, v_r, d, dt, pose) -> None:
    # Differential drive: vx = (v_l + v_r)/2, vy = 0, wz = (v_r − v_l)/(2d).
    dx, dy, dth = geometric_differential_step(v_l * dt, v_r * dt, d)
    exact = integrate(Pose2D(), Twist2D((v_l + v_r) / 2, 0.0, (v_r - v_l) / (2 * d)), dt)
    assert dx == pytest.approx(exact.x, abs=1e-9)
    assert dy == pytest.approx(exact.y, abs=1e-9)
    assert angle_diff(dth, exact.theta) == pytest.approx(0.0, abs=1e-9)
    # And from any start pose the robot-frame step lands where the integrator does.
    moved = compose(pose, Pose2D(dx, dy, dth))
    assert_pose(integrate(pose, Twist2D((v_l + v_r) / 2, 0.0, (v_r - v_l) / (2 * d)), dt),
                moved.x, moved.y, moved.theta, tol=1e-9)


@pytest.mark.parametrize("dth", SWITCH_GRID)
def test_geometric_step_is_accurate_on_both_sides_of_the_straight_line_switch(dth: float) -> None:
    # With d = 1/2 and Δs_l + Δs_r = 2 (Δs_m = 1): Δs_r − Δs_l = Δθ. Then Δx = chord·cos(Δθ/2) =
    # sin(Δθ)/Δθ and Δy = chord·sin(Δθ/2) = (1 − cos Δθ)/Δθ, the same a and b as the SE(2) exponential.
    ds_l, ds_r = 1.0 - dth / 2, 1.0 + dth / 2
    dx, dy, got = geometric_differential_step(ds_l, ds_r, 0.5)
    a_ref, b_ref = _reference_coeffs(got)  # Δθ as the function saw it, after rounding ds_l and ds_r
    m = (ds_l + ds_r) / 2
    assert abs(dx - m * a_ref) <= 3 * math.ulp(a_ref)
    assert abs(dy - m * b_ref) <= 3 * math.ulp(b_ref)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((math.nan, 0.1, 0.2), "ds_left must be finite"),
        ((0.1, math.inf, 0.2), "ds_right must be finite"),
        ((0.1, 0.1, 0.0), "half_track must be a finite distance > 0 m"),
        ((0.1, 0.1, -0.2), "half_track"),
        ((0.1, 0.1, math.nan), "half_track"),
    ],
)
def test_geometric_step_argument_errors(args, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        geometric_differential_step(*args)


# --- wrap_delta -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("prev", "curr", "bits", "expected"),
    [
        (100, 103, 16, 3),
        (103, 100, 16, -3),
        (65535, 0, 16, 1),  # unsigned 16: 0xFFFF → 0x0000 is one step forward
        (0, 65535, 16, -1),
        (65530, 5, 16, 11),  # 6 to reach 65536 ≡ 0, then 5 more
        (5, 65530, 16, -11),
        (32767, -32768, 16, 1),  # signed 16: 0x7FFF → 0x8000
        (-32768, 32767, 16, -1),
        (32760, -32760, 16, 16),  # 7 to 32767, 1 to −32768, 8 to −32760
        (-1, 0, 16, 1),  # signed −1 is unsigned 65535: same residue
        (0, 32768, 16, -32768),  # exactly half a turn: ambiguous, reported negative
        (0, 32767, 16, 32767),
        (2**32 - 10, 10, 32, 20),
        (10, 2**32 - 10, 32, -20),
        (2**31 - 1, -(2**31), 32, 1),
        (2**64 - 1, 0, 64, 1),
        (0, 1, 1, -1),  # 1-bit counter: every change is a half turn
        (0, 7, 3, -1),
    ],
)
def test_wrap_delta(prev: int, curr: int, bits: int, expected: int) -> None:
    assert wrap_delta(prev, curr, bits) == expected


@given(data=st.data(), bits=st.integers(1, 64))
def test_wrap_delta_is_the_shortest_congruent_step(data: st.DataObject, bits: int) -> None:
    m = 1 << bits
    prev, curr = data.draw(st.integers(0, m - 1)), data.draw(st.integers(0, m - 1))
    d = wrap_delta(prev, curr, bits)
    assert (prev + d - curr) % m == 0
    assert -(m // 2) <= d < m // 2


@pytest.mark.parametrize("bits", [0, 65, -1, 16.0, True, "16"])
def test_wrap_delta_rejects_bad_bits(bits) -> None:
    with pytest.raises(ValueError, match=r"bits must be an int in \[1, 64\]"):
        wrap_delta(0, 1, bits)


# --- EncoderCounter -------------------------------------------------------------------------------------


def _raw(position: int, bits: int, signed: bool) -> int:
    """What a counter of this width reports for an absolute position: two's complement if signed."""
    u = position % (1 << bits)
    return u - (1 << bits) if signed and u >= 1 << (bits - 1) else u


@pytest.mark.parametrize(
    ("bits", "signed", "raws", "deltas"),
    [
        # unsigned 16 starting 6 below the wrap, forward 4 per sample: 65530, 65534, 2, 6
        (16, False, [65530, 65534, 2, 6], [0, 4, 4, 4]),
        # unsigned 16 starting just above 0, backward 4 per sample
        (16, False, [5, 1, 65533, 65529], [0, -4, -4, -4]),
        # signed 16 through the +32767 → −32768 wrap, forward then back
        (16, True, [32765, -32767, 32766, 32760], [0, 4, -3, -6]),
        # signed 16 through −1 → 0 (no wrap in the signed picture, but near the unsigned one)
        (16, True, [-2, 1, -3], [0, 3, -4]),
        # unsigned 32 near 2³²
        (32, False, [2**32 - 3, 4, 2**32 - 1], [0, 7, -5]),
        # signed 32 near 2³¹
        (32, True, [2**31 - 2, -(2**31) + 1, 2**31 - 1], [0, 3, -2]),
    ],
)
def test_counter_wraps_forward_and_backward(bits, signed, raws, deltas) -> None:
    c = EncoderCounter(4096, bits, signed=signed)
    assert [c.update(r) for r in raws] == deltas
    assert c.last_raw == raws[-1]


@given(
    bits=st.sampled_from([8, 12, 16, 24, 32, 64]),
    signed=st.booleans(),
    data=st.data(),
)
def test_counter_accumulates_true_motion(bits: int, signed: bool, data: st.DataObject) -> None:
    # Any start (often right at a wrap) and any steps shorter than half the range: summing the deltas
    # recovers the true displacement exactly.
    half = 1 << (bits - 1)
    start = data.draw(st.one_of(st.integers(-(2**70), 2**70), st.integers(-3, 3).map(lambda k: k + half)))
    moves = data.draw(st.lists(st.integers(-half + 1, half - 1), max_size=30))
    c = EncoderCounter(1000.0, bits, signed=signed)
    pos, total = start, c.update(_raw(start, bits, signed))
    assert total == 0
    for m in moves:
        pos += m
        total += c.update(_raw(pos, bits, signed))
    assert total == pos - start


def test_counter_first_sample_and_rebaseline() -> None:
    c = EncoderCounter(4096, 16)
    assert c.last_raw is None
    assert c.update(1000) == 0  # baseline only
    assert c.update(1010) == 10
    c.rebaseline()  # e.g. the drive rebooted and its count restarted at 0
    assert c.last_raw is None
    assert c.update(0) == 0  # no −1010 jump
    assert c.update(5) == 5


@pytest.mark.parametrize(
    ("bits", "signed", "raw", "match"),
    [
        (16, False, 65536, r"raw count 65536 outside the 16-bit unsigned range \[0, 65535\]"),
        (16, False, -1, r"raw count -1 outside the 16-bit unsigned range \[0, 65535\]"),
        (16, True, 32768, r"raw count 32768 outside the 16-bit signed range \[-32768, 32767\]"),
        (16, True, -32769, r"outside the 16-bit signed range"),
        (32, False, 2**32, r"\[0, 4294967295\]"),
        (16, False, 5.0, r"raw count must be an int in \[0, 65535\], got 5.0 \(float\)"),
        (16, False, True, r"got True \(bool\)"),
        (16, False, "5", r"got '5' \(str\)"),
    ],
)
def test_counter_rejects_bad_raw(bits, signed, raw, match: str) -> None:
    c = EncoderCounter(4096, bits, signed=signed)
    c.update(10 if not signed else -10)
    with pytest.raises(ProtocolError, match=match) as info:
        c.update(raw)
    assert isinstance(info.value, ValueError)
    assert c.last_raw == (10 if not signed else -10)  # a bad frame leaves the baseline alone


def test_counter_accepts_numpy_integers() -> None:
    c = EncoderCounter(4096, 16)
    c.update(np.uint16(65535))
    assert c.update(np.int64(3)) == 4
    assert type(c.last_raw) is int


@pytest.mark.parametrize(
    ("tpr", "ticks", "radians"),
    [
        (4096, 1024, PI / 2),  # a quarter of the ticks is a quarter turn
        (4096, -4096, -2 * PI),
        (2048 * 26.9, 2048 * 26.9 / 2, PI),  # non-integer ticks per wheel rev after a 26.9:1 gearbox
    ],
)
def test_ticks_to_radians(tpr: float, ticks: float, radians: float) -> None:
    assert EncoderCounter(tpr, 32).ticks_to_radians(ticks) == pytest.approx(radians, rel=1e-15)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ticks_per_rev": 0}, "ticks_per_rev"),
        ({"ticks_per_rev": -4096}, "ticks_per_rev"),
        ({"ticks_per_rev": math.nan}, "ticks_per_rev"),
        ({"ticks_per_rev": True}, "ticks_per_rev"),
        ({"ticks_per_rev": 4096, "bits": 0}, "bits"),
        ({"ticks_per_rev": 4096, "bits": 65}, "bits"),
        ({"ticks_per_rev": 4096, "signed": 1}, "signed"),
    ],
)
def test_counter_rejects_bad_config(kwargs, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        EncoderCounter(**kwargs)


def test_counter_ranges() -> None:
    assert EncoderCounter(1, 16).raw_range == (0, 65535)
    assert EncoderCounter(1, 16, signed=True).raw_range == (-32768, 32767)
    assert EncoderCounter(1, 1, signed=True).raw_range == (-1, 0)
    assert EncoderCounter(1, 64).raw_range == (0, 2**64 - 1)


# --- WheelOdometryInput ---------------------------------------------------------------------------------


def test_from_tick_deltas_worked_example() -> None:
    # 4096 ticks/rev: +1024 ticks = +π/2 rad, −2048 = −π; over 10 ms that is 50π and −100π rad/s.
    w = WheelOdometryInput.from_tick_deltas((1024, -2048), 4096, 0.01)
    assert w.delta_angle == pytest.approx((PI / 2, -PI))
    assert w.omega == pytest.approx((50 * PI, -100 * PI))
    assert w.dt == 0.01
    # Per-wheel ticks_per_rev: 512 of 2048 and 512 of 1024 are a quarter and a half turn.
    w = WheelOdometryInput.from_tick_deltas((512, 512), (2048, 1024), 1.0)
    assert w.delta_angle == pytest.approx((PI / 2, PI))


def test_from_counters_across_a_wrap() -> None:
    # Two 16-bit unsigned counters, 4096 ticks/rev, left one just below the wrap.
    left, right = EncoderCounter(4096, 16), EncoderCounter(4096, 16)
    first = WheelOdometryInput.from_counters((left, right), (65000, 100), 0.002)
    assert first.delta_angle == (0.0, 0.0)  # baseline
    # left: 65000 → 488 is 536 + 488 = 1024 ticks = π/2; right: 100 → 1124 = 1024 ticks too.
    w = WheelOdometryInput.from_counters((left, right), (488, 1124), 0.002)
    assert w.delta_angle == pytest.approx((PI / 2, PI / 2))
    assert w.omega == pytest.approx((PI / 2 / 0.002,) * 2)


def test_from_counters_bad_frame_leaves_all_baselines() -> None:
    left, right = EncoderCounter(4096, 16), EncoderCounter(4096, 16)
    WheelOdometryInput.from_counters((left, right), (10, 20), 0.01)
    with pytest.raises(ProtocolError):
        WheelOdometryInput.from_counters((left, right), (11, 70000), 0.01)
    with pytest.raises(ValueError, match="dt"):
        WheelOdometryInput.from_counters((left, right), (12, 22), 0.0)
    with pytest.raises(ValueError, match="one count per counter"):
        WheelOdometryInput.from_counters((left, right), (12,), 0.01)
    assert (left.last_raw, right.last_raw) == (10, 20)


def test_from_velocities_and_wheel_travel() -> None:
    # Seed example: ψ̇_l = 2, ψ̇_r = 4 rad/s, r = 1 m. Over 0.5 s the wheels turn 1 and 2 rad and roll
    # 1 and 2 m; rim speeds 2 and 4 m/s give vx = 3 m/s, wz = (4 − 2)/(2·1) = 1 rad/s.
    w = WheelOdometryInput.from_velocities((2.0, 4.0), 0.5)
    assert w.delta_angle == (1.0, 2.0)
    assert w.travel(1.0) == (1.0, 2.0)
    v_l, v_r = w.rim_speeds(1.0)
    assert ((v_l + v_r) / 2, (v_r - v_l) / 2) == (3.0, 1.0)
    # The geometric step over those distances and the exact integral of that twist agree.
    dx, dy, dth = geometric_differential_step(*w.travel(1.0), 1.0)
    assert_pose(integrate(Pose2D(), Twist2D(3.0, 0.0, 1.0), 0.5), dx, dy, dth)
    assert w.travel((0.5, 0.25)) == (0.5, 0.5)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: WheelOdometryInput.from_velocities((1.0, 2.0), 0.0), r"dt must be a finite duration > 0 s"),
        (lambda: WheelOdometryInput.from_velocities((1.0, 2.0), -1.0), r"got -1.0"),
        (lambda: WheelOdometryInput.from_velocities((1.0, 2.0), math.nan), r"got nan"),
        (lambda: WheelOdometryInput.from_velocities((1.0, math.inf), 0.1), r"omega\[1\] must be finite"),
        (lambda: WheelOdometryInput.from_tick_deltas((1, math.nan), 4096, 0.1), r"delta_ticks\[1\]"),
        (lambda: WheelOdometryInput.from_tick_deltas((1, 2), (4096, 0), 0.1), r"ticks_per_rev\[1\]"),
        (lambda: WheelOdometryInput.from_tick_deltas((1, 2), (4096,), 0.1), r"ticks_per_rev must be one"),
        (lambda: WheelOdometryInput.from_tick_deltas((1, 2), 4096, math.inf), r"dt"),
        (lambda: WheelOdometryInput.from_velocities((1.0, 2.0), 0.1).travel((1.0,)), r"radius"),
    ],
)
def test_wheel_input_argument_errors(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()
