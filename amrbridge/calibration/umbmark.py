r"""UMBmark (Borenstein & Feng, "Measurement and correction of systematic odometry errors in mobile robots",
IEEE T-RA 12(6), 1996) for drives with a left and a right wheel set: differential and skid steer.

The robot drives a square of side L under *odometric* control (it stops and turns where its own odometry
says), once clockwise and once counter-clockwise (the paper: 5 runs each, L = 4 m). Where it really stops
differs from where its odometry says it stopped by the return offset ε = p_abs − p_calc (start frame,
REP-103: x forward along the first side, y left). Two systematic errors explain the offsets:

* E_d = D_R / D_L, the ratio of the true wheel sizes (relative to the configured ones): a straight leg
  becomes an arc;
* E_b = b_true / b_configured, the wheelbase error: every turn is off.

A common scale of both wheels (E_s, the mean diameter) leaves a square closed and cannot be seen here; it
is measured by an optional straight run (``solve(..., straight=...)``). Everything below takes E_s = 1 unless
said: E_b is then the *effective* wheelbase, the one that gives the right turns with the configured mean
radius (b_true / E_s).

Derivation (exact, for a controller that moves the wheels exactly as the configured model says)
-----------------------------------------------------------------------------------------------

True wheel travel = configured travel × c, with c_L = 2 E_s / (E_d + 1), c_R = 2 E_s E_d / (E_d + 1)
(mean E_s, ratio E_d) and the true wheelbase b_t = E_b E_s b. A motion with left / right travel s_L, s_R is
an arc of length (s_L + s_R)/2 turning by (s_R − s_L)/b_t.

* Straight leg (configured travel L on both wheels)::

      length E_s L,   turn  β = (c_R − c_L) L / b_t = 2 L (E_d − 1) / ((E_d + 1) E_b b)          (1)

* Turn on the spot by ±90° (configured travel ±π b / 4, right wheel forward for a left turn)::

      turn  ±τ,  τ = (c_R + c_L)(π b / 4) / b_t = (π/2) / E_b,  i.e.  α := π/2 − τ = (π/2)(1 − 1/E_b)   (2)
      length ±(c_R − c_L) π b / 8 = ±E_s π b (E_d − 1) / (4 (E_d + 1))    (the wheel centre creeps)

:func:`square_return` chains four legs and four turns with these exact arcs.

First order (the paper's formulas): with the heading at the start of leg k = k(±π/2) + k(β ∓ α) and each
leg pointing β/2 further, summing L·(cos, sin) of the four legs and keeping first-order terms::

      counter-clockwise:  x = 2L(β − α),   y = 2L(α − β)
      clockwise:          x = −2L(α + β),  y = −2L(α + β)

so, from the centres of gravity of the clockwise and counter-clockwise offsets,

      α = −(x_cw + x_ccw) / (4L) = −(y_cw − y_ccw) / (4L)                                              (3)
      β = −(x_cw − x_ccw) / (4L) = −(y_cw + y_ccw) / (4L)                                              (4)

(the paper's Eqs. for α and β; :func:`first_order` averages the x and the y forms, the least-squares
solution of the four equations). Then the paper's geometry: the straight leg is an arc of radius
R = (L/2) / sin(β/2), the wheels run on R ± b/2, hence

      E_d = (R + b/2) / (R − b/2),     E_b = (π/2) / (π/2 − α)                                         (5)

which is (1) and (2) to first order. :func:`solve` refines this start by Gauss–Newton on the exact model
(:func:`square_return`), which matters for long sides: with L = 4 m and a 1 % wheel difference β is
≈ 4.6° per leg and the first-order E_d is off by ~0.1 %.

Correction (the paper's): left / right radius × c_L, c_R (with E_s = 1 the mean radius is kept), wheelbase
× E_b (× E_s with a straight run as well). The measure of the systematic error is E_max,syst = the larger of
the distances of the two centres of gravity from the origin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = ["Direction", "DriveErrors", "FirstOrder", "Solution", "centre_of_gravity", "corrected_geometry",
           "e_max_syst", "first_order", "solve", "square_return", "straight_return"]

Point = tuple[float, float]


class Direction(Enum):
    CW = "cw"  # clockwise: right turns
    CCW = "ccw"  # counter-clockwise: left turns

    @property
    def sign(self) -> int:
        return 1 if self is Direction.CCW else -1


@dataclass(frozen=True)
class DriveErrors:
    """The systematic errors: ``e_d`` = D_R / D_L (true, relative to configured), ``e_b`` = effective
    wheelbase / configured, ``e_s`` = true mean wheel size / configured (1 unless measured)."""

    e_d: float = 1.0
    e_b: float = 1.0
    e_s: float = 1.0

    @property
    def c_left(self) -> float:
        return 2.0 * self.e_s / (self.e_d + 1.0)

    @property
    def c_right(self) -> float:
        return 2.0 * self.e_s * self.e_d / (self.e_d + 1.0)


@dataclass(frozen=True)
class FirstOrder:
    """The paper's closed form: α [rad] turn error per corner, β [rad] heading change per leg, E_d, E_b."""

    alpha: float
    beta: float
    e_d: float
    e_b: float


