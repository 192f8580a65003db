"""Public layouts of the compiled protocol: how each received message's payload becomes wheel quantities.

One :class:`RxLayout` per consumed message, in :attr:`Protocol.rx_messages` order. The host codec's generic
decoder (:meth:`Protocol.decode`), the feedback plan's per-frame handlers and the batch executor of whole
logs all read these tables; none of them reaches into the compiler's internals.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from amrbridge.can.fastdecode import SignalLayout
from amrbridge.can.protocol.records import CounterSpec, FeedbackKind, FrameError

__all__ = ["RxLayout", "SignalLayout"]


@dataclass(frozen=True, slots=True)
class RxLayout:
    """How the decoded tuple of one rx message becomes wheel quantities.

    ``unpack(data)`` is the message's precompiled, guarded decoder: it checks the DLC, the CRC and the
    signal ranges (raising this frame's FrameError: bad_dlc, crc, range) and returns the physical values as
    a tuple in DBC signal order. ``crc(data)`` is the CRC-8 over ``data[:-1]`` or None, ``crc_init`` the CRC
    register after the id prefix (for a batch CRC with :data:`~amrbridge.can.fastdecode.CRC8_SAE_J1850_TABLE`),
    ``error(reason, what, signal=None)`` builds the FrameError of this frame. Indices are positions in the
    decoded tuple, -1 when the message has no such signal; ``*_factor`` converts the physical DBC value to SI.
    ``counter_spec``: the wheel's tick counter when ``position`` is one (then the raw position is the count),
    else None. ``signals``: the :class:`SignalLayout` of every decoded signal, in tuple order (None when the
    message needs the cantools fallback decoder). ``counter_modulus``: of the rolling counter (None: none)."""

    key: int  # arbitration id | EXT_FLAG for 29-bit ids
    source: int  # index in Protocol.rx_messages
    name: str
    wheel: int
    kind: FeedbackKind
    length: int
    crc: Callable[[bytes | bytearray], int] | None = field(repr=False)
    crc_init: int | None
    unpack: Callable[[bytes | bytearray], tuple] = field(repr=False)
    error: Callable[..., FrameError] = field(repr=False)
    position: int
    position_factor: float
    velocity: int
    velocity_factor: float
    steering_angle: int
    steering_angle_factor: float
    steering_rate: int
    steering_rate_factor: float
    state: int
    error_code: int
    enabled_state: int | None
    counter: int
    counter_modulus: int | None
    flags: tuple[tuple[int, int], ...]  # (index, FeedbackStatus bit)
    counter_spec: CounterSpec | None
    signals: tuple[SignalLayout, ...] | None = field(repr=False)

    @property
    def checked(self) -> tuple[SignalLayout, ...]:
        """The signals whose range the decoder checks (empty for the fallback decoder's unknown layout)."""
        return tuple(s for s in self.signals or () if s.bounds is not None)
