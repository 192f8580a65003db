"""Rolling-counter continuity of received frames: the one piece of per-bus state the host side keeps."""

from __future__ import annotations

from typing import TYPE_CHECKING

from amrbridge.can.protocol.records import Feedback, FrameError

if TYPE_CHECKING:
    from amrbridge.can.protocol.compiled import Protocol

__all__ = ["CounterChecker"]


class CounterChecker:
    """Rolling-counter continuity of the rx frames, owned by the bridge (one per bus reader).

    ``check(fb)`` returns ``fb`` or raises FrameError("counter") when the counter did not advance by 1
    (by 1..1+allowed_skips if frames may be dropped); a repeated counter (frozen firmware) is an error
    too. After an error it resynchronises on the frame it saw, so one glitch gives one error."""

    __slots__ = ("_allowed", "_last", "_modulus", "_rx")

    def __init__(self, protocol: Protocol, *, allowed_skips: int = 0) -> None:
        self._rx = protocol.rx_messages
        self._modulus = [m.counter_modulus for m in self._rx]
        self._last: list[int | None] = [None] * len(self._rx)
        self._allowed = allowed_skips

    def check(self, fb: Feedback) -> Feedback:
        c = fb.counter
        if c is None:
            return fb
        s = fb.source
        last = self._last[s]
        self._last[s] = c
        if last is None:
            return fb
        mod = self._modulus[s]
        if 1 <= (c - last) % mod <= 1 + self._allowed:
            return fb
        raise self.error(s, last, c)

    def error(self, source: int, last: int, counter: int) -> FrameError:
        """The FrameError("counter") of rx message ``source`` seeing ``counter`` after ``last``."""
        rx, mod = self._rx[source], self._modulus[source]
        return FrameError(FrameError.COUNTER,
                          f"{rx.can_id} {rx.name}: rolling counter {last} -> {counter}, expected {(last + 1) % mod}",
                          arbitration_id=rx.can_id.arbitration_id, is_extended_id=rx.can_id.is_extended_id,
                          frame=rx.name)

    @property
    def allowed_skips(self) -> int:
        return self._allowed

    @property
    def last_counters(self) -> list[int | None]:
        """The last counter seen per rx message (None: none yet), the very list :meth:`check` updates; it
        stays the same object across :meth:`reset`, so a compiled frame handler can hold it."""
        return self._last

    def reset(self, source: int | None = None) -> None:
        """Forget the last counter of one rx message (``source``) or of all (e.g. after a bus restart)."""
        if source is None:
            self._last[:] = [None] * len(self._rx)  # in place: see last_counters
        else:
            self._last[source] = None
