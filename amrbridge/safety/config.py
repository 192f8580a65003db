"""The ``limits:`` and ``safety:`` sections of the robot YAML, declared once with units and rules."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from amrbridge.kinematics.angles import HeadingRange
from amrbridge.safety.limits import AxisLimits
from amrbridge.schema import Invalid, angle, spec


class Action(Enum):
    WARN = "warn"  # flag on …/status, count, keep driving
    LIMIT = "limit"  # also scale commands down by limit_scale while the check is flagged
    STOP = "stop"  # zero setpoints, latched (see HOLD_DOC)


HOLD_DOC = ("action stop latches: null = until a clear ({\"clear\": true} on …/estop); a number = also released "
            "once the check has passed for this long")


class Infeasible(Enum):
    REJECT = "reject"  # drop a twist that breaks a sliding constraint (the previous command stays)
    PROJECT = "project"  # use the nearest twist that meets every sliding constraint


@dataclass(frozen=True)
class LinearLimits:
    x: AxisLimits = spec(factory=AxisLimits)
    y: AxisLimits = spec(factory=AxisLimits)


@dataclass(frozen=True)
class AngularLimits:
    z: AxisLimits = spec(factory=AxisLimits)


@dataclass(frozen=True)
class SteeringLimits:
    min_angle: float | None = spec(None, unit="rad", doc="lowest heading a steerable wheel may take",
                                   rule=angle(math.pi))
    max_angle: float | None = spec(None, unit="rad", doc="highest heading a steerable wheel may take",
                                   rule=angle(math.pi))
    max_rate: float | None = spec(None, unit="rad/s", doc="steering rate limit", rule="gt0")
    align_tolerance: float = spec(0.05, unit="rad", doc="heading error under which a wheel drives at full speed",
                                  rule="ge0")

    def __post_init__(self) -> None:
        lo, hi = self.min_angle, self.max_angle
        if lo is not None and hi is not None and lo > hi:
            raise Invalid(f"min_angle {lo:g} rad > max_angle {hi:g} rad: no heading is allowed", path="min_angle")
        HeadingRange.of(lo, hi)  # within [−π, π] (raises ValueError: the loader places it)


@dataclass(frozen=True)
class Limits:
    linear: LinearLimits = spec(factory=LinearLimits)
    angular: AngularLimits = spec(factory=AngularLimits)
    max_wheel_speed: float | None = spec(None, unit="rad/s", doc="wheel saturation: scale the whole twist",
                                         rule="gt0")
    steering: SteeringLimits = spec(factory=SteeringLimits)

    @property
    def jerk_limited(self) -> bool:
        """A jerk limit on any axis: its second difference assumes equal control steps."""
        return any(a.max_jerk is not None or a.min_jerk is not None
                   for a in (self.linear.x, self.linear.y, self.angular.z))


@dataclass(frozen=True)
class CommandCaps:
    """Validation at the edge: a command beyond these is refused, not clipped."""

    max_linear: float = spec(10.0, unit="m/s", doc="refuse |vx|, |vy| above this", rule="gt0")
    max_angular: float = spec(20.0, unit="rad/s", doc="refuse |wz| above this", rule="gt0")
    max_payload: int = spec(4096, unit="bytes", doc="refuse larger cmd_vel payloads", rule="gt0")


@dataclass(frozen=True)
class TractionSettings:
    mu: float | None = spec(None, doc="friction coefficient; null = traction limits off", rule="gt0")
    action: Action = spec(Action.LIMIT, doc="limit keeps accelerations and v·ω under μ·g")


@dataclass(frozen=True)
class ResidualSettings:
    threshold: float = spec(0.05, unit="m/s", doc="forward-kinematics residual that flags slip", rule="gt0")
    action: Action = spec(Action.WARN, doc="warn | limit | stop while flagged")
    hold: float | None = spec(None, unit="s", doc=HOLD_DOC, rule="gt0")
    downweight: bool = spec(True, doc="odometry ignores the wheel named by the check while flagged")


@dataclass(frozen=True)
class TrackingSettings:
    tolerance: float = spec(2.0, unit="rad/s", doc="measured vs commanded wheel speed", rule="gt0")
    window: float = spec(0.5, unit="s", doc="how long the error must last", rule="gt0")
    acceleration: float = spec(20.0, unit="rad/s^2", doc="how fast a healthy wheel follows a command step",
                               rule="gt0")
    action: Action = spec(Action.STOP, doc="warn | limit | stop while flagged")
    hold: float | None = spec(None, unit="s", doc=HOLD_DOC, rule="gt0")


@dataclass(frozen=True)
class Safety:
    infeasible: Infeasible = spec(Infeasible.REJECT, doc="reject | project")
    limit_scale: float = spec(0.5, doc="command scale while a check with action 'limit' is flagged",
                              rule="unit_interval")
    commands: CommandCaps = spec(factory=CommandCaps)
    traction: TractionSettings = spec(factory=TractionSettings)
    residual: ResidualSettings = spec(factory=ResidualSettings)
    tracking: TrackingSettings = spec(factory=TrackingSettings)
