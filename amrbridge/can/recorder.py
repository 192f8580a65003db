"""Record the raw CAN traffic of a bus channel to a log file (``amrbridge run --record-can FILE``).

A listen-only second handle on the bridge's own channel, read by python-can's :class:`can.Notifier` into
its :func:`can.Logger` (format by suffix: candump ``.log``, ``.asc``, ``.blf``, ``.csv``, ``.trc``; ``.gz``
compresses a text format). Like ``candump``, it sees both directions — the drives' feedback and the
bridge's own setpoints — without the bridge's kernel filters, and it works on the in-process ``virtual``
bus too (another handle on the same channel gets every frame the others send, with the sender's
timestamp). Writing happens in the notifier's thread, never on the event loop.

Interfaces that allow one handle per channel (PCAN, serial slcan, …) cannot be opened twice: there the
recorder fails at start with the interface's own error (record with the vendor's tool instead).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import can

from amrbridge.can.bus import open_bus_from_section
from amrbridge.errors import ConfigError

__all__ = ["RECORD_SUFFIXES", "CanRecorder", "check_log_path"]

#: Formats python-can both writes and reads back (so ``amrbridge replay`` can use the file).
RECORD_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc")


def check_log_path(path: str | Path, *, option: str = "--record-can") -> Path:
    """The log path if its suffix is one of :data:`RECORD_SUFFIXES` (text formats may add ``.gz``) and its
    directory exists; ConfigError naming ``option`` otherwise."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    base = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) >= 2 else (suffixes[-1] if suffixes else "")
    if base not in RECORD_SUFFIXES or (suffixes[-1:] == [".gz"] and base == ".blf"):
        raise ConfigError(f"{path}: unknown log format {''.join(p.suffixes) or '(no suffix)'!r} "
                          f"(use {', '.join(RECORD_SUFFIXES)}; text formats may end in .gz)", path=option)
    if not p.parent.is_dir():
        raise ConfigError(f"{path}: no such directory {str(p.parent)!r}", path=option)
    return p


class CanRecorder:
    """Every frame on ``can_section``'s channel into ``path``. :meth:`start` / :meth:`stop` (idempotent, safe
    after a failed start), or a context manager. ``frames`` counts what was written."""

    def __init__(self, path: str | Path, can_section: Any) -> None:
        self.path = check_log_path(path)
        self.can = can_section
        self._bus: can.BusABC | None = None
        self._writer: Any = None
        self._notifier: can.Notifier | None = None
        self._tee: _Tee | None = None

    @property
    def frames(self) -> int:
        return 0 if self._tee is None else self._tee.n

    def start(self) -> CanRecorder:
        """Open the listening handle and the writer.

        Raises:
            LinkError: the channel cannot be opened a second time; ConfigError: the file cannot be written.
        """
        if self._bus is not None:
            raise RuntimeError("CanRecorder already started")
        try:
            self._bus = open_bus_from_section(self.can)
            try:
                self._writer = can.Logger(self.path)
            except OSError as exc:
                raise ConfigError(f"{self.path}: {exc.strerror or exc}", path="--record-can") from None
            self._tee = _Tee(self._writer)
            self._notifier = can.Notifier(self._bus, [self._tee], timeout=0.1)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop reading, flush and close the file (a BLF file gets its header here), close the handle."""
        notifier, self._notifier = self._notifier, None
        if notifier is not None:
            notifier.stop()
        writer, self._writer = self._writer, None
        if writer is not None:
            if self._bus is not None and self._tee is not None:
                with contextlib.suppress(can.CanError, OSError, ValueError):  # what came after the last read
                    while (msg := self._bus.recv(0.0)) is not None:
                        self._tee(msg)
            writer.stop()
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def __enter__(self) -> CanRecorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    async def __aenter__(self) -> CanRecorder:
        return self.start()

    async def __aexit__(self, *exc: object) -> None:
        import asyncio

        await asyncio.to_thread(self.stop)  # joins the notifier's thread: not on the loop's time


class _Tee(can.Listener):
    """Counts and forwards to the writer; its ``stop`` (called by ``Notifier.stop``) leaves the writer open
    so that the frames still queued on the handle are written too."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self.n = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)
        self.n += 1

    def stop(self) -> None:
        pass
