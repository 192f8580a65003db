"""Compiled frames: one DBC message ready to encode and check, and the roles its signals play (package-internal
records the compiler builds and the host and drive codecs use)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from amrbridge.can.fastdecode import Decoder, Guard
from amrbridge.can.fastencode import Encoder
from amrbridge.can.protocol.records import EXT_MASK, STD_MASK, CanId, CommandKind, CounterSpec, FeedbackKind, FrameError

if TYPE_CHECKING:
    import can

FLOAT32_MAX = 3.4028234663852886e38


@dataclass(frozen=True, slots=True)
class Frame:
    """One DBC message ready to encode / decode: defaults for every signal, counter, CRC, decoder."""

    message: Any  # cantools Message
    can_id: CanId
    base: Mapping[str, float]
    counter: str | None
    counter_modulus: int | None
    crc: Callable[[bytes | bytearray], int] | None
    crc_init: int | None
    decoder: Decoder
    float32: frozenset[str]
    encoder: Encoder  # the payload of a full signal mapping: cantools' strict encode, precompiled

    @property
    def label(self) -> str:
        return f"{self.can_id} {self.message.name}"

    def error(self, reason: str, what: str, signal: str | None = None) -> FrameError:
        return frame_error(self.can_id, self.message.name, reason, what, signal)

    def check_payload(self, data: bytes | bytearray) -> tuple:
        """DLC, CRC and range checks, then the decoded physical values (the decoder is guarded)."""
        return self.decoder.unpack(data)

    def encode(self, values: Mapping[str, float], counter: int, timestamp: float) -> can.Message:
        # python-can's Message is the frame record: imported here (a sys.modules lookup once loaded) so that
        # importing the codecs does not load it, as the core's layering test requires
        import can

        for name, value in values.items():
            if not math.isfinite(value):
                raise self.error(FrameError.RANGE, f"signal '{name}' = {value!r} is not finite", name)
            if name in self.float32 and abs(value) > FLOAT32_MAX:
                raise self.error(FrameError.RANGE, f"signal '{name}' = {value!r} overflows float32", name)
        signals = {**self.base, **values}
        if self.counter is not None:
            assert self.counter_modulus is not None  # the compiler sets both or neither
            signals[self.counter] = counter % self.counter_modulus
        try:
            data = self.encoder.pack(signals)
        except (ValueError, OverflowError) as e:  # EncodeRefused, or cantools' conversion of a NaN / inf
            raise self.error(FrameError.RANGE, str(e)) from None
        if self.crc is not None:
            data[-1] = self.crc(data)
        return can.Message(timestamp=timestamp, arbitration_id=self.can_id.arbitration_id,
                           is_extended_id=self.can_id.is_extended_id, data=data, is_rx=False)


@dataclass(frozen=True, slots=True)
class Role:
    signal: str
    factor: float  # SI value = physical DBC value * factor


@dataclass(frozen=True, slots=True)
class RxRoles:
    """A received message: its frame, what it carries, the roles of its signals, its status flags."""

    frame: Frame
    kind: FeedbackKind
    source: int
    roles: Mapping[str, Role]
    flags: tuple[tuple[str, int], ...]


@dataclass(frozen=True, slots=True)
class CommandPlan:
    """A host → drive message as the drive decodes it."""

    frame: Frame
    kind: CommandKind
    wheel: int | None
    roles: Mapping[str, Role]
    mode_steer: int | None
    enable_off: int | None


@dataclass(frozen=True, slots=True)
class WheelPlan:
    """Everything the codecs need to speak for one wheel."""

    setpoint: Frame
    velocity: Role
    mode: str | None
    mode_velocity: int | None
    mode_steer: int | None
    steer_frame: Frame | None
    steer: Role | None
    enable: Frame | None
    enable_state: str | None
    enable_on: int | None
    enable_off: int | None
    rx: tuple[RxRoles, ...]
    counter: CounterSpec | None


def frame_error(cid: CanId, name: str, reason: str, what: str, signal: str | None = None) -> FrameError:
    """The FrameError of message ``name`` on ``cid``: ``"0x201 ENC_FB_1: what"``."""
    return FrameError(reason, f"{cid} {name}: {what}", arbitration_id=cid.arbitration_id,
                      is_extended_id=cid.is_extended_id, frame=name, signal=signal)


def frame_guard(cid: CanId, name: str, length: int, crc: Callable[[bytes | bytearray], int] | None) -> Guard:
    """What a received or sent frame is checked for before it is decoded: DLC, CRC, signal ranges."""
    return Guard(
        length_error=lambda got: frame_error(cid, name, FrameError.BAD_DLC, f"expected {length} data bytes, got {got}"),
        crc=crc,
        crc_error=lambda data, c: frame_error(cid, name, FrameError.CRC, f"CRC 0x{data[-1]:02X} != computed 0x{c:02X}"),
        range_error=lambda e: frame_error(cid, name, FrameError.RANGE, str(e), e.name),
    )


def can_filters(ids: tuple[CanId, ...]) -> list[dict[str, Any]]:
    """python-can / SocketCAN kernel filters for exactly ``ids`` (exact id, exact frame format)."""
    return [{"can_id": c.arbitration_id, "can_mask": EXT_MASK if c.is_extended_id else STD_MASK,
             "extended": c.is_extended_id} for c in ids]


def flag_values(rx: RxRoles, status: int) -> dict[str, float]:
    return {signal: 1 if status & bit else 0 for signal, bit in rx.flags}


def state_value(frame: Frame, signal: str, state: int | str) -> int:
    """A state given as a number or a VAL_ name."""
    if isinstance(state, str):
        choices = frame.message.get_signal_by_name(signal).choices or {}
        for number, name in choices.items():
            if str(name) == state:
                return number
        raise frame.error(FrameError.RANGE, f"{state!r} is not a value of signal '{signal}'", signal)
    return state
