"""CAN side of amrbridge: DBC profiles, the wheel mapping and the compiled protocol.

``compile_protocol(ProtocolSpec(...))`` loads the DBC once with cantools and returns a frozen
:class:`Protocol` whose :meth:`~Protocol.decode` is the bridge's hot path (see :mod:`.protocol`). Names are
imported on first use, so the records (:class:`FeedbackStatus`, ...) load neither cantools nor python-can.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from amrbridge.can.dbc import compile_protocol
    from amrbridge.can.profiles import MESSAGE_KEYS, PROFILES, ProtocolSpec, WheelLink
    from amrbridge.can.protocol import (
        EXT_FLAG,
        CanId,
        CommandKind,
        CounterChecker,
        CounterSpec,
        Feedback,
        FeedbackKind,
        FeedbackStatus,
        FrameError,
        HostCommand,
        Protocol,
        RxMessage,
        WheelProtocol,
        compile_database,
    )

_PROFILES = ("MESSAGE_KEYS", "PROFILES", "ProtocolSpec", "WheelLink")
_PROTOCOL = ("EXT_FLAG", "CanId", "CommandKind", "CounterChecker", "CounterSpec", "Feedback", "FeedbackKind",
             "FeedbackStatus", "FrameError", "HostCommand", "Protocol", "RxMessage", "WheelProtocol",
             "compile_database")


def __getattr__(name: str) -> Any:
    if name in _PROFILES:
        return getattr(importlib.import_module("amrbridge.can.profiles"), name)
    if name in _PROTOCOL:
        return getattr(importlib.import_module("amrbridge.can.protocol"), name)
    if name == "compile_protocol":
        return importlib.import_module("amrbridge.can.dbc").compile_protocol
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EXT_FLAG",
    "MESSAGE_KEYS",
    "PROFILES",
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
    "RxMessage",
    "WheelLink",
    "WheelProtocol",
    "compile_database",
    "compile_protocol",
]
