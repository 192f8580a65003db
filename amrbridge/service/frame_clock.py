"""Is the clock behind the CAN frame timestamps still the one it was? (pure: times are arguments)

python-can stamps frames with the wall clock (SocketCAN's kernel stamps, the virtual bus' ``time.time()``);
the wall clock steps (NTP, an operator, a dead RTC battery). The odometry divides by stamp differences, so a
−30 s step would stall it and a +3600 s one would give one step with a wrong twist. The guard: the offset
``stamp − receive time`` (monotonic) of one bus is nearly constant — it moves with the receive latency only,
and follows slow drift. A frame whose offset differs from it by more than ``tolerance`` is a step: the caller
re-baselines the wheels (the next frames start afresh, no pose jump) and the new offset is adopted.

``tolerance`` is above a loop stall's receive lateness (frames handled late look like a backwards step):
the core uses max(0.5 s, 2 × feedback_timeout); a stall longer than that is a feedback fault anyway.
"""

from __future__ import annotations

import math

#: how fast the offset follows (slow drift, latency changes) per frame
FOLLOW = 0.01


class FrameClock:
    def __init__(self, tolerance: float) -> None:
        self.tolerance = tolerance
        self.offset: float | None = None  # stamp − receive time [s]
        self.last_step: float | None = None  # the last step [s] (positive: the stamps jumped ahead)

    def stepped(self, stamp: float, now: float) -> bool:
        """One frame's stamp and receive time; True if the stamps stepped (the new offset is adopted)."""
        off = stamp - now
        base = self.offset
        if base is None or not math.isfinite(base):
            self.offset = off
            return False
        d = off - base
        if -self.tolerance <= d <= self.tolerance:
            self.offset = base + FOLLOW * d
            return False
        if not math.isfinite(d):
            return False  # a nonsense stamp: the feedback pipeline refuses the frame itself
        self.offset, self.last_step = off, d
        return True
