"""Slip checks on the feedback: 3. forward-kinematics residual, 4. commanded vs measured wheel speed.

Check 3 needs more wheel measurements than degrees of freedom (skid-steer, mecanum, omni with > 3 wheels,
steered, Ackermann with four encoders): then slip-free feedback has a zero residual. The culprit is found
by leaving each wheel out in turn: the wheel whose removal explains the residual is named; when every
removal explains it equally (one redundant measurement, e.g. a 4-wheel mecanum) no wheel can be singled
out and the check says so.

Check 4 works on every drive: a wheel whose measured speed stays further than ``tolerance`` from its
setpoint for longer than ``window`` is slipping (spinning above) or stalled/locked (below).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from amrbridge.kinematics.model import DriveModel


@dataclass(frozen=True)
class SlipFlag:
    check: str  # "residual" | "tracking"
    wheel: str | None  # None: slip seen but not attributable to one wheel
    value: float  # residual [m/s] or speed error [rad/s]
    detail: str


def redundancy(model: DriveModel, steering: np.ndarray | None = None) -> int:
    """Wheel measurements beyond what the twist needs: 0 means the residual can never show slip.

    = rolling rows − (rank of all rows − rank of the sliding rows): the sliding constraints fix part of the
    twist by themselves; the measurements must only determine the rest (differential: 2 − (3 − 1) = 0).
    """
    a, owners = model._stack(steering)  # noqa: SLF001 — the model's own row stack, read-only
    rolling = sum(1 for _, kind in owners if kind == 0)
    sliding = a[[k for k, (_, kind) in enumerate(owners) if kind == 1]]
    rank_s = int(np.linalg.matrix_rank(sliding)) if sliding.size else 0
    return int(rolling - (np.linalg.matrix_rank(a) - rank_s))


def residual_check(model: DriveModel, speeds: Sequence[float] | np.ndarray, steering: np.ndarray | None,
                   residual: float, threshold: float) -> SlipFlag | None:
    """Check 3 for one odometry step (``residual`` from the same forward solve)."""
    if residual <= threshold:
        return None
    n = model.n_wheels
    left_out = np.empty(n)
    for i in range(n):
        w = np.ones(n)
        w[i] = 0.0
        left_out[i] = model.forward(speeds, steering, weights=w).residual
    best = int(np.argmin(left_out))
    others = np.delete(left_out, best)
    # named only when leaving this one wheel out explains the residual clearly better than any other; two
    # removals that both leave rounding noise (3e-17 vs 1e-16 m/s) are a tie, not a culprit
    second = float(others.min()) if others.size else math.inf
    if left_out[best] <= threshold and second > 1e-6 * residual and left_out[best] < 0.25 * second:
        name = model.wheels[best].name
        return SlipFlag("residual", name, residual,
                        f"wheel '{name}' disagrees with the others: residual {residual:.3f} m/s")
    return SlipFlag("residual", None, residual,
                    f"wheel speeds inconsistent (residual {residual:.3f} m/s); no single wheel explains it")


class TrackingCheck:
    """Check 4: per wheel, how long |measured − expected| > tolerance has lasted.

    ``expected`` follows the commanded speed at most at ``acceleration`` [rad/s²] (what a healthy drive
    does), so a step in the command is not mistaken for slip while the wheel spins up.
    """

    def __init__(self, names: tuple[str, ...], tolerance: float, window: float,
                 acceleration: float = math.inf) -> None:
        self.names = names
        self.tolerance = tolerance
        self.window = window
        self.acceleration = acceleration
        self._since: list[float | None] = [None] * len(names)
        self._expected = [0.0] * len(names)
        self._flagged: list[SlipFlag | None] = [None] * len(names)
        self._last: float | None = None

    def update(self, now: float, commanded, measured) -> list[SlipFlag]:
        """One odometry step: ``commanded`` / ``measured`` wheel speeds [rad/s], in wheel order."""
        exp = self._expected
        if self._last is None:  # start from where the wheels are
            exp[:] = [float(m) for m in measured]
            dt = 0.0
        else:
            dt = max(0.0, now - self._last)
        self._last = now
        step = self.acceleration * dt if math.isfinite(self.acceleration) else math.inf
        flags = []
        tol = self.tolerance
        for i, c in enumerate(commanded):
            d = c - exp[i]
            exp[i] += step if d > step else (-step if d < -step else d)
            err = measured[i] - exp[i]
            if -tol <= err <= tol:
                self._since[i] = self._flagged[i] = None
                continue
            since = self._since[i]
            if since is None:
                self._since[i] = since = now
            if now - since >= self.window:
                prev = self._flagged[i]
                if prev is not None:  # still flagged: keep the flag (formatting it anew costs µs every step)
                    flags.append(prev)
                    continue
                name = self.names[i]
                kind = "spinning faster than commanded (slip)" if abs(measured[i]) > abs(exp[i]) \
                    else "slower than commanded (stall or locked)"
                flag = SlipFlag("tracking", name, float(err),
                                f"wheel '{name}' {kind}: {measured[i]:.2f} vs {exp[i]:.2f} rad/s "
                                f"for {now - since:.2f} s")
                self._flagged[i] = flag
                flags.append(flag)
        return flags

    def reset(self) -> None:
        self._since = [None] * len(self.names)
        self._expected = [0.0] * len(self.names)
        self._flagged = [None] * len(self.names)
        self._last = None


class StopLatch:
    """A slip check with action ``stop`` latches: once it has flagged, the flag (and the stop) holds

    - until :meth:`clear` (the operator's ``{"clear": true}``), always; and
    - with ``hold`` set, also until the check has passed for ``hold`` seconds without interruption: every
      evaluation passing, none more than ``max_gap`` apart (time without feedback is not evidence that the
      fault went away; a longer gap starts the count again).

    Why a latch: stopping makes the evidence go away (a locked wheel commanded to 0 reads 0, a slipping one
    stops spinning), so an unlatched stop let the robot go again at once, trip again after the check's
    window, and pivot about the locked wheel in bursts.
    """

    def __init__(self, hold: float | None, max_gap: float = math.inf) -> None:
        self.hold = hold
        self.max_gap = max_gap
        self.flag: SlipFlag | None = None  # what tripped the latch (names the wheel), None when released
        self._last: float | None = None  # the previous evaluation while latched
        self._passed = 0.0  # passing time since the last failing evaluation (or the last gap) [s]

    def update(self, now: float, flag: SlipFlag | None) -> SlipFlag | None:
        """One evaluation of the check at ``now`` [s]; returns the latched flag (None: released)."""
        if flag is not None:
            self.flag, self._passed = flag, 0.0
        elif self.flag is not None and self.hold is not None:
            gap = math.inf if self._last is None else now - self._last
            self._passed = self._passed + gap if 0.0 <= gap <= self.max_gap else 0.0
            if self._passed >= self.hold:
                self.clear()
                return None
        self._last = now
        return self.flag

    def clear(self) -> None:
        self.flag, self._last, self._passed = None, None, 0.0
