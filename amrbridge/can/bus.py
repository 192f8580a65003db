"""Open any python-can bus from the config and read it asyncio-natively, every ready frame per wake-up.

Two read paths, one contract (``on_frames(batch)`` runs on the event loop with a list of can.Message):

- a bus with a file descriptor (SocketCAN): ``loop.add_reader`` on it; each wake-up drains the socket with
  ``recv(timeout=0)`` until it is empty. No thread, no queue: the kernel's socket buffer is the only one.
- any other bus (python-can's ``virtual``, vendor drivers): one reader thread blocks in ``recv``, drains
  what is ready and hands it over with ``call_soon_threadsafe``; batches that arrive while one is still
  waiting for the loop are merged into it, so a busy loop is woken once, not once per batch.

python-can's Notifier would give one callback per frame and AsyncBufferedReader an unbounded queue;
this reader batches instead (see benchmarks/ for the comparison).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
from collections.abc import Callable, Sequence
from typing import Any

import can

from amrbridge.errors import LinkError

log = logging.getLogger(__name__)

#: Upper bound on frames handed over in one batch, so one wake-up cannot starve the loop.
MAX_BATCH = 1024
#: SocketCAN receive buffer [bytes] (the kernel doubles it, capped by net.core.rmem_max).
RCVBUF = 1 << 20


def open_bus(interface: str, channel: str, *, fd: bool = False, bitrate: int | None = None,
             receive_own_messages: bool = False, can_filters: Sequence[dict[str, Any]] | None = None,
             **options: Any) -> can.BusABC:
    """Open a python-can bus. Kernel receive filters are installed where the interface supports them.

    Raises:
        LinkError: the interface is unknown or the channel cannot be opened (names both).
    """
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel,
                              "receive_own_messages": receive_own_messages, **options}
    if fd:
        kwargs["fd"] = True
    if bitrate is not None and interface not in ("virtual", "socketcan"):
        kwargs["bitrate"] = bitrate  # SocketCAN's bitrate is the interface's (ip link), not the socket's
    if can_filters is not None:
        kwargs["can_filters"] = list(can_filters)
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise LinkError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc
    sock = getattr(bus, "socket", None)
    if interface == "socketcan" and sock is not None:
        # room for ~RCVBUF/skb frames while the loop is busy: a full 1 Mbit/s bus is ~8 k frames/s
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    return bus


def open_bus_from_section(section: Any, can_filters: Sequence[dict[str, Any]] | None = None) -> can.BusABC:
    """``open_bus`` from a :class:`amrbridge.config.CanSection`."""
    return open_bus(section.interface, section.channel, fd=section.fd, bitrate=section.bitrate,
                    receive_own_messages=section.receive_own_messages, can_filters=can_filters,
                    **section.options)


def send(bus: can.BusABC, msg: can.Message, timeout: float = 0.005) -> None:
    """Send one frame; a full transmit queue (ENOBUFS) or bus-off raises LinkError instead of crashing."""
    try:
        bus.send(msg, timeout=timeout)
    except (can.CanError, OSError) as exc:
        raise LinkError(f"send 0x{msg.arbitration_id:X} failed: {exc}") from exc


def _fileno(bus: can.BusABC) -> int | None:
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


class FrameReader:
    """Deliver received frames to ``on_frames(list[can.Message])`` on the running loop.

    ``on_error(exc)`` (also on the loop) is told when the bus fails; reading then stops. ``start`` must be
    called from the loop's thread; ``stop`` is idempotent and safe from anywhere on the loop.
    """

    def __init__(self, bus: can.BusABC, on_frames: Callable[[list[can.Message]], None],
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self._bus = bus
        self._on_frames = on_frames
        self._on_error = on_error or (lambda exc: log.error("CAN read failed: %s", exc))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._pending: list[can.Message] = []
        self._scheduled = False
        self.mode = "none"

    def start(self) -> None:
        if self._loop is not None:
            raise RuntimeError("FrameReader already started")
        self._loop = asyncio.get_running_loop()
        self._fd = _fileno(self._bus)
        if self._fd is not None:
            self.mode = "fd"
            self._loop.add_reader(self._fd, self._drain_fd)
        else:
            self.mode = "thread"
            self._thread = threading.Thread(target=self._run_thread, name="can-reader", daemon=True)
            self._thread.start()

    def _drain_fd(self) -> None:
        batch: list[can.Message] = []
        recv = self._bus.recv
        try:
            while len(batch) < MAX_BATCH:
                msg = recv(0.0)
                if msg is None:
                    break
                batch.append(msg)
        except (can.CanError, OSError) as exc:
            self._remove_fd()
            if batch:
                self._on_frames(batch)
            self._on_error(exc)
            return
        if batch:
            self._on_frames(batch)

    def _run_thread(self) -> None:
        loop = self._loop
        assert loop is not None
        recv = self._bus.recv
        call = loop.call_soon_threadsafe
        try:
            while not self._stop.is_set():
                msg = recv(0.05)
                if msg is None:
                    continue
                batch = [msg]
                while len(batch) < MAX_BATCH:
                    msg = recv(0.0)
                    if msg is None:
                        break
                    batch.append(msg)
                with self._lock:  # merge into the batch already on its way: one loop wake-up, not one each
                    self._pending.extend(batch)
                    if self._scheduled:
                        continue
                    self._scheduled = True
                call(self._deliver)
        except (can.CanError, OSError, ValueError) as exc:
            if not self._stop.is_set():
                with contextlib.suppress(RuntimeError):  # loop already closed
                    call(self._on_error, exc)
        except RuntimeError:  # loop closed under us during shutdown
            pass

    def _deliver(self) -> None:
        with self._lock:
            batch, self._pending, self._scheduled = self._pending, [], False
        if batch:
            self._on_frames(batch)

    def _remove_fd(self) -> None:
        if self._fd is not None and self._loop is not None:
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_reader(self._fd)
            self._fd = None

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self._remove_fd()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            self._thread = None
