"""Hand work from foreign threads (Zenoh callbacks) to the event loop.

The drop policy, written down: for velocity commands the latest value wins. A Zenoh thread only stores
the newest raw sample in a one-item slot and, if no wake-up is pending, schedules one; the loop takes the
newest and decodes it there. A burst of 1000 commands costs at most a few loop wake-ups, and no queue of
stale commands can ever drive the motors.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any


class LatestSlot:
    """One-item mailbox from any thread to ``handler(item)`` on ``loop``; newer items replace older ones."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler: Callable[[Any], None]) -> None:
        self._loop = loop
        self._handler = handler
        self._lock = threading.Lock()
        self._item: Any = None
        self._has_item = False
        self._scheduled = False
        self.replaced = 0  # items overwritten before the loop saw them (stale, never acted on)

    def put(self, item: Any) -> None:
        with self._lock:
            if self._has_item:
                self.replaced += 1
            self._item, self._has_item = item, True
            if self._scheduled:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown: nothing left to do
            self._loop.call_soon_threadsafe(self._deliver)

    def _deliver(self) -> None:
        with self._lock:
            item, has = self._item, self._has_item
            self._item, self._has_item, self._scheduled = None, False, False
        if has:
            self._handler(item)


def to_loop(loop: asyncio.AbstractEventLoop, handler: Callable[..., None]) -> Callable[..., None]:
    """A callback for a foreign thread that runs ``handler(*args)`` on ``loop`` (every call delivered)."""

    def cb(*args: Any) -> None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(handler, *args)

    return cb
