"""sd_notify(3) without libsystemd: readiness, status text, watchdog pings, stopping.

::

    notifier = Notifier()                 # reads NOTIFY_SOCKET; a no-op when it is unset
    interval = notifier.watchdog_interval()   # seconds between pings, or None
    notifier.ready()                      # after CAN and Zenoh are up
    notifier.status("odometry 100 Hz, 4 wheels")
    notifier.watchdog()                   # every `interval` s from the control loop, only while healthy
    notifier.stopping()
    notifier.close()

Sending never raises: a notify socket that went away must not take the daemon down with it. The
first failure is logged as a warning, later ones at debug level. The socket is non-blocking, so a
full receive queue drops a message instead of stalling the event loop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

__all__ = ["Notifier", "notify_address", "watchdog_interval"]

log = logging.getLogger(__name__)


def notify_address(value: str | None) -> str | bytes | None:
    """The ``sendto`` address for a ``NOTIFY_SOCKET`` value: a path, ``@abstract`` → ``\\0abstract``.

    ``None`` for unset, empty or unsupported values (e.g. systemd's ``vsock:`` form).
    """
    if not value:
        return None
    if value.startswith("@"):
        if len(value) < 2:
            return None
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_interval(env: Mapping[str, str] | None = None, *, pid: int | None = None) -> float | None:
    """Seconds between watchdog pings (half of ``WATCHDOG_USEC``), or ``None`` when not asked for.

    Follows sd_watchdog_enabled(3): ``WATCHDOG_USEC`` must be a positive integer, and if
    ``WATCHDOG_PID`` is set it must be our pid (else the watchdog is meant for another process).
    """
    env = os.environ if env is None else env
    raw = env.get("WATCHDOG_USEC")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer", raw)
        return None
    if usec <= 0:
        return None
    raw_pid = env.get("WATCHDOG_PID")
    if raw_pid:
        try:
            watchdog_pid = int(raw_pid)
        except ValueError:
            log.warning("ignoring the watchdog: WATCHDOG_PID=%r is not a pid", raw_pid)
            return None
        if watchdog_pid != (os.getpid() if pid is None else pid):
            return None
    return usec / 2_000_000


def _clean_value(value: object) -> str:
    # One notify message is newline-separated KEY=VALUE lines: a newline in a value would forge a key.
    return str(value).replace("\r", " ").replace("\n", " ")


class Notifier:
    """One AF_UNIX datagram socket to the service manager; every method is safe to call at any time."""

    def __init__(self, address: str | None = None, *, env: Mapping[str, str] | None = None,
                 unset_environment: bool = False) -> None:
        """*address* overrides ``NOTIFY_SOCKET``; *unset_environment* removes the NOTIFY_SOCKET,
        WATCHDOG_USEC and WATCHDOG_PID variables from ``os.environ`` so child processes do not
        inherit them (like sd_notify's ``unset_environment``)."""
        self._env = dict(os.environ if env is None else env)
        raw = address if address is not None else self._env.get("NOTIFY_SOCKET")
        self._address = notify_address(raw)
        if raw and self._address is None:
            log.warning("NOTIFY_SOCKET=%r is not a path or @abstract name; not notifying systemd", raw)
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False
        self._closed = False
        if self._address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError as err:
                self._failed(err)
        if unset_environment:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(name, None)

    # ------------------------------------------------------------------ state

    @property
    def enabled(self) -> bool:
        """True when there is a socket to send to (NOTIFY_SOCKET was set and usable)."""
        return self._sock is not None and not self._closed

    @property
    def address(self) -> str | bytes | None:
        return self._address

    def watchdog_interval(self) -> float | None:
        """Seconds between :meth:`watchdog` calls, or ``None`` (no watchdog, or nowhere to send)."""
        if self._address is None:
            return None
        return watchdog_interval(self._env)

    # ------------------------------------------------------------------ sending

    def _failed(self, err: OSError) -> None:
        if not self._warned:
            self._warned = True
            log.warning("sd_notify to %r failed: %s (further failures are logged at debug level)",
                        self._address, err)
        else:
            log.debug("sd_notify to %r failed: %s", self._address, err)

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=value`` lines in one datagram (keys upper-cased). True if it was sent."""
        if not fields:
            return False
        message = "\n".join(f"{key.upper()}={_clean_value(value)}" for key, value in fields.items())
        return self._send(message.encode())

    def _send(self, data: bytes) -> bool:
        with self._lock:
            sock = self._sock
            if sock is None or self._closed or self._address is None:
                return False
            try:
                sock.sendto(data, self._address)
            except OSError as err:  # gone, refused, queue full (BlockingIOError), ...
                self._failed(err)
                return False
            return True

    def ready(self) -> bool:
        return self._send(b"READY=1")

    def status(self, text: str) -> bool:
        return self._send(f"STATUS={_clean_value(text)}".encode())

    def watchdog(self) -> bool:
        return self._send(b"WATCHDOG=1")

    def watchdog_trigger(self) -> bool:
        """Ask systemd to act as if the watchdog timed out (a self-detected hang)."""
        return self._send(b"WATCHDOG=trigger")

    def stopping(self) -> bool:
        return self._send(b"STOPPING=1")

    def reloading(self) -> bool:
        """``RELOADING=1`` with ``MONOTONIC_USEC`` (what Type=notify-reload wants); send ready() after."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self._send(f"RELOADING=1\nMONOTONIC_USEC={usec}".encode())

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Close the socket; later calls (and later sends) are no-ops."""
        with self._lock:
            self._closed = True
            sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Notifier(address={self._address!r}, enabled={self.enabled})"
