"""The simulator's ground truth: the body twist from what each wheel's contact point really does.

Derived apart from the bridge's kinematics (``amrbridge/kinematics/model.py`` and its constraint rows), so
that a test comparing the bridge's odometry with this truth can see a kinematics bug. Only the geometry
(where a wheel is mounted, which way it rolls) is shared. A point p of the rigid robot moves with

    v(p) = (ẋ − θ̇·p_y,  ẏ + θ̇·p_x)                       (robot frame, twist ξ̇ = (ẋ, ẏ, θ̇))

and each wheel, of radius r turning at ground speed g [rad/s], says this about its contact point:

- standard wheel (fixed or steerable) rolling along heading φ without slipping:
  v(p) = r·g·(cos φ, sin φ) — two equations (rolling, and no sideways slip);
- skid wheel: only the rolling part, (cos φ, sin φ)·v(p) = r·g, since it slides sideways when the robot turns;
  with symmetric friction the turning centre lies on the lateral line through the skid wheels' centroid c:
  (−sin φ̄, cos φ̄)·v(c) = 0, one equation for all of them (φ̄ their mean heading);
- Swedish wheel (rollers at γ to the wheel plane): the contact slides freely across the roller axes, so only
  its velocity along a roller axis a = (cos(φ+γ), sin(φ+γ)) is driven: a·v(p) = r·g·(a·e_roll) = r·g·cos γ;
- castor and spherical wheels are passive: nothing.

A locked wheel is a wheel with g = 0: its contact holds unless the others drag it. The twist is the
least-squares fit over all these equations (every one in m/s), solved in (ẋ, ẏ, L·θ̇) with L the robot's size
so that the answer is the same in any unit of length; when the wheels disagree (slip) it is the compromise
motion. The tests check it against the seed's closed form of every drive (tests/test_sim_plant.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType

__all__ = ["GroundTruth"]


class GroundTruth:
    """The contact-point equations of one robot; :meth:`twist` fits the body twist to the wheels' motion."""

    __slots__ = ("_kind", "_pos", "_radius", "_gamma", "_heading", "_steer_slot", "_skid", "_scale", "_n_rows")

    _ROLL, _SWEDISH, _SKID = 0, 1, 2

    def __init__(self, model: DriveModel) -> None:
        kinds: list[int | None] = []
        slot: dict[int, int] = {}
        for i, w in enumerate(model.wheels):
            if w.type is WheelType.STEERABLE:
                slot[i] = len(slot)
            if w.type in (WheelType.CASTOR, WheelType.SPHERICAL):
                kinds.append(None)
            elif w.type is WheelType.SWEDISH:
                kinds.append(self._SWEDISH)
            else:
                kinds.append(self._SKID if w.skid else self._ROLL)
        self._kind = tuple(kinds)
        self._steer_slot = slot
        self._pos = tuple((w.l * math.cos(w.alpha), w.l * math.sin(w.alpha)) for w in model.wheels)
        self._radius = tuple(w.radius for w in model.wheels)
        self._gamma = tuple(w.gamma for w in model.wheels)
        self._heading = tuple(w.alpha + w.beta - math.pi / 2 for w in model.wheels)  # rolling direction
        self._skid = tuple(i for i, k in enumerate(kinds) if k == self._SKID)
        size = math.sqrt(sum(x * x + y * y for x, y in self._pos) / len(self._pos))
        self._scale = size if size > 1e-9 else 1.0
        self._n_rows = sum({self._ROLL: 2, self._SWEDISH: 1, self._SKID: 1, None: 0}[k] for k in kinds)
        self._n_rows += 1 if self._skid else 0

    def twist(self, ground_speeds: Sequence[float], steering: Sequence[float] | None = None
              ) -> tuple[float, float, float]:
        """(ẋ, ẏ, θ̇) [m/s, m/s, rad/s] from each wheel's ground speed [rad/s] and the headings of the
        steerable wheels [rad] (in their order)."""
        a = np.zeros((self._n_rows, 3))
        b = np.zeros(self._n_rows)
        k = 0
        headings = list(self._heading)
        for i, j in self._steer_slot.items():
            headings[i] = float(steering[j])  # type: ignore[index]  # given whenever the drive steers
        for i, kind in enumerate(self._kind):
            if kind is None:
                continue
            (px, py), r, phi = self._pos[i], self._radius[i], headings[i]
            u = r * float(ground_speeds[i])
            if kind == self._SWEDISH:
                phi += self._gamma[i]
                u *= math.cos(self._gamma[i])
            c, s = math.cos(phi), math.sin(phi)
            # along d = (c, s):  d·v(p) = c·ẋ + s·ẏ + θ̇·(s·p_x − c·p_y)
            a[k] = (c, s, s * px - c * py)
            b[k] = u
            k += 1
            if kind == self._ROLL:  # across: n = (−s, c), no sideways slip
                a[k] = (-s, c, c * px + s * py)
                k += 1
        if self._skid:
            cx = sum(self._pos[i][0] for i in self._skid) / len(self._skid)
            cy = sum(self._pos[i][1] for i in self._skid) / len(self._skid)
            phi = math.atan2(sum(math.sin(headings[i]) for i in self._skid),
                             sum(math.cos(headings[i]) for i in self._skid))
            c, s = math.cos(phi), math.sin(phi)
            a[k] = (-s, c, c * cx + s * cy)
        a[:, 2] /= self._scale
        sol = np.linalg.lstsq(a, b, rcond=None)[0]
        return float(sol[0]), float(sol[1]), float(sol[2] / self._scale)
