"""Command admission (validation at the edge) and the one vocabulary for refusals.

A decoded velocity command is admitted when it is within the caps (``safety.commands``) and, with
``safety.infeasible: reject``, feasible by the one tolerance rule (:mod:`amrbridge.kinematics.tolerance`),
the same rule the command gate applies on every tick. A refusal is a :class:`Refused`: an enum reason for
counting and a sentence for people; nothing parses the sentence back.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from amrbridge.kinematics.model import Coupling, DriveModel
from amrbridge.kinematics.tolerance import Feasibility
from amrbridge.kinematics.wheels import WheelType, sliding_row
from amrbridge.safety.config import Infeasible, Safety


class Refusal(Enum):
    """Why a command (or what it became) was not put on the bus."""

    CAP = "cap"  # beyond safety.commands (max_linear, max_angular)
    INFEASIBLE = "infeasible"  # breaks a sliding constraint (slip check 1)
    STEERING = "steering"  # a steerable wheel would need a heading outside its limits
    RANGE = "range"  # a setpoint its DBC signal cannot carry


@dataclass(frozen=True)
class Refused:
    reason: Refusal
    detail: str  # for people: what was refused and why

    def __str__(self) -> str:
        return f"{self.reason.value}: {self.detail}"


def violated_constraint(model: DriveModel, twist: np.ndarray) -> str:
    """Which sliding constraint ``twist`` breaks most, in words (the rows of ``model.infeasibility``)."""
    worst, text = -1.0, "a sliding constraint"
    for w in model.wheels:
        if w.type is not WheelType.FIXED:
            continue
        row = sliding_row(w)
        if w.skid:  # skid wheels: only the lateral velocity at the kinematic centre is constrained
            row[2] = 0.0
        r = abs(float(row @ twist))
        if r > worst:
            worst = r
            text = (f"fixed wheel {w.name!r} would slide sideways at {r:.6g} m/s" if not w.skid else
                    f"skid wheels allow no lateral velocity at the centre (vy = {twist[1]:.6g} m/s)")
    for g in model.groups:
        if g.coupling is Coupling.PARALLEL and len(g.wheels) > 1 and abs(twist[2]) > worst:
            worst = abs(float(twist[2]))
            text = (f"parallel steering group ({', '.join(g.wheels)}) cannot rotate the body "
                    f"(wz = {twist[2]:.6g} rad/s)")
    return text


class Admission:
    """Caps and feasibility for arriving commands (pure)."""

    def __init__(self, model: DriveModel, safety: Safety) -> None:
        self.model = model
        self.caps = safety.commands
        self.policy = safety.infeasible
        self.feasibility = Feasibility(model)

    def check(self, twist: np.ndarray) -> Refused | None:
        """None if ``twist`` (vx, vy, wz) [m/s, m/s, rad/s] is admitted."""
        vx, vy, wz = (float(v) for v in twist)
        caps = self.caps
        if max(abs(vx), abs(vy)) > caps.max_linear or abs(wz) > caps.max_angular:
            return Refused(Refusal.CAP, f"({vx}, {vy}, {wz}) beyond the caps {caps.max_linear} m/s, "
                                        f"{caps.max_angular} rad/s")
        return self.infeasible(twist) if self.policy is Infeasible.REJECT else None

    def infeasible(self, twist: np.ndarray) -> Refused | None:
        """Slip check 1 alone: None if ``twist`` meets the sliding constraints by the one tolerance rule."""
        if self.feasibility.feasible(twist):
            return None
        return Refused(Refusal.INFEASIBLE, infeasible_detail(self.model, twist, self.model.infeasibility(twist)))


def infeasible_detail(model: DriveModel, twist: np.ndarray, infeasibility: float) -> str:
    return (f"infeasible twist for a {model.name} drive: {violated_constraint(model, np.asarray(twist, float))} "
            f"(infeasibility {infeasibility:.6g})")
