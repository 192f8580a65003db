"""CAN side of amrbridge: DBC profiles, the wheel mapping and the compiled protocol.

``compile_protocol(ProtocolSpec(...))`` loads the DBC once with cantools and returns a frozen
:class:`Protocol` whose :meth:`~Protocol.decode` is the bridge's hot path (see :mod:`.protocol`).
"""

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
    compile_protocol,
)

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
    "compile_protocol",
]
