"""The compiled CAN protocol: DBC (or any cantools Database) + wheel mapping, resolved once into frozen tables.

Split by job:

- :mod:`.records` — ids, kinds, decoded frames (:class:`Feedback`, :class:`HostCommand`), :class:`FrameError`,
  :class:`CounterSpec`; :mod:`.counters` — :class:`CounterChecker`, the rolling-counter state the host keeps;
- :mod:`.layouts` — the public per-message tables (:class:`RxLayout`, :class:`SignalLayout`) that decoders,
  the feedback plan and the batch executor read;
- :mod:`.compiler` — spec + cantools Database → :class:`Protocol` (pure: no file is read here);
- :mod:`.host` — the bridge's codec (decode feedback, encode setpoints / enable / e-stop / heartbeat);
- :mod:`.drive` — the drives' codec (what the firmware simulator speaks);
- :mod:`.compiled` — :class:`Protocol`, the frozen tables with both codecs.

DBC files are loaded by the shell, :mod:`amrbridge.can.dbc` (:func:`compile_protocol`). Importing this package
loads neither cantools nor python-can until a codec or the compiler is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from amrbridge.can.protocol.counters import CounterChecker
from amrbridge.can.protocol.records import (
    EXT_FLAG,
    TAU,
    CanId,
    CommandKind,
    CounterSpec,
    Feedback,
    FeedbackKind,
    FeedbackStatus,
    FrameError,
    HostCommand,
    RxMessage,
    WheelProtocol,
)

if TYPE_CHECKING:
    from amrbridge.can.dbc import compile_protocol
    from amrbridge.can.profiles import ProtocolSpec, WheelLink
    from amrbridge.can.protocol.compiled import Protocol
    from amrbridge.can.protocol.compiler import compile_database
    from amrbridge.can.protocol.layouts import RxLayout, SignalLayout

_LAZY = {
    "Protocol": "amrbridge.can.protocol.compiled",
    "compile_database": "amrbridge.can.protocol.compiler",
    "compile_protocol": "amrbridge.can.dbc",
    "RxLayout": "amrbridge.can.protocol.layouts",
    "SignalLayout": "amrbridge.can.protocol.layouts",
    "ProtocolSpec": "amrbridge.can.profiles",
    "WheelLink": "amrbridge.can.profiles",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EXT_FLAG",
    "TAU",
    "CanId",
    "CommandKind",
    "CounterChecker",
    "CounterSpec",
    "Feedback",
    "FeedbackKind",
    "FeedbackStatus",
    "FrameError",
    "HostCommand",
    "Protocol",
    "ProtocolSpec",
    "RxLayout",
    "RxMessage",
    "SignalLayout",
    "WheelLink",
    "WheelProtocol",
    "compile_database",
    "compile_protocol",
]
