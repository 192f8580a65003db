"""Drive units of the cia402 profile: the robot's ``limits`` as each drive's profile acceleration (0x6083),
profile deceleration (0x6084) and quick stop deceleration (0x6085). Pure.

A wheel's speed is linear in the body twist: r·cos γ·ψ̇ = J·ξ̇ with J its rolling-constraint row (seed, "wheel
constraints"), so its angular acceleration is bounded by the twist's axis limits A = (a_x, a_y, α_z)::

    |ψ̈| ≤ Σ_j |J_j|·A_j / |r·cos γ|            fixed and Swedish wheels (J at their fixed β)
    |ψ̈| ≤ (hypot(a_x, a_y) + |l|·α_z) / r      steerable wheels (J's first two entries are a unit vector in β)

The drive ramps its own profile velocity at these values, so it is never slower than what the command gate lets
through, and stops at the deceleration bound on a quick stop. An axis the wheel does not depend on (|J_j| = 0)
needs no limit; one it depends on without a limit leaves the drive's own value (None).

Acceleration units are velocity units per second (CiA 402's default): ψ̈ [rad/s² of the wheel] ×
gear_ratio × velocity_factor / 2π.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType, rolling_gain, rolling_row
from amrbridge.safety.config import Limits
from amrbridge.safety.limits import AxisLimits

__all__ = ["WheelRamps", "acceleration_units", "wheel_ramps"]

TAU = 2.0 * math.pi
UNSIGNED32_MAX = (1 << 32) - 1
_ZERO = 1e-12  # |J_j| below this: the wheel does not depend on axis j


@dataclass(frozen=True, slots=True)
class WheelRamps:
    """Bounds of one wheel's angular acceleration [rad/s²]; None where a limit the wheel depends on is off."""

    acceleration: float | None
    deceleration: float | None


def _axis(lim: AxisLimits, decel: bool) -> float | None:
    """The largest of an axis' forward / reverse acceleration (or deceleration) limits; None if it has none."""
    if decel:
        values = [lim.max_deceleration or lim.max_acceleration,
                  lim.max_deceleration_reverse or lim.max_deceleration or lim.max_acceleration]
    else:
        values = [lim.max_acceleration, lim.max_acceleration_reverse or lim.max_acceleration]
    known = [v for v in values if v is not None]
    return max(known) if known else None


def _bound(model: DriveModel, i: int, axes: Sequence[float | None]) -> float | None:
    w = model.wheels[i]
    if w.type in (WheelType.FIXED, WheelType.SWEDISH):
        row, gain = rolling_row(w), abs(rolling_gain(w))
        total = 0.0
        for j in range(3):
            if abs(row[j]) <= _ZERO:
                continue
            bound = axes[j]
            if bound is None:
                return None
            total += abs(float(row[j])) * bound
        return total / gain
    ax, ay, az = axes
    if ax is None or ay is None or (az is None and w.l != 0.0):
        return None
    return (math.hypot(ax, ay) + abs(w.l) * (az or 0.0)) / w.radius


def wheel_ramps(model: DriveModel, limits: Limits) -> list[WheelRamps]:
    """Acceleration and deceleration bounds of every wheel, in wheel order (see the module docstring)."""
    axes = (limits.linear.x, limits.linear.y, limits.angular.z)
    acc = [_axis(a, False) for a in axes]
    dec = [_axis(a, True) for a in axes]
    return [WheelRamps(_bound(model, i, acc), _bound(model, i, dec)) for i in range(model.n_wheels)]


def acceleration_units(rad_s2: float, gear_ratio: float, velocity_factor: float) -> int:
    """A wheel acceleration [rad/s²] in drive acceleration units (velocity units per second), rounded up (a ramp
    never slower than asked) and within UNSIGNED32."""
    if not (math.isfinite(rad_s2) and rad_s2 > 0):
        raise ValueError(f"acceleration must be a finite number > 0 rad/s^2, got {rad_s2!r}")
    return max(1, min(UNSIGNED32_MAX, math.ceil(rad_s2 * gear_ratio * velocity_factor / TAU - 1e-9)))
