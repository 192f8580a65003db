"""The command path from a validated twist to wheel setpoints, in one documented order.

Per control period (dt):

1. no command (none yet, timed out, e-stop, fault)  → zero at once; the limiter state resets
2. feasibility (slip check 1, the one tolerance of kinematics/tolerance.py that admission uses too): a
   twist breaking a sliding constraint was refused on arrival, or is projected here
   (``safety.infeasible: project``)
3. per-axis limits: jerk → acceleration → velocity (limits.py, ros2_controllers' semantics)
4. traction (slip check 2): body acceleration ≤ μ·g and centripetal v·ω ≤ μ·g (scales v and ω together,
   so the path keeps its curvature); every wheel's rim acceleration ≤ μ·g
5. a check flagged with action ``limit`` scales the twist by ``limit_scale``; ``stop`` zeroes it
6. inverse kinematics: the flip rule (kinematics/angles.py) from the current commanded headings, inside
   the steering limits
7. wheel saturation: if a wheel would exceed ``max_wheel_speed`` the whole twist is scaled down
   (curvature kept)
8. steering: refuse if a moving wheel has neither its heading nor the flip inside the limits; rate limit
   along the path the limits allow (through ±π only on the whole circle); each wheel's speed scaled by
   cos(error to the heading it is turning to) until it gets there, 0 while more than 90° away; every
   heading sent in (−π, π]

Pure: state is the previous outputs; time is the dt passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from amrbridge.kinematics.angles import HeadingRange, wrap_angle
from amrbridge.kinematics.model import DriveModel, InverseResult
from amrbridge.kinematics.tolerance import Feasibility
from amrbridge.safety.admission import Refusal, Refused, infeasible_detail
from amrbridge.safety.config import Action, Infeasible, Limits, Safety
from amrbridge.safety.limits import limit

G = 9.80665  # m/s², standard gravity


@dataclass(frozen=True)
class GateOutput:
    """What to send this period. ``twist`` is what the setpoints realise; ``notes`` which stages acted."""

    wheel_speeds: np.ndarray
    steering: np.ndarray
    twist: np.ndarray
    notes: tuple[str, ...] = ()
    refused: Refused | None = None  # the command could not be realised safely: zero was sent instead


@dataclass
class CommandGate:
    model: DriveModel
    limits: Limits
    safety: Safety
    headings: np.ndarray = field(default=None)  # type: ignore[arg-type]  # None: __post_init__ sets the default
    _v0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _v1: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if self.headings is None:
            self.headings = self.model.default_steering()
        lim = self.limits
        self._axes = (lim.linear.x, lim.linear.y, lim.angular.z)
        self.feasibility = Feasibility(self.model)  # the same rule as admission (kinematics/tolerance.py)
        self._range = HeadingRange.of(lim.steering.min_angle, lim.steering.max_angle)

    def reset(self) -> None:
        """Forget the limiter history (after a stop: the robot is at rest)."""
        self._v0 = np.zeros(3)
        self._v1 = np.zeros(3)

    def zero(self) -> GateOutput:
        self.reset()
        return GateOutput(np.zeros(self.model.n_wheels), self._held_headings(), np.zeros(3))

    def _held_headings(self) -> np.ndarray:
        """The current headings as a zero setpoint holds them: inside the limits, in (−π, π]."""
        return np.array([wrap_angle(self._range.clamp(float(h))) for h in self.headings])

    def step(self, twist: np.ndarray | None, dt: float, *, flagged: tuple[Action, ...] = ()) -> GateOutput:
        """One control period. ``flagged`` lists the actions of the slip checks flagged right now."""
        if twist is None or Action.STOP in flagged:
            return self.zero()
        notes: list[str] = []
        xi = np.asarray(twist, dtype=float)
        if not self.feasibility.feasible(xi):
            if self.safety.infeasible is Infeasible.PROJECT:
                xi = self.model.project_feasible(xi)
                notes.append("projected")
            else:  # normally refused on arrival; a late one must not move the wheels either
                out = self.zero()
                why = Refused(Refusal.INFEASIBLE, infeasible_detail(self.model, xi, self.model.infeasibility(xi)))
                return GateOutput(out.wheel_speeds, out.steering, out.twist, ("infeasible",), why)
        # 3. per-axis limits
        limited = np.array([limit(float(xi[k]), float(self._v0[k]), float(self._v1[k]), dt, self._axes[k])
                            for k in range(3)])
        if not np.allclose(limited, xi, rtol=0, atol=1e-12):
            notes.append("limits")
        xi = limited
        # 4. traction
        mu = self.safety.traction.mu
        if mu is not None and self.safety.traction.action is not Action.WARN:
            xi, acted = self._traction(xi, dt, mu * G)
            if acted:
                notes.append("traction")
        # 5. a flagged check with action 'limit'
        if Action.LIMIT in flagged:
            xi = xi * self.safety.limit_scale
            notes.append("slip-limit")
        # 6. inverse kinematics
        inv = self.model.inverse(xi, steering=self.headings, limits=self._range)
        speeds, target = inv.wheel_speeds.copy(), inv.steering.copy()
        # 7. wheel saturation
        vmax = self.limits.max_wheel_speed
        if vmax is not None and speeds.size:
            peak = float(np.max(np.abs(speeds)))
            if peak > vmax:
                k = vmax / peak
                speeds *= k
                xi = xi * k
                notes.append("saturation")
        # 8. steering
        steer = target
        if target.size:
            steer, speeds, refused = self._steering(inv, speeds, dt)
            if refused:
                out = self.zero()
                return GateOutput(out.wheel_speeds, out.steering, out.twist, (*notes, "steering"),
                                  Refused(Refusal.STEERING, refused))
            self.headings = steer
        self._v1, self._v0 = self._v0, xi
        return GateOutput(speeds, steer, xi, tuple(notes))

    def _traction(self, xi: np.ndarray, dt: float, a_max: float) -> tuple[np.ndarray, bool]:
        acted = False
        v = math.hypot(xi[0], xi[1])
        if v * abs(xi[2]) > a_max:  # centripetal: scale v and ω together (keeps curvature)
            xi = xi * math.sqrt(a_max / (v * abs(xi[2])))
            acted = True
        dv = xi - self._v0
        lin = math.hypot(dv[0], dv[1]) / dt
        if lin > a_max:  # body acceleration
            xi = self._v0 + dv * (a_max / lin)
            acted = True
        # every wheel's rim acceleration (linear in the twist for fixed geometry; close enough when steering)
        prev = self.model.inverse(self._v0, steering=self.headings).wheel_speeds
        new = self.model.inverse(xi, steering=self.headings).wheel_speeds
        radii = np.array([w.radius for w in self.model.wheels])
        rim = np.abs(new - prev) * radii / dt
        if rim.size and float(rim.max()) > a_max:
            xi = self._v0 + (xi - self._v0) * (a_max / float(rim.max()))
            acted = True
        return xi, acted

    def _steering(self, inv: InverseResult, speeds: np.ndarray, dt: float):
        """Stage 8: headings to send and the speeds scaled to them, or the reason to refuse."""
        lim, rng = self.limits.steering, self._range
        target = inv.steering
        steer_idx = self.model.steer_indices
        for k in inv.unreachable:
            i = steer_idx[k]
            if abs(speeds[i]) > 1e-9:
                return target, speeds, (f"steering: wheel '{self.model.wheels[i].name}' would need heading "
                                        f"{target[k]:.3f} rad (or its flip) outside [{rng.lo}, {rng.hi}]")
        out = np.empty_like(target)
        step = math.inf if lim.max_rate is None else lim.max_rate * dt
        for k, i in enumerate(steer_idx):
            start = rng.clamp(float(self.headings[k]))  # a wheel measured outside the limits: enter them first
            turn = rng.path(start, float(target[k]))
            moved = start + max(-step, min(step, turn))
            err = abs(turn) - abs(moved - start)  # still to go along the same path
            if err > lim.align_tolerance:  # slow down a wheel that has not reached its angle yet
                speeds[i] *= max(0.0, math.cos(err))
            out[k] = wrap_angle(moved)
        return out, speeds, None
