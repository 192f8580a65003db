"""Rolling-counter continuity of received frames: the one piece of per-bus state the host side keeps."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from amrbridge.can.protocol.records import Feedback, FrameError

if TYPE_CHECKING:
    from amrbridge.can.protocol.host import HostCodec

__all__ = ["CounterChecker"]


class CounterChecker:
    """Rolling-counter continuity of the rx frames, owned by the bridge (one per bus reader).

    ``check(fb)`` returns ``fb`` or raises FrameError("counter") when the counter did not advance by 1
    (by 1..1+allowed_skips if frames may be dropped); a repeated counter (frozen firmware) is an error
    too. After an error it resynchronises on the frame it saw, so one glitch gives one error."""

    __slots__ = ("_allowed", "_followers", "_last", "_modulus", "_rx")

    def __init__(self, protocol: HostCodec, *, allowed_skips: int = 0) -> None:
        self._rx = protocol.rx_messages
        self._modulus = [m.counter_modulus for m in self._rx]
        self._last: list[int | None] = [None] * len(self._rx)
        self._allowed = allowed_skips
        self._followers = [None if m is None else self.follower(s) for s, m in enumerate(self._modulus)]

    def check(self, fb: Feedback) -> Feedback:
        """``fb`` if its rolling counter follows the last one of its message (or it has none)."""
        if fb.counter is not None:
            follow = self._followers[fb.source]
            assert follow is not None  # a frame decodes a counter only when its message has one
            follow(fb.counter)
        return fb

    def follower(self, source: int) -> Callable[[int], None]:
        """``follow(counter)``: the check of rx message ``source`` alone (what :meth:`check` runs), for a
        compiled frame handler that has the counter value at hand. Raises FrameError("counter")."""
        last, mod, span, error = self._last, self._modulus[source], 1 + self._allowed, self.error
        if mod is None:
            raise ValueError(f"rx message {source} ({self._rx[source].name}) has no rolling counter")

        def follow(c: int) -> None:
            previous = last[source]
            last[source] = c
            if previous is not None and not 1 <= (c - previous) % mod <= span:
                raise error(source, previous, c)

        return follow

    def error(self, source: int, last: int, counter: int) -> FrameError:
        """The FrameError("counter") of rx message ``source`` seeing ``counter`` after ``last``."""
        rx, mod = self._rx[source], self._modulus[source]
        assert mod is not None  # only a message with a rolling counter has one to report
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
