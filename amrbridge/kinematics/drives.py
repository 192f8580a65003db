"""The seed's named drives as presets on the generic model, each with its parameters declared once.

Wheel order and names are part of each preset (they are the order of speed arrays and CAN mappings)::

    differential      skid_steer / mecanum          steered (CROMSCI)     ackermann / tricycle
                       (seed order for mecanum)
        x                    x                          x                   fl ─── fr    (front axle,
        ▲                    ▲                          ▲                    │      │     steered)
  left ─P─ right      fl(1) ─┼─ fr(4)               w2  w1                   │  x▲  │
                             P                       ╲ P                     rl ─P── rr  (P: rear axle
                      rl(2) ─┼─ rr(3)               w3                                    centre)

    omni: N wheels at α_i = 2πi/N; synchro: N steerable wheels at α_i = 2πi/N, all turning together;
    omnidrive: front (+d, 0) and rear (−d, 0) steerable; bicycle: front (+l_f, 0), rear (−l_r, 0).

Headings: every preset starts with all wheels rolling straight forward (heading 0), except omni wheels,
which roll tangentially counter-clockwise. Fixed wheels' β follow from that.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum

from amrbridge.kinematics.model import Coupling, DriveModel, SteeringGroup
from amrbridge.kinematics.wheels import Wheel, WheelType


class DriveType(Enum):
    DIFFERENTIAL = "differential"
    SKID_STEER = "skid_steer"
    MECANUM = "mecanum"
    OMNI = "omni"
    STEERED = "steered"
    TRICYCLE = "tricycle"
    SYNCHRO = "synchro"
    ACKERMANN = "ackermann"
    OMNIDRIVE = "omnidrive"
    BICYCLE = "bicycle"
    GENERIC = "generic"


@dataclass(frozen=True)
class Param:
    """One drive parameter: name (ros2_controllers' where the concept exists), unit, default, rule."""

    name: str
    unit: str
    description: str
    default: float | int | None = None  # None: required
    rule: str = "gt0"  # gt0 | ge0 | int_ge3 | any

    def check(self, value: float) -> str | None:
        """Return why ``value`` is invalid, or None."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"expected a finite number, got {value!r}"
        if self.rule == "gt0" and value <= 0:
            return f"must be > 0 {self.unit}, got {value}"
        if self.rule == "ge0" and value < 0:
            return f"must be >= 0 {self.unit}, got {value}"
        if self.rule == "int_ge3" and (int(value) != value or value < 3):
            return f"must be a whole number >= 3, got {value}"
        return None


def _heading0(alpha: float) -> float:
    """β that makes a wheel at angle α roll straight forward (heading 0)."""
    return math.pi / 2 - alpha


def _std(name: str, kind: WheelType, x: float, y: float, r: float, heading: float = 0.0, **kw) -> Wheel:
    """A standard-type wheel mounted at (x, y) with the given heading."""
    alpha = math.atan2(y, x) if (x or y) else 0.0
    return Wheel(name=name, type=kind, alpha=alpha, l=math.hypot(x, y), radius=r,
                 beta=heading - alpha + math.pi / 2, **kw)


def differential(wheel_radius: float, wheel_separation: float) -> DriveModel:
    """Seed: α_l = 90°, β_l = 0, α_r = −90°, β_r = 180°, d = wheel_separation / 2."""
    d = wheel_separation / 2
    return DriveModel(name="differential", wheels=(
        Wheel("left", WheelType.FIXED, alpha=math.pi / 2, l=d, radius=wheel_radius, beta=0.0),
        Wheel("right", WheelType.FIXED, alpha=-math.pi / 2, l=d, radius=wheel_radius, beta=math.pi),
    ))


def skid_steer(wheel_radius: float, wheel_separation: float, wheelbase: float) -> DriveModel:
    """Four fixed wheels at (±wheelbase/2, ±wheel_separation/2) that skid when turning."""
    hx, hy = wheelbase / 2, wheel_separation / 2
    k = WheelType.FIXED
    return DriveModel(name="skid_steer", wheels=(
        _std("front_left", k, hx, hy, wheel_radius, skid=True),
        _std("rear_left", k, -hx, hy, wheel_radius, skid=True),
        _std("rear_right", k, -hx, -hy, wheel_radius, skid=True),
        _std("front_right", k, hx, -hy, wheel_radius, skid=True),
    ))


def mecanum(wheel_radius: float, wheelbase: float, track_width: float) -> DriveModel:
    """Seed's PRIAMOS: α = 45°, 135°, −135°, −45°; β = 45°, −45°, 225°, 135° (heading 0);
    γ = −45°, 45°, −45°, 45°. wheelbase = track_width gives the seed's α exactly."""
    hx, hy = wheelbase / 2, track_width / 2
    k, q = WheelType.SWEDISH, math.pi / 4
    return DriveModel(name="mecanum", wheels=(
        _std("front_left", k, hx, hy, wheel_radius, gamma=-q),
        _std("rear_left", k, -hx, hy, wheel_radius, gamma=q),
        _std("rear_right", k, -hx, -hy, wheel_radius, gamma=-q),
        _std("front_right", k, hx, -hy, wheel_radius, gamma=q),
    ))


def omni(wheel_radius: float, wheel_distance: float, wheel_count: int = 3) -> DriveModel:
    """N Swedish 90° wheels (γ = 0) at α_i = 2πi/N, distance l, rolling tangentially (β = π)."""
    return DriveModel(name="omni", wheels=tuple(
        Wheel(f"w{i + 1}", WheelType.SWEDISH, alpha=2 * math.pi * i / wheel_count, l=wheel_distance,
              radius=wheel_radius, beta=math.pi)
        for i in range(int(wheel_count))))


def steered(wheel_radius: float, wheel_distance: float) -> DriveModel:
    """CROMSCI: three steerable standard wheels at α = 0°, 120°, −120°, distance d."""
    return DriveModel(name="steered", wheels=tuple(
        Wheel(f"w{i + 1}", WheelType.STEERABLE, alpha=a, l=wheel_distance, radius=wheel_radius,
              beta=_heading0(a))
        for i, a in enumerate((0.0, 2 * math.pi / 3, -2 * math.pi / 3))))


def tricycle(wheel_radius: float, wheelbase: float, wheel_separation: float) -> DriveModel:
    """Steered, driven front wheel at (wheelbase, 0); fixed rear wheels at (0, ±wheel_separation/2)
    with encoders. P is the rear axle centre (the seed's v is its speed)."""
    hy = wheel_separation / 2
    return DriveModel(name="tricycle", wheels=(
        _std("front", WheelType.STEERABLE, wheelbase, 0.0, wheel_radius),
        _std("rear_left", WheelType.FIXED, 0.0, hy, wheel_radius),
        _std("rear_right", WheelType.FIXED, 0.0, -hy, wheel_radius),
    ))


def synchro(wheel_radius: float, wheel_distance: float, wheel_count: int = 3) -> DriveModel:
    """N steerable wheels at α_i = 2πi/N, steered and driven together (one PARALLEL group)."""
    wheels = tuple(
        Wheel(f"w{i + 1}", WheelType.STEERABLE, alpha=a, l=wheel_distance, radius=wheel_radius,
              beta=_heading0(a))
        for i, a in enumerate(2 * math.pi * k / wheel_count for k in range(int(wheel_count))))
    return DriveModel(name="synchro", wheels=wheels,
                      groups=(SteeringGroup(Coupling.PARALLEL, tuple(w.name for w in wheels)),))


def ackermann(wheel_radius: float, wheelbase: float, track_width: float) -> DriveModel:
    """Rear fixed wheels at (0, ±d/2), front steerable wheels at (l, ±d/2) coupled by the Ackermann
    linkage; P is the rear axle centre (the seed's v_D)."""
    hy = track_width / 2
    return DriveModel(name="ackermann", wheels=(
        _std("rear_left", WheelType.FIXED, 0.0, hy, wheel_radius),
        _std("rear_right", WheelType.FIXED, 0.0, -hy, wheel_radius),
        _std("front_left", WheelType.STEERABLE, wheelbase, hy, wheel_radius),
        _std("front_right", WheelType.STEERABLE, wheelbase, -hy, wheel_radius),
    ), groups=(SteeringGroup(Coupling.ACKERMANN, ("front_left", "front_right")),))


def omnidrive(wheel_radius: float, wheel_distance: float) -> DriveModel:
    """Two independently steerable, driven wheels at (±d, 0) on the longitudinal axis."""
    return DriveModel(name="omnidrive", wheels=(
        _std("front", WheelType.STEERABLE, wheel_distance, 0.0, wheel_radius),
        _std("rear", WheelType.STEERABLE, -wheel_distance, 0.0, wheel_radius),
    ))


def bicycle(wheel_radius: float, front_distance: float, rear_distance: float) -> DriveModel:
    """Bicycle model with front and rear steering: wheels at (l_f, 0) and (−l_r, 0) from C."""
    return DriveModel(name="bicycle", wheels=(
        _std("front", WheelType.STEERABLE, front_distance, 0.0, wheel_radius),
        _std("rear", WheelType.STEERABLE, -rear_distance, 0.0, wheel_radius),
    ))


_R = Param("wheel_radius", "m", "wheel radius r")
_SEP = Param("wheel_separation", "m", "distance between the left and right wheels (2d)")
_BASE = Param("wheelbase", "m", "distance between the front and rear axles (l)")
_TRACK = Param("track_width", "m", "distance between the left and right wheels of an axle (d)")
_DIST = Param("wheel_distance", "m", "distance kinematic centre → each wheel mount (the seed's d)")
_COUNT = Param("wheel_count", "", "number of wheels", default=3, rule="int_ge3")


@dataclass(frozen=True)
class Preset:
    build: Callable[..., DriveModel]
    params: tuple[Param, ...]


PRESETS: Mapping[DriveType, Preset] = {
    DriveType.DIFFERENTIAL: Preset(differential, (_R, _SEP)),
    DriveType.SKID_STEER: Preset(skid_steer, (_R, _SEP, _BASE)),
    DriveType.MECANUM: Preset(mecanum, (_R, _BASE, _TRACK)),
    DriveType.OMNI: Preset(omni, (_R, _DIST, _COUNT)),
    DriveType.STEERED: Preset(steered, (_R, _DIST)),
    DriveType.TRICYCLE: Preset(tricycle, (_R, _BASE, _SEP)),
    DriveType.SYNCHRO: Preset(synchro, (_R, _DIST, _COUNT)),
    DriveType.ACKERMANN: Preset(ackermann, (_R, _BASE, _TRACK)),
    DriveType.OMNIDRIVE: Preset(omnidrive, (_R, _DIST)),
    DriveType.BICYCLE: Preset(bicycle, (_R, Param("front_distance", "m", "C → front axle (l_f)"),
                                        Param("rear_distance", "m", "C → rear axle (l_r)"))),
}
