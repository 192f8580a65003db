"""The one feasibility tolerance: when a twist counts as meeting a drive's sliding constraints.

``DriveModel.infeasibility(ξ̇)`` is ‖C·ξ̇‖ [m/s], C the sliding rows no steering can meet. It is linear in
the twist, and geometry written by hand makes it non-zero for twists that are feasible in intent (a fixed
wheel at ``alpha: 1.5708`` instead of π/2 slides at 3.7e-6 of its speed whenever the robot turns). An
absolute threshold is therefore wrong at every scale; the tolerance is relative to the command's own scale,
its translation plus its rotation carried out to the robot's size::

    tol(ξ̇) = REL · (‖(vx, vy)‖ + |wz| · L) + ABS

    L    the robot's characteristic length: the farthest wheel mount (or castor contact) from the
         kinematic centre [m]
    REL  1e-3: a sideways slide of a thousandth of the speed scale (a slip angle of 0.06°, far below
         what any tyre does anyway), and geometry rounded to three decimals (1.571 for π/2) still passes
    ABS  1e-9 m/s: rounding noise of a twist that is itself ~0

Admission (on arrival of a command) and the command gate (on every tick) both ask :class:`Feasibility`,
so a command is never "valid, then refused on every tick".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from amrbridge.kinematics.model import DriveModel

REL = 1e-3
ABS = 1e-9


def characteristic_length(model: DriveModel) -> float:
    """The farthest wheel mount (or castor contact) from the kinematic centre [m]; the largest wheel
    radius for a robot whose wheels all sit at the centre."""
    reach = max(w.l + w.offset for w in model.wheels)
    return reach if reach > 0.0 else max(w.radius for w in model.wheels)


class Feasibility:
    """The feasibility rule of one drive (the characteristic length computed once)."""

    def __init__(self, model: DriveModel) -> None:
        self.model = model
        self.length = characteristic_length(model)

    def tolerance(self, twist: Sequence[float] | np.ndarray) -> float:
        """tol(ξ̇) [m/s] (module docstring)."""
        vx, vy, wz = (float(v) for v in twist)
        return REL * (math.hypot(vx, vy) + abs(wz) * self.length) + ABS

    def excess(self, twist: Sequence[float] | np.ndarray) -> float:
        """infeasibility − tolerance [m/s]: > 0 means the twist breaks a sliding constraint."""
        return self.model.infeasibility(twist) - self.tolerance(twist)

    def feasible(self, twist: Sequence[float] | np.ndarray) -> bool:
        return self.excess(twist) <= 0.0