@dataclass(frozen=True)
class Solution:
    """E_d, E_b from the exact model; ``residual`` [m] is the part of the offsets they do not explain
    (norm of the four-number misfit), ``first`` the paper's first-order answer it started from."""

    errors: DriveErrors
    first: FirstOrder
    residual: float
    iterations: int


def _arc(length: float, turn: float) -> tuple[float, float]:
    """Displacement (forward, left) of an arc of the given length [m] turning by ``turn`` [rad]."""
    if abs(turn) < 1e-9:
        return length * (1.0 - turn * turn / 6.0), length * turn / 2.0
    return length * math.sin(turn) / turn, length * (1.0 - math.cos(turn)) / turn


def _chain(pose: tuple[float, float, float], length: float, turn: float) -> tuple[float, float, float]:
    x, y, th = pose
    dx, dy = _arc(length, turn)
    c, s = math.cos(th), math.sin(th)
    return x + c * dx - s * dy, y + s * dx + c * dy, th + turn


def _leg(errors: DriveErrors, side: float, separation: float) -> tuple[float, float]:
    """(length, turn) of a straight leg, Eq. (1)."""
    e_d, e_b, e_s = errors.e_d, errors.e_b, errors.e_s
    return e_s * side, 2.0 * side * (e_d - 1.0) / ((e_d + 1.0) * e_b * separation)


def square_return(errors: DriveErrors, side: float, separation: float,
                  direction: Direction) -> tuple[float, float, float]:
    """The true pose (x, y, θ) in the start frame after a square of ``side`` [m] under perfect odometric
    control (four legs, four ±90° turns), for a robot with configured wheel separation ``separation`` [m]."""
    sign = direction.sign
    length, beta = _leg(errors, side, separation)
    e_d, e_b, e_s = errors.e_d, errors.e_b, errors.e_s
    tau = (math.pi / 2.0) / e_b
    creep = e_s * math.pi * separation * (e_d - 1.0) / (4.0 * (e_d + 1.0))
    pose = (0.0, 0.0, 0.0)
    for _ in range(4):
        pose = _chain(pose, length, beta)
        pose = _chain(pose, sign * creep, sign * tau)
    return pose


def straight_return(errors: DriveErrors, side: float, separation: float) -> tuple[float, float, float]:
    """The true pose after one straight leg of configured length ``side`` [m]."""
    return _chain((0.0, 0.0, 0.0), *_leg(errors, side, separation))


def centre_of_gravity(points: Sequence[Point]) -> Point:
    """Mean of the return offsets of several runs in one direction."""
    if not points:
        raise ValueError("no runs")
    a = np.asarray(points, dtype=float).reshape(-1, 2)
    return float(a[:, 0].mean()), float(a[:, 1].mean())


def e_max_syst(cw: Point, ccw: Point) -> float:
    """E_max,syst = max(r_cg,cw, r_cg,ccw) [m]."""
    return max(math.hypot(*cw), math.hypot(*ccw))


