"""Planar odometry: integrate a body twist into a pose, and turn wheel-encoder counts into wheel motion.

Conventions (ROS REP-103): x forward, y left, θ counter-clockwise from the world x axis; SI units, radians.
These run once per CAN frame, so the scalar paths use :mod:`math` and plain floats (numpy's per-call
overhead alone would exceed the budget); the ``*_many`` variant for log replay uses numpy.

Errors: bad arguments to the pure functions raise ``ValueError`` naming the argument and value; a raw count
that does not fit its counter came off the bus and raises :class:`amrbridge.errors.ProtocolError`
(itself a ``ValueError``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import Enum
from typing import Final

import numpy as np
import numpy.typing as npt

from amrbridge.errors import ProtocolError

__all__ = [
    "SMALL_ANGLE",
    "EncoderCounter",
    "Integration",
    "Pose2D",
    "Twist2D",
    "WheelOdometryInput",
    "geometric_differential_step",
    "integrate",
    "integrate_many",
    "normalize_angle",
    "wrap_delta",
]

#: Below this |Δθ| [rad] the SE(2) coefficients sin(Δθ)/Δθ and (1 − cos Δθ)/Δθ are taken from their
#: Taylor series (truncation error < Δθ⁶/5040 ≈ 2e-22, far below one ulp); above it from the closed form.
SMALL_ANGLE: Final = 1e-3

_TWO_PI: Final = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Planar pose of the robot frame in the world (odom) frame: x [m], y [m], theta [rad]."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


@dataclass(frozen=True, slots=True)
class Twist2D:
    """Body-frame velocity: vx forward [m/s], vy left [m/s], wz counter-clockwise [rad/s]."""

    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0


class Integration(Enum):
    """How :func:`integrate` advances a pose under a twist held constant over dt."""

    EXACT = "exact"  #: closed-form SE(2) exponential: exact for a constant body twist
    RK2 = "rk2"  #: heading at the midpoint of the step; global error O(dt²)
    EULER = "euler"  #: heading at the start of the step; global error O(dt)


def positional_new(cls):
    """``cls(*fields)`` for a slotted dataclass without ``__init__`` (a frozen one's ``__init__`` sets every field
    through ``object.__setattr__``: ~1.3 µs for OdometryStep, ~0.5 µs this way); the class itself if it has a
    ``__post_init__`` (nothing may be skipped). Same object, same fields: tested equal to the constructor."""
    names = [f.name for f in fields(cls)]
    if hasattr(cls, "__post_init__") or getattr(cls, "__slots__", None) is None:
        return cls
    setters = [getattr(cls, n).__set__ for n in names]
    src = ", ".join(f"a{i}" for i in range(len(names)))
    body = "".join(f"    s{i}(o, a{i})\n" for i in range(len(names)))
    namespace = {"new": object.__new__, "cls": cls, **{f"s{i}": f for i, f in enumerate(setters)}}
    exec(f"def make({src}):\n    o = new(cls)\n{body}    return o\n", namespace)  # noqa: S102
    return namespace["make"]


_new_pose = positional_new(Pose2D)


def normalize_angle(angle: float) -> float:
    """Wrap ``angle`` [rad] into (−π, π]. ``math.remainder`` is exact, so small angles pass unchanged."""
    a = math.remainder(angle, _TWO_PI)  # in [−π, π]
    return a + _TWO_PI if a <= -math.pi else a


def _normalize_angles(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    r = a - _TWO_PI * np.round(a / _TWO_PI)
    r = np.where(r <= -math.pi, r + _TWO_PI, r)
    return np.where(r > math.pi, r - _TWO_PI, r)


def _require_finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")


def integrate(pose: Pose2D, twist: Twist2D, dt: float, method: Integration = Integration.EXACT) -> Pose2D:
    """Advance ``pose`` by the body ``twist`` held constant for ``dt`` [s]; theta of the result in (−π, π].

    EXACT is the SE(2) exponential. In the start frame the velocity at time τ is Rz(ω τ)·(vx, vy), so the
    displacement is ∫₀^dt Rz(ω τ) dτ·(vx, vy) = dt·[[a, −b], [b, a]]·(vx, vy) with Δθ = ω·dt,
    a = sin(Δθ)/Δθ and b = (1 − cos Δθ)/Δθ = 2·sin²(Δθ/2)/Δθ (the half-angle form avoids cancellation).
    RK2 and EULER move straight along the heading at the middle / start of the step.

    Raises:
        ValueError: ``dt`` is not a finite number > 0, a pose or twist field is not finite, or ``method``
            is not an :class:`Integration`.
    """
    x, y, th = pose.x, pose.y, pose.theta
    vx, vy, wz = twist.vx, twist.vy, twist.wz
    if not 0.0 < dt < math.inf:  # also rejects NaN
        raise ValueError(f"dt must be a finite duration > 0 s, got {dt!r}")
    isfinite = math.isfinite
    if not (isfinite(x) and isfinite(y) and isfinite(th) and isfinite(vx) and isfinite(vy) and isfinite(wz)):
        _require_finite(**{"pose.x": x, "pose.y": y, "pose.theta": th,
                           "twist.vx": vx, "twist.vy": vy, "twist.wz": wz})
    dth = wz * dt
    if method is Integration.EXACT:
        if -SMALL_ANGLE < dth < SMALL_ANGLE:
            t2 = dth * dth
            a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0)  # 1 − Δθ²/6 + Δθ⁴/120
            b = 0.5 * dth * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0))  # Δθ/2 − Δθ³/24 + Δθ⁵/720
        else:
            s = math.sin(0.5 * dth)
            a = math.sin(dth) / dth
            b = 2.0 * s * s / dth
        dxb = dt * (a * vx - b * vy)
        dyb = dt * (b * vx + a * vy)
        ref = th
    elif method is Integration.RK2:
        dxb, dyb, ref = vx * dt, vy * dt, th + 0.5 * dth
    elif method is Integration.EULER:
        dxb, dyb, ref = vx * dt, vy * dt, th
    else:
        raise ValueError(f"method must be an Integration, got {method!r}")
    c, s = math.cos(ref), math.sin(ref)
    return _new_pose(x + c * dxb - s * dyb, y + s * dxb + c * dyb, normalize_angle(th + dth))


def integrate_many(
    pose0: Pose2D,
    twists: npt.ArrayLike,
    dts: npt.ArrayLike,
    method: Integration = Integration.EXACT,
) -> npt.NDArray[np.float64]:
    """Replay N body twists (N×3: vx, vy, wz) held for dts (N,) [s] from ``pose0``; same maths as a loop of
    :func:`integrate`, vectorised for log replay.

    Returns:
        (N+1)×3 array of (x, y, theta), row 0 being ``pose0``; every theta wrapped into (−π, π].

    Raises:
        ValueError: wrong shapes, a non-finite value (named by index), a dt ≤ 0, or an unknown method.
    """
    tw = np.asarray(twists, dtype=np.float64)
    dt = np.asarray(dts, dtype=np.float64)
    if tw.ndim != 2 or tw.shape[1] != 3:
        raise ValueError(f"twists must have shape (N, 3), got {tw.shape}")
    n = tw.shape[0]
    if dt.shape != (n,):
        raise ValueError(f"dts must have shape ({n},) to match twists, got {dt.shape}")
    _require_finite(**{"pose0.x": pose0.x, "pose0.y": pose0.y, "pose0.theta": pose0.theta})
    bad = np.argwhere(~np.isfinite(tw))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"twists[{i}, {j}] must be finite, got {tw[i, j]!r}")
    bad_dt = np.flatnonzero(~((dt > 0.0) & np.isfinite(dt)))
    if bad_dt.size:
        raise ValueError(f"dts[{bad_dt[0]}] must be a finite duration > 0 s, got {dt[bad_dt[0]]!r}")

    vx, vy, wz = tw[:, 0], tw[:, 1], tw[:, 2]
    dth = wz * dt
    # Unwrapped heading at each sample; wrapping only at the end changes nothing but round-off.
    heading = pose0.theta + np.concatenate(([0.0], np.cumsum(dth)))
    start = heading[:-1]
    if method is Integration.EXACT:
        small = np.abs(dth) < SMALL_ANGLE
        safe = np.where(small, 1.0, dth)
        t2 = dth * dth
        a = np.where(small, 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0), np.sin(dth) / safe)
        b = np.where(small, 0.5 * dth * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0)),
                     2.0 * np.sin(0.5 * dth) ** 2 / safe)
        dxb, dyb, ref = dt * (a * vx - b * vy), dt * (b * vx + a * vy), start
    elif method is Integration.RK2:
        dxb, dyb, ref = vx * dt, vy * dt, start + 0.5 * dth
    elif method is Integration.EULER:
        dxb, dyb, ref = vx * dt, vy * dt, start
    else:
        raise ValueError(f"method must be an Integration, got {method!r}")
    c, s = np.cos(ref), np.sin(ref)
    out = np.empty((n + 1, 3))
    out[0, :2] = pose0.x, pose0.y
    out[1:, 0] = pose0.x + np.cumsum(c * dxb - s * dyb)
    out[1:, 1] = pose0.y + np.cumsum(s * dxb + c * dyb)
    out[:, 2] = _normalize_angles(heading)
    return out


def geometric_differential_step(
    ds_left: float, ds_right: float, half_track: float
) -> tuple[float, float, float]:
    """The seed's geometric differential-drive step, in the robot frame at the start of the step.

    Args:
        ds_left, ds_right: distance rolled by each wheel over the step [m] (forward positive).
        half_track: d, distance from the kinematic centre to each wheel [m].

    Returns:
        (Δx, Δy, Δθ) [m, m, rad]: Δθ = (Δs_r − Δs_l)/(2d); the chord Δs = 2R·sin(Δθ/2) with turning radius
        R = d(Δs_r + Δs_l)/(Δs_r − Δs_l) (positive for a left curve); Δx = Δs·cos(Δθ/2), Δy = Δs·sin(Δθ/2).
        Δθ is not wrapped.

    Raises:
        ValueError: a distance is not finite, or ``half_track`` is not a finite number > 0.
    """
    if not (math.isfinite(ds_left) and math.isfinite(ds_right)):
        _require_finite(ds_left=ds_left, ds_right=ds_right)
    if not 0.0 < half_track < math.inf:
        raise ValueError(f"half_track must be a finite distance > 0 m, got {half_track!r}")
    dth = (ds_right - ds_left) / (2.0 * half_track)
    h = 0.5 * dth
    if -SMALL_ANGLE < dth < SMALL_ANGLE:
        # Straight-line limit, R → ∞: 2R·sin(h) = Δs_m·sin(h)/h, from its series (h < 5e-4).
        h2 = h * h
        chord = 0.5 * (ds_left + ds_right) * (1.0 - h2 / 6.0 * (1.0 - h2 / 20.0))
    else:
        radius = half_track * (ds_right + ds_left) / (ds_right - ds_left)
        chord = 2.0 * radius * math.sin(h)
    # REP-103 has x forward; the seed has y forward here, so it writes Δx = Δs·sin(Δθ/2), Δy = Δs·cos(Δθ/2).
    return chord * math.cos(h), chord * math.sin(h), dth


# --- encoders -------------------------------------------------------------------------------------------


def _check_bits(bits: int) -> None:
    if type(bits) is not int or not 1 <= bits <= 64:
        raise ValueError(f"bits must be an int in [1, 64], got {bits!r}")


def wrap_delta(prev: int, curr: int, bits: int) -> int:
    """Shortest signed step from ``prev`` to ``curr`` on a counter that wraps at 2**bits [ticks].

    The result d satisfies prev + d ≡ curr (mod 2**bits) and −2**(bits−1) ≤ d < 2**(bits−1); an exact
    half-turn is ambiguous and reported as negative. Works for signed and unsigned raw values alike, since
    both are the same residue mod 2**bits.

    Raises:
        ValueError: ``bits`` is not an int in [1, 64].
    """
    _check_bits(bits)
    return wrap_delta_unchecked(prev, curr, bits)


def wrap_delta_unchecked(prev: int, curr: int, bits: int) -> int:
    """:func:`wrap_delta` for callers that validated ``bits`` once (the per-frame path)."""
    d = (curr - prev) & ((1 << bits) - 1)
    return d - (1 << bits) if d >> (bits - 1) else d


class EncoderCounter:
    """Turns a wrapping raw position count into signed tick increments. State: the last raw count only.

    The first sample (and the first after :meth:`rebaseline`) only sets the baseline and yields 0, so a
    reconnect does not show up as a jump. Between samples the wheel must move less than half the counter
    range, or the direction is misread (at 32 bits that is never an issue; at 16 bits and 4096 ticks/rev,
    8 revolutions per sample).
    """

    __slots__ = ("_bits", "_hi", "_last", "_lo", "_rad_per_tick", "_signed", "_ticks_per_rev")
    _ticks_per_rev: float
    _rad_per_tick: float
    _bits: int
    _signed: bool
    _lo: int
    _hi: int
    _last: int | None

    def __init__(self, ticks_per_rev: float, bits: int = 32, *, signed: bool = False) -> None:
        """Args:
            ticks_per_rev: counts per wheel revolution (after quadrature and gearing); may be non-integer.
            bits: counter width, 1..64.
            signed: raw values are two's-complement in [−2**(bits−1), 2**(bits−1)); else [0, 2**bits).

        Raises:
            ValueError: ``ticks_per_rev`` is not a finite number > 0, ``bits`` is out of range, or
                ``signed`` is not a bool.
        """
        if isinstance(ticks_per_rev, bool) or not isinstance(ticks_per_rev, numbers.Real) \
                or not 0.0 < ticks_per_rev < math.inf:
            raise ValueError(f"ticks_per_rev must be a finite number > 0, got {ticks_per_rev!r}")
        _check_bits(bits)
        if not isinstance(signed, bool):
            raise ValueError(f"signed must be a bool, got {signed!r}")
        self._ticks_per_rev = float(ticks_per_rev)
        self._rad_per_tick = _TWO_PI / self._ticks_per_rev
        self._bits = bits
        self._signed = signed
        self._lo = -(1 << (bits - 1)) if signed else 0
        self._hi = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1
        self._last = None

    @property
    def bits(self) -> int:
        return self._bits

    @property
    def signed(self) -> bool:
        return self._signed

    @property
    def ticks_per_rev(self) -> float:
        return self._ticks_per_rev

    @property
    def raw_range(self) -> tuple[int, int]:
        """Inclusive (min, max) raw count."""
        return self._lo, self._hi

    @property
    def last_raw(self) -> int | None:
        """The baseline for the next :meth:`update`, or None before the first sample."""
        return self._last

    def check_raw(self, raw: int) -> int:
        """Return ``raw`` as an int if it is one inside :attr:`raw_range`.

        Raises:
            ProtocolError: ``raw`` is not an integer (bools and floats included) or is out of range.
        """
        if type(raw) is not int:
            if isinstance(raw, bool) or not isinstance(raw, numbers.Integral):  # numpy ints are fine
                raise ProtocolError(f"raw count must be an int in [{self._lo}, {self._hi}], "
                                    f"got {raw!r} ({type(raw).__name__})")
            raw = int(raw)
        if not self._lo <= raw <= self._hi:
            kind = "signed" if self._signed else "unsigned"
            raise ProtocolError(f"raw count {raw} outside the {self._bits}-bit {kind} range "
                                f"[{self._lo}, {self._hi}]")
        return raw

    def update(self, raw: int) -> int:
        """Take a new raw count and return the ticks moved since the last one (0 for a first sample).

        Raises:
            ProtocolError: see :meth:`check_raw`; the state is left unchanged.
        """
        if type(raw) is not int or not self._lo <= raw <= self._hi:
            raw = self.check_raw(raw)
        prev, self._last = self._last, raw
        return 0 if prev is None else wrap_delta(prev, raw, self._bits)

    def rebaseline(self) -> None:
        """Forget the baseline (e.g. after a reconnect); the next :meth:`update` returns 0."""
        self._last = None

    def ticks_to_radians(self, ticks: float) -> float:
        """Wheel angle [rad] for ``ticks`` counts."""
        return ticks * self._rad_per_tick

    def __repr__(self) -> str:
        return (f"EncoderCounter(ticks_per_rev={self._ticks_per_rev!r}, bits={self._bits}, "
                f"signed={self._signed}, last_raw={self._last!r})")


def _require_dt(dt: float) -> None:
    if not 0.0 < dt < math.inf:
        raise ValueError(f"dt must be a finite duration > 0 s, got {dt!r}")


def _per_wheel(value: float | Sequence[float], n: int, name: str) -> tuple[float, ...]:
    vals = (float(value),) * n if isinstance(value, (float, int, numbers.Real)) else tuple(value)
    if len(vals) != n:
        raise ValueError(f"{name} must be one number or {n} numbers, got {len(vals)}")
    return vals


@dataclass(frozen=True, slots=True)
class WheelOdometryInput:
    """What the wheels did over one sample interval, in wheel order (e.g. (left, right)).

    Attributes:
        delta_angle: wheel rotation over the interval [rad].
        omega: mean wheel angular speed over the interval [rad/s].
        dt: interval length [s].
    """

    delta_angle: tuple[float, ...]
    omega: tuple[float, ...]
    dt: float

    @classmethod
    def from_tick_deltas(
        cls, delta_ticks: Sequence[float], ticks_per_rev: float | Sequence[float], dt: float
    ) -> WheelOdometryInput:
        """From counter increments (see :meth:`EncoderCounter.update`): Δangle = 2π·Δticks/tpr, ω = Δangle/dt.

        Raises:
            ValueError: dt not finite and > 0, a value not finite or a ticks_per_rev ≤ 0, or lengths differ.
        """
        _require_dt(dt)
        ticks = tuple(delta_ticks)
        tprs = _per_wheel(ticks_per_rev, len(ticks), "ticks_per_rev")
        angles = []
        for i, (t, tpr) in enumerate(zip(ticks, tprs, strict=True)):
            if not math.isfinite(t):
                raise ValueError(f"delta_ticks[{i}] must be finite, got {t!r}")
            if not 0.0 < tpr < math.inf:
                raise ValueError(f"ticks_per_rev[{i}] must be a finite number > 0, got {tpr!r}")
            angles.append(_TWO_PI * t / tpr)
        return cls(tuple(angles), tuple(a / dt for a in angles), dt)

    @classmethod
    def from_counters(
        cls, counters: Sequence[EncoderCounter], raws: Sequence[int], dt: float
    ) -> WheelOdometryInput:
        """Feed one raw count to each counter and convert the increments. All inputs are checked before
        any counter is touched, so a bad frame leaves every baseline as it was.

        Raises:
            ValueError: dt not finite and > 0, or the number of raws differs from the number of counters.
            ProtocolError: a raw count does not fit its counter.
        """
        _require_dt(dt)
        if len(raws) != len(counters):
            raise ValueError(f"raws must have one count per counter ({len(counters)}), got {len(raws)}")
        checked = [c.check_raw(r) for c, r in zip(counters, raws, strict=True)]
        angles = tuple(c.ticks_to_radians(c.update(r)) for c, r in zip(counters, checked, strict=True))
        return cls(angles, tuple(a / dt for a in angles), dt)

    @classmethod
    def from_velocities(cls, omega: Sequence[float], dt: float) -> WheelOdometryInput:
        """From wheel speed readings [rad/s] held over ``dt`` [s]: Δangle = ω·dt.

        Raises:
            ValueError: dt not finite and > 0, or a speed not finite.
        """
        _require_dt(dt)
        w = tuple(omega)
        for i, v in enumerate(w):
            if not math.isfinite(v):
                raise ValueError(f"omega[{i}] must be finite, got {v!r}")
        return cls(tuple(v * dt for v in w), w, dt)

    def travel(self, radius: float | Sequence[float]) -> tuple[float, ...]:
        """Distance rolled by each wheel, Δs = r·Δangle [m], for wheel radius/radii [m]."""
        rs = _per_wheel(radius, len(self.delta_angle), "radius")
        return tuple(r * a for r, a in zip(rs, self.delta_angle, strict=True))

    def rim_speeds(self, radius: float | Sequence[float]) -> tuple[float, ...]:
        """Rim speed of each wheel, v = r·ω [m/s], for wheel radius/radii [m]."""
        rs = _per_wheel(radius, len(self.omega), "radius")
        return tuple(r * w for r, w in zip(rs, self.omega, strict=True))
