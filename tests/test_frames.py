"""Tests for amrbridge.kinematics.frames: each expected value is derived in the comment next to it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from amrbridge.kinematics.frames import (
    compose,
    euler_zxz,
    homogeneous,
    invert,
    point_velocity,
    robot_twist_to_world,
    rot_x,
    rot_y,
    rot_z,
    rpy,
    rpy_closed_form,
    rpy_from_matrix,
    transform_point,
    world_to_robot_rotation,
    world_twist_to_robot,
)

PI = math.pi
EX, EY, EZ = np.eye(3)

angles = st.floats(-10.0, 10.0, allow_nan=False)
half_turn = st.floats(-PI, PI, allow_nan=False)
vec3 = st.tuples(*[st.floats(-100.0, 100.0, allow_nan=False)] * 3).map(np.array)


def angle_diff(a: float, b: float) -> float:
    return (a - b + PI) % (2 * PI) - PI


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    # A unit quaternion (w, x, y, z) covers SO(3) evenly, gimbal lock included when drawn.
    q = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)))
    n = np.linalg.norm(q)
    if n < 1e-3:
        q, n = np.array([1.0, 0.0, 0.0, 0.0]), 1.0
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@st.composite
def transforms(draw: st.DrawFn) -> np.ndarray:
    return homogeneous(draw(rotations()), draw(vec3))


# --- elementary rotations -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rot", "axis_in", "axis_out"),
    [
        # Right-hand rule, a quarter turn about each axis maps the next axis onto the one after it:
        (rot_x, EY, EZ),  # roll: y (left) → z (up)
        (rot_y, EZ, EX),  # pitch: z (up) → x (forward), so x goes to −z: nose down
        (rot_z, EX, EY),  # yaw: x (forward) → y (left), counter-clockwise seen from above (REP-103)
    ],
)
def test_quarter_turn_follows_right_hand_rule(rot, axis_in, axis_out) -> None:
    np.testing.assert_allclose(rot(PI / 2) @ axis_in, axis_out, atol=1e-15)


@pytest.mark.parametrize("rot", [rot_x, rot_y, rot_z])
@given(a=angles, b=angles)
def test_elementary_rotation_is_so3_and_a_one_parameter_group(rot, a: float, b: float) -> None:
    R = rot(a)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(rot(a) @ rot(b), rot(a + b), atol=1e-13)
    np.testing.assert_allclose(rot(-a), R.T, atol=1e-15)


def test_elementary_rotations_broadcast_over_angle_arrays() -> None:
    th = np.linspace(-PI, PI, 7)
    stack = rot_z(th)
    assert stack.shape == (7, 3, 3)
    for i, t in enumerate(th):
        np.testing.assert_array_equal(stack[i], rot_z(float(t)))


# --- roll, pitch, yaw -----------------------------------------------------------------------------------


@given(roll=angles, pitch=angles, yaw=angles)
def test_rpy_matches_seed_closed_form(roll: float, pitch: float, yaw: float) -> None:
    np.testing.assert_allclose(rpy(roll, pitch, yaw), rpy_closed_form(roll, pitch, yaw), atol=1e-15)


def test_rpy_closed_form_broadcasts() -> None:
    r, p, y = np.array([0.1, -0.2]), np.array([0.3, 1.2]), np.array([2.0, -3.0])
    np.testing.assert_allclose(rpy_closed_form(r, p, y), rpy(r, p, y), atol=1e-15)


def test_rpy_order_is_roll_first_about_fixed_axes() -> None:
    # Forward axis after Rz(yaw)·Ry(pitch)·Rx(roll): Rx leaves x alone, Ry tips it to (cp, 0, −sp),
    # Rz turns that to (cy·cp, sy·cp, −sp). Roll must not appear.
    roll, pitch, yaw = 0.7, 0.2, 1.1
    expected = [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)]
    np.testing.assert_allclose(rpy(roll, pitch, yaw) @ EX, expected, atol=1e-15)
    # Single-axis cases reduce to the elementary rotations.
    np.testing.assert_allclose(rpy(0.4, 0.0, 0.0), rot_x(0.4), atol=1e-16)
    np.testing.assert_allclose(rpy(0.0, 0.4, 0.0), rot_y(0.4), atol=1e-16)
    np.testing.assert_allclose(rpy(0.0, 0.0, 0.4), rot_z(0.4), atol=1e-16)


@given(roll=half_turn, pitch=st.floats(-PI / 2 + 1e-6, PI / 2 - 1e-6), yaw=half_turn)
def test_rpy_from_matrix_recovers_angles_away_from_gimbal_lock(roll: float, pitch: float, yaw: float) -> None:
    r, p, y = rpy_from_matrix(rpy(roll, pitch, yaw))
    # 1e-6 from the pole the angles are conditioned as 1/cos(pitch) ≈ 1e6, so allow ~1e-16·1e6.
    assert angle_diff(r, roll) == pytest.approx(0.0, abs=1e-9)
    assert p == pytest.approx(pitch, abs=1e-12)
    assert angle_diff(y, yaw) == pytest.approx(0.0, abs=1e-9)


@given(R=rotations())
def test_rpy_from_matrix_reconstructs_any_rotation(R: np.ndarray) -> None:
    roll, pitch, yaw = rpy_from_matrix(R)
    assert -PI / 2 <= pitch <= PI / 2
    np.testing.assert_allclose(rpy(roll, pitch, yaw), R, atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("offset", [0.0, 1e-9, 1e-5])
def test_rpy_from_matrix_at_and_near_gimbal_lock(sign: float, offset: float) -> None:
    # At pitch = ±π/2 roll and yaw turn about the same axis. In R_s with cψ = 0: for sψ = +1,
    # R[0,1] = sin(r − y), R[1,1] = cos(r − y); for sψ = −1, R[0,1] = −sin(r + y), R[1,1] = cos(r + y).
    # Only y ∓ r is observable, so with roll reported as 0 the yaw must be y ∓ r.
    roll, yaw = 0.3, -1.2
    pitch = sign * (PI / 2 - offset)
    R = rpy(roll, pitch, yaw)
    r, p, y = rpy_from_matrix(R)
    np.testing.assert_allclose(rpy(r, p, y), R, atol=1e-12)
    if offset == 0.0:
        assert r == 0.0
        assert angle_diff(y, yaw - sign * roll) == pytest.approx(0.0, abs=1e-12)


def test_rpy_from_matrix_accepts_a_stack() -> None:
    roll, pitch, yaw = np.array([0.1, -0.5]), np.array([0.2, 0.9]), np.array([-2.0, 3.0])
    r, p, y = rpy_from_matrix(rpy(roll, pitch, yaw))
    np.testing.assert_allclose(np.stack([r, p, y]), np.stack([roll, pitch, yaw]), atol=1e-14)


@pytest.mark.parametrize(
    ("R", "match"),
    [
        (np.eye(4), "shape"),
        (2.0 * np.eye(3), "not a rotation"),
        (np.diag([1.0, 1.0, -1.0]), "not a rotation"),  # a reflection: orthonormal, det −1
    ],
)
def test_rpy_from_matrix_rejects_non_rotations(R: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        rpy_from_matrix(R)


@given(a=angles, b=angles, c=angles)
def test_euler_zxz_elements(a: float, b: float, c: float) -> None:
    # Rx(b)·Rz(c) has last row (sb·sc, sb·cc, cb); Rz(a) leaves the last row alone and maps the last
    # column (0, −sb, cb) to (sa·sb, −ca·sb, cb).
    R = euler_zxz(a, b, c)
    sa, ca, sb, cb, sc, cc = math.sin(a), math.cos(a), math.sin(b), math.cos(b), math.sin(c), math.cos(c)
    np.testing.assert_allclose(R[2], [sb * sc, sb * cc, cb], atol=1e-14)
    np.testing.assert_allclose(R[:, 2], [sa * sb, -ca * sb, cb], atol=1e-14)


def test_euler_zxz_without_tilt_is_one_yaw() -> None:
    np.testing.assert_allclose(euler_zxz(0.3, 0.0, 0.5), rot_z(0.8), atol=1e-15)


# --- homogeneous transforms -----------------------------------------------------------------------------


def test_transform_point_worked_example() -> None:
    # B is A turned a quarter left and moved to (1, 2, 0): B's x axis is A's y axis, so ᴮ(1, 0, 0)
    # lands at (1, 2, 0) + (0, 1, 0) = (1, 3, 0).
    T = homogeneous(rot_z(PI / 2), [1.0, 2.0, 0.0])
    np.testing.assert_allclose(transform_point(T, [1.0, 0.0, 0.0]), [1.0, 3.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(T[3], [0.0, 0.0, 0.0, 1.0])


@given(T=transforms())
def test_invert_matches_general_inverse(T: np.ndarray) -> None:
    np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-11)
    np.testing.assert_allclose(compose(T, invert(T)), np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(invert(T)[3], [0.0, 0.0, 0.0, 1.0])


def test_seed_2d_inverse_slide_is_not_an_inverse() -> None:
    # The seed writes ⁱ⁺¹ᵢR = [[c, s, x_w], [−s, c, y_w], [0, 0, 1]]: transposed rotation, same translation.
    # For θ = π/2, t = (1, 0): the origin of B is at (1, 0); its inverse must send (1, 0) back to 0.
    # [[0, 1, 1], [−1, 0, 0]]·(1, 0, 1) = (1, −1) ≠ 0; with −Rᵀt = (0, 1) it is (0, 0).
    T = homogeneous(rot_z(PI / 2), [1.0, 0.0, 0.0])
    seed = homogeneous(rot_z(PI / 2).T, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(transform_point(seed, [1.0, 0.0, 0.0]), [1.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(transform_point(invert(T), [1.0, 0.0, 0.0]), [0.0, 0.0, 0.0], atol=1e-15)


@given(A=transforms(), B=transforms(), C=transforms(), p=vec3)
def test_compose_chains_frames(A: np.ndarray, B: np.ndarray, C: np.ndarray, p: np.ndarray) -> None:
    # ᴬ_CT = ᴬ_BT·ᴮ_CT: mapping through the composite equals mapping twice; the product is associative.
    AB = compose(A, B)
    np.testing.assert_allclose(transform_point(AB, p), transform_point(A, transform_point(B, p)), atol=1e-9)
    np.testing.assert_allclose(compose(AB, C), compose(A, compose(B, C)), atol=1e-9)
    np.testing.assert_allclose(compose(A, B, C), compose(AB, C), atol=1e-9)


def test_compose_of_nothing_is_identity() -> None:
    np.testing.assert_array_equal(compose(), np.eye(4))


def test_transform_point_maps_many_points() -> None:
    T = homogeneous(rot_x(0.3), [0.5, -1.0, 2.0])
    pts = np.arange(12.0).reshape(4, 3)
    out = transform_point(T, pts)
    assert out.shape == (4, 3)
    for p, q in zip(pts, out, strict=True):
        np.testing.assert_allclose(q, T[:3, :3] @ p + T[:3, 3], atol=1e-14)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: homogeneous(np.eye(2), [0, 0, 0]), "R must have shape"),
        (lambda: homogeneous(np.eye(3), [0, 0]), "t must have shape"),
        (lambda: invert(np.eye(3)), "T must have shape"),
        (lambda: invert(np.diag([1.0, 1.0, 1.0, 2.0])), "bottom row"),  # the seed's scale s ≠ 1
        (lambda: invert(homogeneous(2.0 * np.eye(3), [0, 0, 0])), "not a rotation"),
        (lambda: transform_point(np.eye(4), [1.0, 2.0]), "p must have shape"),
    ],
)
def test_transform_argument_errors(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


# --- planar ---------------------------------------------------------------------------------------------


@given(theta=angles)
def test_world_to_robot_rotation_is_transposed_rot_z(theta: float) -> None:
    np.testing.assert_allclose(world_to_robot_rotation(theta), rot_z(theta).T, atol=1e-15)


def test_seed_quarter_turn_example() -> None:
    # Seed: R(π/2) = [[0, 1, 0], [−1, 0, 0], [0, 0, 1]], so ξ̇_R = (ẏ, −ẋ, θ̇). Facing world +y, a world
    # velocity along +y is straight ahead and one along +x is to the robot's right (−y_R).
    xd, yd, thd = 0.3, -1.7, 0.25
    seed_r = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    np.testing.assert_allclose(world_to_robot_rotation(PI / 2), seed_r, atol=1e-15)
    np.testing.assert_allclose(world_twist_to_robot(PI / 2, [xd, yd, thd]), [yd, -xd, thd], atol=1e-15)


def test_seed_differential_drive_example() -> None:
    # Seed: θ = π/2, r = d = 1, ψ̇_r = 4, ψ̇_l = 2 → ξ̇_R = ((4 + 2)/2, 0, (4 − 2)/2) = (3, 0, 1), and
    # ξ̇_W = R(θ)⁻¹·ξ̇_R = (0, 3, 1): driving forward while facing +y moves the robot along +y.
    np.testing.assert_allclose(robot_twist_to_world(PI / 2, [3.0, 0.0, 1.0]), [0.0, 3.0, 1.0], atol=1e-15)


@given(theta=angles, xi=vec3)
def test_planar_twist_round_trip_and_matrix_form(theta: float, xi: np.ndarray) -> None:
    r = world_twist_to_robot(theta, xi)
    np.testing.assert_allclose(r, world_to_robot_rotation(theta) @ xi, atol=1e-12)
    np.testing.assert_allclose(robot_twist_to_world(theta, r), xi, atol=1e-12)
    # Speed and yaw rate do not depend on the frame they are written in.
    assert np.hypot(r[0], r[1]) == pytest.approx(np.hypot(xi[0], xi[1]), rel=1e-12, abs=1e-12)
    assert r[2] == xi[2]


def test_planar_twists_vectorise_over_angles() -> None:
    th = np.linspace(-3.0, 3.0, 5)
    xi = np.arange(15.0).reshape(5, 3)
    out = world_twist_to_robot(th, xi)
    assert out.shape == (5, 3)
    for i in range(5):
        np.testing.assert_allclose(out[i], world_to_robot_rotation(th[i]) @ xi[i], atol=1e-13)
    # One twist seen from many headings broadcasts too.
    assert robot_twist_to_world(th, [1.0, 0.0, 0.0]).shape == (5, 3)
    with pytest.raises(ValueError, match="xi_w"):
        world_twist_to_robot(th, np.ones((5, 2)))


# --- point velocity -------------------------------------------------------------------------------------

# A frame B moving and tumbling in A, with a point q that also moves in B; all smooth in t.
def _origin(t: float) -> np.ndarray:
    return np.array([t * t, math.sin(t), 0.5 * t])


def _origin_rate(t: float) -> np.ndarray:
    return np.array([2 * t, math.cos(t), 0.5])


def _angles(t: float) -> tuple[float, float, float]:
    return 0.3 * t, -0.2 * t + 0.1, 0.7 * t * t  # roll, pitch, yaw


def _angle_rates(t: float) -> tuple[float, float, float]:
    return 0.3, -0.2, 1.4 * t


def _q(t: float) -> np.ndarray:
    return np.array([1.0 + t, 2.0 * t * t, -t])


def _q_rate(t: float) -> np.ndarray:
    return np.array([1.0, 4.0 * t, -1.0])


def _omega(t: float) -> np.ndarray:
    # R = Rz(y)·Ry(p)·Rx(r): each rate acts about its own axis as seen in A after the rotations to its
    # left, so ᴬω = ẏ·e_z + ṗ·Rz(y)·e_y + ṙ·Rz(y)·Ry(p)·e_x.
    r, p, y = _angles(t)
    rd, pd, yd = _angle_rates(t)
    return yd * EZ + pd * (rot_z(y) @ EY) + rd * (rot_z(y) @ rot_y(p) @ EX)


@pytest.mark.parametrize("t", [0.0, 0.4, 1.3, -2.0])
def test_point_velocity_matches_finite_differences(t: float) -> None:
    def position(s: float) -> np.ndarray:
        return transform_point(homogeneous(rpy(*_angles(s)), _origin(s)), _q(s))

    h = 1e-5
    numeric = (position(t + h) - position(t - h)) / (2 * h)  # central difference, error O(h²) ≈ 1e-10
    R = rpy(*_angles(t))
    v = point_velocity(_origin_rate(t), R, _q_rate(t), _omega(t), _q(t))
    np.testing.assert_allclose(v, numeric, atol=1e-8)

    # The ω used above is the one the rotation really has: Ṙ·Rᵀ = [ω]×.
    Rdot = (rpy(*_angles(t + h)) - rpy(*_angles(t - h))) / (2 * h)
    W = Rdot @ R.T
    np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], _omega(t), atol=1e-8)


def test_point_velocity_terms_worked_example() -> None:
    # B spins at 2 rad/s about z and moves at (1, 0, 0); q = (0, 1, 0) in B is fixed in B, and B is
    # turned a quarter left, so ᴬq = (−1, 0, 0) and ω × ᴬq = (0, 0, 2) × (−1, 0, 0) = (0, −2, 0).
    v = point_velocity([1.0, 0.0, 0.0], rot_z(PI / 2), [0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(v, [1.0, -2.0, 0.0], atol=1e-15)


def test_point_velocity_broadcasts_over_points() -> None:
    qs = np.arange(9.0).reshape(3, 3)
    v = point_velocity(np.zeros(3), np.eye(3), np.zeros(3), [0.0, 0.0, 1.0], qs)
    np.testing.assert_allclose(v, np.cross([0.0, 0.0, 1.0], qs))
    with pytest.raises(ValueError, match="omega"):
        point_velocity(np.zeros(3), np.eye(3), np.zeros(3), [0.0, 1.0], qs)
