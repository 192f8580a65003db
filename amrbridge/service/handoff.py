"""Hand work from foreign threads (Zenoh callbacks) to the event loop.

The drop policy, written down: for velocity commands the latest *valid* command of each publisher wins.
A Zenoh thread judges every sample as it arrives (``BridgeCore.judge_cmd_vel``: decode, validate, admit,
age by its source stamp), counts the ones it drops by reason, and stores a valid one in its publisher's
slot (:class:`CommandSlot`), scheduling one loop wake-up if none is pending. Garbage never displaces a valid
command, a burst costs a few loop wake-ups, and no queue of stale commands can ever drive the motors.

E-stop samples go through :class:`EstopSlot`: a flag and the last action, O(1) per sample whatever the rate.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any


class CommandSlot:
    """Latest item per source (publisher) from any thread to ``handler(items)`` on ``loop`` (items in arrival
    order), plus counts by name of what the receiving thread dropped itself (taken with :meth:`take_counts`).
    :meth:`count` only counts: a dropped sample costs no loop wake-up."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler: Callable[[list[Any]], None]) -> None:
        self._loop = loop
        self._handler = handler
        self._lock = threading.Lock()
        self._items: dict[Any, Any] = {}
        self._counts: dict[str, int] = {}
        self._scheduled = False

    def put(self, source: Any, item: Any) -> None:
        with self._lock:
            if source in self._items:  # superseded before the loop saw it (latest wins)
                self._counts["stale"] = self._counts.get("stale", 0) + 1
                del self._items[source]  # re-insert: the dict keeps arrival order
            self._items[source] = item
            if self._scheduled:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._deliver)

    def count(self, name: str) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + 1

    def take_counts(self) -> dict[str, int]:
        with self._lock:
            counts, self._counts = self._counts, {}
        return counts

    def _deliver(self) -> None:
        with self._lock:
            items, self._items, self._scheduled = list(self._items.values()), {}, False
        if items:
            self._handler(items)


class EstopSlot:
    """E-stop actions from any thread to ``handler(engage, last)`` on ``loop``: whether any sample since the
    last delivery engaged, and the last action (engage then clear in one batch: engaged, then cleared)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler: Callable[[bool, Any], None]) -> None:
        self._loop = loop
        self._handler = handler
        self._lock = threading.Lock()
        self._engage = False
        self._last: Any = None
        self._scheduled = False
        self.samples = 0

    def put(self, action: Any, *, engage: bool) -> None:
        with self._lock:
            self.samples += 1
            self._engage = self._engage or engage
            self._last = action
            if self._scheduled:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._deliver)

    def _deliver(self) -> None:
        with self._lock:
            engage, last = self._engage, self._last
            self._engage, self._last, self._scheduled = False, None, False
        if last is not None:
            self._handler(engage, last)
