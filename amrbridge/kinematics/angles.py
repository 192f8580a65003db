"""Angles and headings: wrapping, the range a steered wheel may take, and the one flip rule.

A steerable wheel rolling along heading h with speed ψ̇ does on the ground what the same wheel at h + π
does with −ψ̇: every wanted rolling direction has two representations. Which one a wheel takes is decided
here, once, for the command gate, :meth:`DriveModel.inverse <amrbridge.kinematics.model.DriveModel.inverse>`
and ``amrbridge kinematics inverse``::

    flip rule: of {h, h + π}, take those inside the steering range, then the one nearest the current
               heading (along the path the range allows); with no current heading, the one in [−π/2, π/2].
               The wheel's speed sign follows the representation taken.

Headings live in (−π, π] (the protocols carry them so; 0 = rolling straight forward). A steering range
[lo, hi] ⊂ [−π, π] is an arc of that circle: the wheel moves between two headings along the straight
interval, never through ±π, unless the range is the whole circle (lo = −π, hi = π, the default: a
continuous joint), where it takes the short way and may turn through ±π::

          lo = −2.5            hi = 2.5                 whole circle (no limits)
       ──────[=========0=========]──── ±π gap           any heading, short way round
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

#: Headings closer than this [rad] count as equal (a limit is met within it).
ANGLE_EPS = 1e-9


def wrap_angle(a: float) -> float:
    """Wrap an angle to (−π, π]."""
    w = math.remainder(a, 2 * math.pi)
    return math.pi if w == -math.pi else w


@dataclass(frozen=True)
class HeadingRange:
    """The headings a steered wheel may take: [lo, hi] with −π ≤ lo ≤ hi ≤ π [rad].

    The default is the whole circle. Raises ValueError for bounds outside [−π, π] or lo > hi.
    """

    lo: float = -math.pi
    hi: float = math.pi

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            raise ValueError(f"steering range bounds must be finite, got [{self.lo}, {self.hi}]")
        for name, v in (("min", self.lo), ("max", self.hi)):
            if not -math.pi <= v <= math.pi:
                raise ValueError(f"steering range: {name} {v} rad is outside [−π, π] (headings are angles in "
                                 "(−π, π]; leave it out for no limit)")
        if self.lo > self.hi:
            raise ValueError(f"steering range: min {self.lo} > max {self.hi}")

    @classmethod
    def of(cls, lo: float | None, hi: float | None) -> HeadingRange:
        """From optional bounds (None: no bound on that side)."""
        return cls(-math.pi if lo is None else lo, math.pi if hi is None else hi)

    @property
    def full(self) -> bool:
        """The whole circle: the wheel may turn through ±π."""
        return self.hi - self.lo >= 2 * math.pi - ANGLE_EPS

    def place(self, h: float) -> float | None:
        """The value of heading ``h`` (any angle) inside the range, or None if it is outside."""
        w = wrap_angle(h)
        if self.full:
            return w
        if w >= math.pi - ANGLE_EPS and self.lo <= -math.pi + ANGLE_EPS:
            return -math.pi  # π and −π are one heading; the range names it −π
        if self.lo - ANGLE_EPS <= w <= self.hi + ANGLE_EPS:
            return min(max(w, self.lo), self.hi)
        return None

    def clamp(self, h: float) -> float:
        """``h`` inside the range, or the nearer bound (around the circle) when it is outside."""
        p = self.place(h)
        if p is not None:
            return p
        w = wrap_angle(h)
        return self.lo if abs(wrap_angle(w - self.lo)) <= abs(wrap_angle(w - self.hi)) else self.hi

    def path(self, start: float, end: float) -> float:
        """Signed turn [rad] from ``start`` to ``end`` (both inside) along the headings the range allows:
        the short way on the whole circle, otherwise along the interval (the long way round when the short
        one would leave the range)."""
        if self.full:
            return wrap_angle(end - start)
        return self.clamp(end) - self.clamp(start)


#: The whole circle: no steering limits.
FULL_CIRCLE = HeadingRange()


@dataclass(frozen=True)
class Flip:
    """The flip rule's choice for wheels steered together (one wheel, or a coupled group).

    Attributes:
        headings: one heading per wheel, each inside the range when ``inside`` [rad].
        sign: +1 for the wanted rolling directions themselves, −1 for the flipped ones (speeds reversed).
        inside: False when neither representation fits the range (then ``headings`` ignore the range).
    """

    headings: tuple[float, ...]
    sign: float
    inside: bool


def flip(wanted: Sequence[float], current: Sequence[float] | None, rng: HeadingRange = FULL_CIRCLE) -> Flip:
    """The flip rule (module docstring) for wheels that must flip together.

    ``wanted``: the rolling direction each wheel needs (the direction of its contact point's velocity)
    [rad]; ``current``: their current headings, or None. A coupled group (Ackermann linkage, synchro) flips
    as one: it takes the representation whose largest turn is smallest. Ties keep the wanted directions.
    """
    best: Flip | None = None
    best_turn = math.inf
    for sign, offset in ((1.0, 0.0), (-1.0, math.pi)):
        heads = []
        for h in wanted:
            p = rng.place(h + offset)
            if p is None:
                break
            heads.append(p)
        else:
            if current is None:  # the representation in [−π/2, π/2]: nearest rolling straight forward
                turn = max(abs(h) for h in heads)
            else:
                turn = max(abs(rng.path(c, h)) for c, h in zip(current, heads, strict=True))
            if turn < best_turn - ANGLE_EPS:
                best, best_turn = Flip(tuple(heads), sign, True), turn
    if best is not None:
        return best
    # neither fits the range: report the choice the whole circle would make, marked outside
    free = flip(wanted, current, FULL_CIRCLE)
    return Flip(free.headings, free.sign, False)
