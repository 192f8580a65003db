"""Per-axis velocity, acceleration and jerk limits with ros2_controllers' names and semantics.

Parameters per axis (``linear.x``, ``linear.y``, ``angular.z``), each off when absent or null::

    max_velocity, min_velocity            min defaults to −max
    max_acceleration, max_deceleration    |v| growing / shrinking, moving forward (deceleration defaults to
                                          acceleration)
    max_acceleration_reverse, max_deceleration_reverse   the same while moving backwards (default: forward)
    max_jerk, min_jerk                    change of acceleration; min defaults to −max

Applied in ros2_controllers' order: jerk, then acceleration, then velocity, each from the previous two
commanded values v0 (one period ago) and v1 (two periods ago). Per-axis limiting changes the path's
curvature when it bites; wheel saturation (saturation.py) keeps it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from amrbridge.schema import spec


@dataclass(frozen=True)
class AxisLimits:
    max_velocity: float | None = spec(None, unit="m/s or rad/s", doc="upper velocity bound", rule="ge0")
    min_velocity: float | None = spec(None, unit="m/s or rad/s", doc="lower velocity bound (default −max)")
    max_acceleration: float | None = spec(None, unit="/s^2", doc="|v| growing, moving forward", rule="gt0")
    max_deceleration: float | None = spec(None, unit="/s^2", doc="|v| shrinking, forward (default: max_acceleration)",
                                         rule="gt0")
    max_acceleration_reverse: float | None = spec(None, unit="/s^2", doc="|v| growing, backwards (default: forward)",
                                                 rule="gt0")
    max_deceleration_reverse: float | None = spec(None, unit="/s^2", doc="|v| shrinking, backwards (default: forward)",
                                                 rule="gt0")
    max_jerk: float | None = spec(None, unit="/s^3", doc="upper bound of the change of acceleration", rule="gt0")
    min_jerk: float | None = spec(None, unit="/s^3", doc="lower bound (default −max_jerk)")

    def __post_init__(self) -> None:
        lo, hi = self.min_velocity, self.max_velocity
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"min_velocity {lo} > max_velocity {hi}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f) is not None for f in self.__dataclass_fields__)


def limit_velocity(v: float, lim: AxisLimits) -> float:
    hi = lim.max_velocity
    lo = lim.min_velocity if lim.min_velocity is not None else (-hi if hi is not None else None)
    if hi is not None and v > hi:
        v = hi
    if lo is not None and v < lo:
        v = lo
    return v


def limit_acceleration(v: float, v0: float, dt: float, lim: AxisLimits) -> float:
    dv = v - v0
    if dv == 0.0:
        return v
    forward = v0 > 0.0 or (v0 == 0.0 and v > 0.0)
    speeding_up = (dv > 0.0) == forward  # |v| grows
    if forward:
        a = lim.max_acceleration if speeding_up else (lim.max_deceleration or lim.max_acceleration)
    else:
        fwd = lim.max_acceleration if speeding_up else (lim.max_deceleration or lim.max_acceleration)
        a = (lim.max_acceleration_reverse if speeding_up else lim.max_deceleration_reverse) or fwd
    if a is None:
        return v
    step = a * dt
    return v0 + max(-step, min(step, dv))


def limit_jerk(v: float, v0: float, v1: float, dt: float, lim: AxisLimits) -> float:
    hi = lim.max_jerk
    lo = lim.min_jerk if lim.min_jerk is not None else (-hi if hi is not None else None)
    if hi is None and lo is None:
        return v
    dv, dv0 = v - v0, v0 - v1
    dt2 = dt * dt
    da = dv - dv0  # = jerk · dt²
    if hi is not None and da > hi * dt2:
        da = hi * dt2
    if lo is not None and da < lo * dt2:
        da = lo * dt2
    return v0 + dv0 + da


def limit(v: float, v0: float, v1: float, dt: float, lim: AxisLimits) -> float:
    """ros2_controllers' order: jerk → acceleration → velocity."""
    if not math.isfinite(v):
        raise ValueError(f"limit: non-finite command {v!r}")
    v = limit_jerk(v, v0, v1, dt, lim)
    v = limit_acceleration(v, v0, dt, lim)
    return limit_velocity(v, lim)
