"""Drain a SocketCAN raw socket in one batch: the fd read path's per-frame cost, measured and cut.

python-can's ``bus.recv(0)`` on SocketCAN costs ~5 µs per frame (a ``select`` per frame, then
``capture_message``, then the ``BusABC.recv`` wrapper's filter test and a level-9 log call); at a full
1 Mbit/s bus (~8 k frames/s) that alone is 4 % of a core. :func:`drain` reads every ready frame with one
non-blocking ``recvmsg`` each (``MSG_DONTWAIT``: no ``select``), decodes the kernel's ``struct can_frame`` /
``canfd_frame`` and its ``SO_TIMESTAMPNS`` stamp exactly as python-can's ``capture_message`` does, and builds
the same ``can.Message``, set slot by slot (tests/test_socketcan_drain.py holds the two equal on random frames;
~1.7 µs per frame against python-can's 5.3, ``benchmarks/socketcan_read.py`` side by side).

It applies to a python-can ``SocketcanBus`` whose filters are the kernel's (python-can falls back to filtering
in ``recv`` when the kernel refused them: then :func:`drainer` says no and the caller keeps ``recv``).
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable

import can

try:  # python-can's SocketCAN layer imports on any OS; it only fails to open a socket without SocketCAN
    from can.interfaces.socketcan.socketcan import SocketcanBus
except ImportError:  # pragma: no cover - a python-can without it
    SocketcanBus = None  # type: ignore[assignment,misc]

__all__ = ["MESSAGE_FIELDS", "Drain", "drain", "drainer"]

#: (can_id, len, flags, len8_dlc) of ``struct can_frame`` / ``canfd_frame`` (linux/can.h), data from byte 8
_HEADER = struct.Struct("=IBB1xB")
_TIMESPEC = struct.Struct("@ll")  # SO_TIMESTAMPNS' struct timespec
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_CAN_MTU, _CANFD_MTU = 16, 72
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000
_CANFD_BRS, _CANFD_ESI = 0x01, 0x02
# plain ints: ``int & socket.MSG_DONTROUTE`` (an IntFlag) goes through enum.__and__, ~1 µs per frame
_DONTWAIT, _DONTROUTE = int(socket.MSG_DONTWAIT), int(socket.MSG_DONTROUTE)
#: a CAN FD length the kernel reports, rounded up to a valid FD length (as python-can's dissect_can_frame)
_FD_LEN = [next(n for n in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if n >= k) for k in range(65)]

#: every attribute of a can.Message; drain sets each (a python-can whose Message has others is read with recv)
MESSAGE_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                  "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
_SLOTS_KNOWN = set(getattr(can.Message, "__slots__", ())) - {"__weakref__"} == set(MESSAGE_FIELDS)

#: ``drain(batch, limit)``: appends up to ``limit`` ready frames to ``batch``; raises can.CanOperationError
Drain = Callable[[list[can.Message], int], None]


def drain(sock: socket.socket, channel: str, batch: list[can.Message], limit: int) -> None:
    """Append every ready frame (at most ``limit`` in all) of SocketCAN raw socket ``sock`` to ``batch``.

    ``channel`` names the frames; ``""`` (a socket bound to every interface) takes each frame's interface
    from its source address, as python-can does. Returns when the socket is empty. The messages are complete only
    while ``can.Message`` has exactly the slots in :data:`MESSAGE_FIELDS`: call it through :func:`drainer`,
    which checks that once.

    Raises:
        can.CanOperationError: the socket failed (the interface went down, the socket was closed) or gave
            something that is not a CAN frame; frames read before it are in ``batch``.
    """
    recvmsg, header, stamp, message = sock.recvmsg, _HEADER.unpack_from, _TIMESPEC.unpack_from, can.Message
    new = message.__new__
    dontwait, dontroute, anc_size, mtu_fd = _DONTWAIT, _DONTROUTE, _ANCILLARY, _CANFD_MTU
    while len(batch) < limit:
        try:
            cf, anc, msg_flags, addr = recvmsg(mtu_fd, anc_size, dontwait)
        except BlockingIOError:
            return
        except OSError as exc:
            raise can.CanOperationError(f"Error receiving: {exc.strerror or exc}", exc.errno) from exc
        size = len(cf)
        if size != _CAN_MTU and size != mtu_fd:  # noqa: PLR1714 - the two MTUs, spelled as the kernel's
            raise can.CanOperationError(f"not a SocketCAN frame: {size} bytes (the other end closed the socket?)"
                                        if size == 0 else f"not a SocketCAN frame: {size} bytes")
        can_id, n, flags, len8_dlc = header(cf)
        if n > 64:
            raise can.CanOperationError(f"not a SocketCAN frame: data length {n}")
        n = dlc = _FD_LEN[n]
        fd = size == mtu_fd
        if not fd:
            flags = 0  # not valid in a classic frame
            if n == 8 and 8 < len8_dlc <= 15:  # a classic frame's raw DLC 9..15 (CAN_CTRLMODE_CC_LEN8_DLC)
                dlc = len8_dlc
        if anc:
            sec, nsec = stamp(anc[0][2])
            if nsec >= 1_000_000_000:
                raise can.CanOperationError(f"timestamp nanoseconds out of range: {nsec}")
            ts = sec + nsec * 1e-9
        else:  # no stamp from the kernel (never on a python-can socket: it asks for SO_TIMESTAMPNS)
            ts = time.time()
        # a can.Message built slot by slot: python-can's keyword __init__ costs ~0.6 µs more per frame (drainer()
        # takes this path only while Message's slots are the twelve set here, MESSAGE_FIELDS)
        m = new(message)
        m.timestamp = ts
        m.channel = channel or (addr[0] if isinstance(addr, tuple) else addr)
        if can_id & _EFF:
            m.arbitration_id = can_id & 0x1FFFFFFF
            m.is_extended_id = True
        else:
            m.arbitration_id = can_id & 0x7FF
            m.is_extended_id = False
        m.is_remote_frame = rtr = can_id & _RTR != 0
        m.is_error_frame = can_id & _ERR != 0
        m.is_fd = fd
        m.is_rx = msg_flags & dontroute == 0
        m.bitrate_switch = flags & _CANFD_BRS != 0
        m.error_state_indicator = flags & _CANFD_ESI != 0
        m.dlc = dlc
        m.data = bytearray() if rtr else bytearray(cf[8:8 + n])  # a remote frame carries none (as __init__)
        batch.append(m)


def drainer(bus: can.BusABC) -> Drain | None:
    """The batch drain for ``bus`` when it is python-can's SocketCAN bus with kernel filtering, else None
    (read it with ``bus.recv``)."""
    if SocketcanBus is None or not isinstance(bus, SocketcanBus) or not _SLOTS_KNOWN:
        return None
    if bus.filters and not getattr(bus, "_is_filtered", False):  # python-can filters in software: keep recv
        return None
    sock, channel = bus.socket, bus.channel or ""

    def drain_bus(batch: list[can.Message], limit: int) -> None:
        drain(sock, channel, batch, limit)

    return drain_bus
