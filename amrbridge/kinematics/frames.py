"""Frames and transforms: elementary rotations, roll-pitch-yaw, homogeneous 4×4 matrices, planar twists.

Conventions (ROS REP-103): right-handed, x forward, y left, z up; angles in radians, lengths in metres;
rotations are active (``R @ v`` expresses a vector given in the rotated frame B in the base frame A,
i.e. ``R`` is ᴬ_BR). Everything broadcasts over leading axes: an array of N angles gives an (N, 3, 3)
stack of matrices. Pure functions only, no state.

Names differ from the seed lecture (Berns, AMR ch. 4): it calls roll φ, pitch ψ and yaw θ and reuses the
same letters for the z-x-z Euler angles; here arguments are named by role.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = [
    "compose",
    "euler_zxz",
    "homogeneous",
    "invert",
    "point_velocity",
    "robot_twist_to_world",
    "rot_x",
    "rot_y",
    "rot_z",
    "rpy",
    "rpy_closed_form",
    "rpy_from_matrix",
    "transform_point",
    "world_to_robot_rotation",
    "world_twist_to_robot",
]

Array = npt.NDArray[np.float64]

# Below this cos(pitch) roll and yaw rotate about the same axis; only their sum/difference is defined.
_GIMBAL_EPS = 1e-12
# How far R·Rᵀ may be from I before we refuse to treat R as a rotation (accumulated round-off is ~1e-15).
_ORTHO_TOL = 1e-6


def _matrix(rows: tuple[tuple[npt.ArrayLike, ...], ...]) -> Array:
    """Stack 3×3 nested element arrays (each broadcastable) into an (..., 3, 3) float array."""
    flat = np.broadcast_arrays(*(np.asarray(e, dtype=np.float64) for row in rows for e in row))
    return np.stack(flat, axis=-1).reshape(flat[0].shape + (3, 3))


def _vec3(v: npt.ArrayLike, name: str) -> Array:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {a.shape}")
    return a


def _rotation(R: npt.ArrayLike, name: str) -> Array:
    a = np.asarray(R, dtype=np.float64)
    if a.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {a.shape}")
    err = np.abs(a @ np.swapaxes(a, -1, -2) - np.eye(3)).max(initial=0.0)
    if not err <= _ORTHO_TOL or not np.all(np.linalg.det(a) > 0.0):
        raise ValueError(f"{name} is not a rotation matrix (|R·Rᵀ − I| = {err:.3g}, need det = +1)")
    return a


# --- elementary rotations -------------------------------------------------------------------------------


def rot_x(phi: npt.ArrayLike) -> Array:
    """Rotation by ``phi`` [rad] about x (roll axis); shape (..., 3, 3)."""
    c, s = np.cos(phi), np.sin(phi)
    return _matrix(((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c)))


def rot_y(psi: npt.ArrayLike) -> Array:
    """Rotation by ``psi`` [rad] about y (pitch axis), (..., 3, 3). Positive pitch tips the nose (x) down."""
    c, s = np.cos(psi), np.sin(psi)
    return _matrix(((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))


def rot_z(theta: npt.ArrayLike) -> Array:
    """Rotation by ``theta`` [rad] about z (yaw axis, counter-clockwise seen from above), (..., 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    return _matrix(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def rpy(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> Array:
    """Roll-pitch-yaw about the fixed axes: Rz(yaw)·Ry(pitch)·Rx(roll); angles in rad, shape (..., 3, 3)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rpy_closed_form(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> Array:
    """The seed's R_s written out element by element; equal to :func:`rpy` (kept as a cross-check)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return _matrix(
        (
            (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr),
        )
    )


def rpy_from_matrix(R: npt.ArrayLike) -> tuple[float, float, float] | tuple[Array, Array, Array]:
    """Invert :func:`rpy`: return ``(roll, pitch, yaw)`` [rad] with pitch in [−π/2, π/2].

    Roll comes from the last row, then yaw is read from R·Rx(roll)ᵀ = Rz(yaw)·Ry(pitch), which stays
    accurate as cos(pitch) → 0. At gimbal lock (cos(pitch) < 1e-12) only yaw ∓ roll is observable; we
    report roll = 0 and put the whole angle into yaw. A single 3×3 gives floats, a stack gives arrays.

    Raises:
        ValueError: ``R`` is not (..., 3, 3) or not a proper rotation (orthonormal, det +1).
    """
    a = _rotation(R, "R")
    r20, r21, r22 = a[..., 2, 0], a[..., 2, 1], a[..., 2, 2]
    cos_pitch = np.hypot(r21, r22)
    roll = np.where(cos_pitch < _GIMBAL_EPS, 0.0, np.arctan2(r21, r22))
    cr, sr = np.cos(roll), np.sin(roll)
    pitch = np.arctan2(-r20, cos_pitch)
    yaw = np.arctan2(a[..., 0, 2] * sr - a[..., 0, 1] * cr, a[..., 1, 1] * cr - a[..., 1, 2] * sr)
    if a.ndim == 2:
        return float(roll), float(pitch), float(yaw)
    return roll, pitch, yaw


def euler_zxz(a: npt.ArrayLike, b: npt.ArrayLike, c: npt.ArrayLike) -> Array:
    """Proper Euler angles about moving axes z, x', z'': Rz(a)·Rx(b)·Rz(c); angles in rad, (..., 3, 3)."""
    return rot_z(a) @ rot_x(b) @ rot_z(c)


# --- homogeneous transforms -----------------------------------------------------------------------------


def homogeneous(R: npt.ArrayLike, t: npt.ArrayLike) -> Array:
    """Rigid transform ᴬ_BT = [[R, t], [0, 1]] from rotation ᴬ_BR and the origin of B in A, t [m].

    Unlike the seed's general form there is no perspective row or scale: always p = 0, s = 1.

    Raises:
        ValueError: ``R`` is not (..., 3, 3) or ``t`` is not (..., 3).
    """
    r = np.asarray(R, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {r.shape}")
    v = _vec3(t, "t")
    lead = np.broadcast_shapes(r.shape[:-2], v.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = r
    T[..., :3, 3] = v
    T[..., 3, 3] = 1.0
    return T


def _check_rigid(T: npt.ArrayLike, name: str) -> Array:
    a = np.asarray(T, dtype=np.float64)
    if a.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {a.shape}")
    if not np.array_equal(a[..., 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], a.shape[:-2] + (4,))):
        raise ValueError(f"{name} bottom row must be [0, 0, 0, 1] (rigid transform), got {a[..., 3, :]}")
    return a


def compose(*Ts: npt.ArrayLike) -> Array:
    """Chain transforms left to right: compose(ᴬ_BT, ᴮ_CT) = ᴬ_CT. No arguments gives the identity."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def invert(T: npt.ArrayLike) -> Array:
    """Inverse of a rigid transform, [[Rᵀ, −Rᵀt], [0, 1]] (exact and cheaper than a general inverse).

    The seed's 2-D slide keeps the translation column unchanged when transposing; that is not an inverse.

    Raises:
        ValueError: not (..., 4, 4), bottom row not [0, 0, 0, 1], or the rotation block not orthonormal.
    """
    a = _check_rigid(T, "T")
    Rt = np.swapaxes(_rotation(a[..., :3, :3], "T[:3, :3]"), -1, -2)
    return homogeneous(Rt, -np.einsum("...ij,...j->...i", Rt, a[..., :3, 3]))


def transform_point(T: npt.ArrayLike, p: npt.ArrayLike) -> Array:
    """Map point(s) ᴮp [m] to ᴬp = R·ᴮp + t; ``p`` is (3,) or (..., 3), broadcasting against ``T``.

    Raises:
        ValueError: ``T`` is not a rigid (..., 4, 4) transform or ``p`` is not (..., 3).
    """
    a = _check_rigid(T, "T")
    v = _vec3(p, "p")
    return np.einsum("...ij,...j->...i", a[..., :3, :3], v) + a[..., :3, 3]


# --- planar (SE(2)) helpers -----------------------------------------------------------------------------


def world_to_robot_rotation(theta: npt.ArrayLike) -> Array:
    """The seed's R(θ) = [[c, s, 0], [−s, c, 0], [0, 0, 1]] so that ξ̇_R = R(θ)·ξ̇_W; θ [rad] is heading.

    This is Rz(θ)ᵀ (the passive rotation world → robot), not Rz(θ); shape (..., 3, 3).
    """
    c, s = np.cos(theta), np.sin(theta)
    return _matrix(((c, s, 0.0), (-s, c, 0.0), (0.0, 0.0, 1.0)))


def world_twist_to_robot(theta: npt.ArrayLike, xi_w: npt.ArrayLike) -> Array:
    """ξ̇_R = R(θ)·ξ̇_W: world-frame (ẋ, ẏ, θ̇) [m/s, m/s, rad/s] to body (v_x, v_y, ω); broadcasts.

    Raises:
        ValueError: ``xi_w`` is not (..., 3).
    """
    xi = _vec3(xi_w, "xi_w")
    c, s = np.cos(theta), np.sin(theta)
    vx, vy, w = xi[..., 0], xi[..., 1], xi[..., 2]
    return np.stack(np.broadcast_arrays(c * vx + s * vy, -s * vx + c * vy, w), axis=-1)


def robot_twist_to_world(theta: npt.ArrayLike, xi_r: npt.ArrayLike) -> Array:
    """ξ̇_W = R(θ)ᵀ·ξ̇_R: body (v_x, v_y, ω) [m/s, m/s, rad/s] to world (ẋ, ẏ, θ̇); broadcasts.

    Raises:
        ValueError: ``xi_r`` is not (..., 3).
    """
    xi = _vec3(xi_r, "xi_r")
    c, s = np.cos(theta), np.sin(theta)
    vx, vy, w = xi[..., 0], xi[..., 1], xi[..., 2]
    return np.stack(np.broadcast_arrays(c * vx - s * vy, s * vx + c * vy, w), axis=-1)


def point_velocity(
    v_origin: npt.ArrayLike,
    R: npt.ArrayLike,
    v_q_local: npt.ArrayLike,
    omega: npt.ArrayLike,
    q_local: npt.ArrayLike,
) -> Array:
    """Velocity in A of a point q moving in frame B: ᴬv_q = ᴬv_OB + ᴬ_BR·ᴮv_q + ᴬω_B × (ᴬ_BR·ᴮq).

    Args:
        v_origin: ᴬv_OB, velocity of B's origin in A [m/s], (..., 3).
        R: ᴬ_BR, orientation of B in A, (..., 3, 3).
        v_q_local: ᴮv_q, velocity of q relative to B, in B coordinates [m/s], (..., 3).
        omega: ᴬω_B, angular velocity of B relative to A, in A coordinates [rad/s], (..., 3).
        q_local: ᴮq, position of q in B [m], (..., 3).

    Raises:
        ValueError: an argument has the wrong trailing shape.
    """
    r = np.asarray(R, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {r.shape}")
    q_a = np.einsum("...ij,...j->...i", r, _vec3(q_local, "q_local"))
    v_a = np.einsum("...ij,...j->...i", r, _vec3(v_q_local, "v_q_local"))
    return _vec3(v_origin, "v_origin") + v_a + np.cross(_vec3(omega, "omega"), q_a)
