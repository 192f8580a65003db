"""Wheel types of the seed and their rolling and sliding constraint rows, in REP-103 axes.

Geometry of one wheel, seen from above (robot frame R: x forward, y left, θ counter-clockwise)::

                 x_R (forward)
                  ▲          A = (l·cos α, l·sin α): wheel mount point
                  │         ●───► e_slide = ( cos(α+β), sin(α+β) )
                  │       ╱ │
                  │   l ╱   ▼ e_roll  = ( sin(α+β), −cos(α+β) ),  heading φ = α + β − π/2
                  │   ╱ α
     y_R ◄────────P             P: kinematic centre, origin of R (arrows schematic)

A wheel frame W sits at A. The seed builds it in three steps: rotate by α (x along P→A), translate by l,
rotate by β − π/2 (x along the wheel's rolling direction). So in the robot frame

    rolling direction  e_roll  = ( sin(α+β), −cos(α+β) )   (heading φ = α + β − π/2)
    sliding direction  e_slide = ( cos(α+β),  sin(α+β) )   (e_roll turned +90°)

and the contact point A moves with v_A = (ẋ − θ̇·l·sin α, ẏ + θ̇·l·cos α) for a body twist ξ̇_R = (ẋ, ẏ, θ̇).
Projecting v_A on the two directions gives the seed's rows exactly (its derivation is right here):

    rolling constraint  [ sin(α+β)  −cos(α+β)  −l·cos β ] ξ̇_R = r·ψ̇
    sliding constraint  [ cos(α+β)   sin(α+β)   l·sin β ] ξ̇_R = 0

Positive ψ̇ rolls the wheel along e_roll. For a fixed wheel β is a constant, for a steerable wheel β(t).

Outside the amrbridge core a steerable wheel's angle is always its *heading* φ (angle of e_roll from x_R,
0 = rolling straight forward); β is internal. ``heading = α + β − π/2``.

Castor (offset d_c > 0 between the steering axis at A and the contact point C = A + d_c·e_roll): C rotates
with the robot *and* with the castor, at θ̇ + β̇, so

    rolling   [ sin(α+β)  −cos(α+β)  −l·cos β       ] ξ̇_R = r·ψ̇
    sliding   [ cos(α+β)   sin(α+β)   d_c + l·sin β ] ξ̇_R + d_c·β̇ = 0

The seed writes the sliding side as ``−d_c·β̇`` alone; that drops the robot's own rotation, which swings the
offset arm too. The derivation wins (``test_castor_sliding_includes_body_rotation`` checks it numerically).
The castor's sliding row never constrains the body: any twist is met by some β̇, so it is not in S.

Swedish (rollers at angle γ to the wheel plane): the motion along the rollers is free, so only the
component along e_roll turned by γ is driven:

    rolling   [ sin(α+β+γ)  −cos(α+β+γ)  −l·cos(β+γ) ] ξ̇_R = r·ψ̇·cos γ

The seed also writes a "sliding" row ``= r·ψ̇·sin γ``; that row carries the free roller speed, so it is no
constraint at all and a Swedish wheel adds nothing to S. γ = 0 is the "Swedish 90°" (omni) wheel,
γ = ±π/4 the mecanum wheel; γ = ±π/2 would make the wheel undriveable and is refused.

Spherical: rolls in any direction; β follows the motion. No constraint on the body, no row in S.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from amrbridge.kinematics.angles import wrap_angle

#: Below this a length, speed or cos γ counts as zero (one epsilon for the whole kinematics package).
EPS = 1e-9


class WheelType(Enum):
    FIXED = "fixed"
    STEERABLE = "steerable"
    CASTOR = "castor"
    SWEDISH = "swedish"
    SPHERICAL = "spherical"


#: Wheel types whose sliding constraint restricts the body: they make up S.
CONSTRAINING = frozenset({WheelType.FIXED, WheelType.STEERABLE})
#: Wheel types whose β is a variable (steered actively or by the ground).
STEERED = frozenset({WheelType.STEERABLE, WheelType.CASTOR, WheelType.SPHERICAL})


def heading_from_beta(alpha: float, beta: float) -> float:
    """Rolling-direction heading φ = α + β − π/2 [rad], wrapped to (−π, π]."""
    return wrap_angle(alpha + beta - math.pi / 2)


def beta_from_heading(alpha: float, heading: float) -> float:
    """Inverse of :func:`heading_from_beta`: β = φ − α + π/2 [rad] (not wrapped)."""
    return heading - alpha + math.pi / 2


@dataclass(frozen=True)
class Wheel:
    """One wheel of the seed's model.

    Attributes:
        name: unique wheel name (used in config, CAN mapping and status).
        type: the wheel type.
        alpha: α, angle of the mount point A from x_R [rad].
        l: distance kinematic centre → mount point A [m] (the seed's d).
        radius: wheel radius r [m], > 0.
        beta: β [rad]; the constant angle of a fixed or Swedish wheel, the initial angle of a steered one.
        gamma: γ [rad], Swedish only: roller angle to the wheel plane (0 = omni, ±π/4 = mecanum).
        offset: d_c [m], castor only: steering axis → contact point, > 0.
        measured: the wheel has an encoder whose speed enters forward kinematics.
        skid: the wheel is meant to slip sideways (skid-steer): its sliding row counts in the
            maneuverability degrees, which are about the geometry, but not in forward kinematics.
    """

    name: str
    type: WheelType
    alpha: float
    l: float
    radius: float
    beta: float = 0.0
    gamma: float = 0.0
    offset: float = 0.0
    measured: bool = True
    skid: bool = False

    def __post_init__(self) -> None:
        for field in ("alpha", "l", "radius", "beta", "gamma", "offset"):
            v = getattr(self, field)
            if not math.isfinite(v):
                raise ValueError(f"wheel {self.name!r}: {field} must be finite, got {v!r}")
        if self.radius <= 0:
            raise ValueError(f"wheel {self.name!r}: radius must be > 0 m, got {self.radius}")
        if self.l < 0:
            raise ValueError(f"wheel {self.name!r}: l must be >= 0 m, got {self.l}")
        if self.type is WheelType.CASTOR and self.offset <= 0:
            raise ValueError(f"wheel {self.name!r}: a castor needs offset d_c > 0 m, got {self.offset}")
        if self.type is WheelType.SWEDISH and abs(math.cos(self.gamma)) < 1e-6:
            raise ValueError(f"wheel {self.name!r}: gamma = ±π/2 leaves the Swedish wheel undriveable")
        if self.type is not WheelType.SWEDISH and self.gamma != 0.0:
            raise ValueError(f"wheel {self.name!r}: gamma is only for swedish wheels")
        if self.type is not WheelType.CASTOR and self.offset != 0.0:
            raise ValueError(f"wheel {self.name!r}: offset is only for castor wheels")

    @property
    def position(self) -> tuple[float, float]:
        """Mount point A in the robot frame (x, y) [m]."""
        return self.l * math.cos(self.alpha), self.l * math.sin(self.alpha)

    @property
    def heading(self) -> float:
        """Heading of the rolling direction at the configured β [rad]."""
        return heading_from_beta(self.alpha, self.beta)


def rolling_row(w: Wheel, beta: float | None = None) -> np.ndarray:
    """Rolling-constraint row J with ``J · ξ̇_R = r·ψ̇·cos γ`` (γ = 0 except for Swedish wheels)."""
    b = w.beta if beta is None else beta
    a = w.alpha + b + w.gamma
    return np.array([math.sin(a), -math.cos(a), -w.l * math.cos(b + w.gamma)])


def sliding_row(w: Wheel, beta: float | None = None) -> np.ndarray:
    """Sliding-constraint row C with ``C · ξ̇_R = 0`` (castor: ``= −d_c·β̇``)."""
    b = w.beta if beta is None else beta
    a = w.alpha + b
    return np.array([math.cos(a), math.sin(a), w.offset + w.l * math.sin(b)])


def rolling_gain(w: Wheel) -> float:
    """Right-hand side factor of the rolling constraint: r·cos γ, so ``J·ξ̇ = rolling_gain·ψ̇``."""
    return w.radius * math.cos(w.gamma)


def contact_velocity(w: Wheel, twist: np.ndarray) -> tuple[float, float]:
    """Velocity of the mount point A in the robot frame for body twist (ẋ, ẏ, θ̇) [m/s]."""
    vx, vy, wz = float(twist[0]), float(twist[1]), float(twist[2])
    px, py = w.position
    return vx - wz * py, vy + wz * px