def first_order(cw: Point, ccw: Point, side: float, separation: float) -> FirstOrder:
    """The paper's formulas (3)–(5) from the centres of gravity of the clockwise and counter-clockwise
    return offsets [m], side length and configured wheel separation [m]."""
    _check(side, separation)
    (xcw, ycw), (xccw, yccw) = cw, ccw
    alpha = -((xcw + xccw) + (ycw - yccw)) / (8.0 * side)
    beta = -((xcw - xccw) + (ycw + yccw)) / (8.0 * side)
    if abs(beta) < 1e-12:
        e_d = 1.0
    else:
        radius = (side / 2.0) / math.sin(beta / 2.0)
        e_d = (radius + separation / 2.0) / (radius - separation / 2.0)
    if not 0.0 < e_d < math.inf or not abs(alpha) < math.pi / 2:
        raise ValueError(f"return offsets ({cw}, {ccw}) are too large for a {side} m square: "
                         "not a systematic odometry error")
    e_b = (math.pi / 2.0) / (math.pi / 2.0 - alpha)
    return FirstOrder(alpha, beta, e_d, e_b)


def _predicted(p: np.ndarray, side: float, separation: float, straight: float | None) -> np.ndarray:
    errors = DriveErrors(*p) if straight is not None else DriveErrors(p[0], p[1])
    cw = square_return(errors, side, separation, Direction.CW)
    ccw = square_return(errors, side, separation, Direction.CCW)
    out = [cw[0], cw[1], ccw[0], ccw[1]]
    if straight is not None:
        end = straight_return(errors, straight, separation)
        out += [end[0] - straight, end[1]]  # offset from where the odometry stopped: (straight, 0)
    return np.array(out)


def solve(cw: Point, ccw: Point, side: float, separation: float, *, straight: Point | None = None,
          straight_side: float | None = None, tol: float = 1e-13, max_iterations: int = 50) -> Solution:
    """E_d and E_b that reproduce the measured centres of gravity through the exact model, by Gauss–Newton
    from the first-order answer (least squares over the four numbers x_cw, y_cw, x_ccw, y_ccw).

    With ``straight``, the return offset of a straight run of configured length ``straight_side`` (default
    ``side``), E_s is solved for as well (six numbers, three unknowns); the square offsets scale with E_s,
    so knowing it also sharpens E_d and E_b."""
    first = first_order(cw, ccw, side, separation)
    measured = [cw[0], cw[1], ccw[0], ccw[1]]
    guess = [first.e_d, first.e_b]
    length = None
    if straight is not None:
        length = side if straight_side is None else straight_side
        _check(length, separation)
        measured += [straight[0], straight[1]]
        guess.append(math.hypot(length + straight[0], straight[1]) / length)  # chord / L: E_s to first order
    target, p = np.array(measured, dtype=float), np.array(guess)
    h = 1e-7
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported
        r = _predicted(p, side, separation, length) - target
        jac = np.empty((len(r), len(p)))
        for j in range(len(p)):
            q = p.copy()
            q[j] += h
            jac[:, j] = (_predicted(q, side, separation, length) - target - r) / h
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        p = p + step
        if not all(v > 0 for v in p):
            raise ValueError(f"return offsets ({cw}, {ccw}) admit no wheel ratio / wheelbase: not a systematic "
                             "odometry error")
        if float(np.max(np.abs(step))) < tol:
            break
    residual = float(np.linalg.norm(_predicted(p, side, separation, length) - target))
    return Solution(DriveErrors(*(float(v) for v in p)), first, residual, iterations)


def corrected_geometry(radius_left: float, radius_right: float, separation: float,
                       errors: DriveErrors) -> tuple[float, float, float]:
    """(left radius, right radius, wheel separation) [m] after the correction: radii × c_L, c_R, separation
    × E_b E_s (the true wheelbase b_t of the derivation)."""
    return radius_left * errors.c_left, radius_right * errors.c_right, separation * errors.e_b * errors.e_s


def _check(side: float, separation: float) -> None:
    if not (math.isfinite(side) and side > 0):
        raise ValueError(f"side must be a finite length > 0 m, got {side!r}")
    if not (math.isfinite(separation) and separation > 0):
        raise ValueError(f"separation must be a finite length > 0 m, got {separation!r}")
