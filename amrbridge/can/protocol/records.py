"""What the compiled protocol speaks in: ids, kinds, decoded frames, errors, counters (plain records, no I/O).

Units: rad, rad/s of the WHEEL (after gear ratio and invert), s; steering angle = wheel heading (rolling
direction from the robot x axis, CCW positive).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple

from amrbridge.errors import ProtocolError
from amrbridge.odometry import wrap_delta_unchecked

__all__ = [
    "EXT_FLAG",
    "EXT_MASK",
    "STD_MASK",
    "TAU",
    "CanId",
    "CommandKind",
    "CounterSpec",
    "Feedback",
    "FeedbackKind",
    "FeedbackStatus",
    "FrameError",
    "HostCommand",
    "RxMessage",
    "WheelProtocol",
]

EXT_FLAG = 0x80000000  # key bit for 29-bit ids (same convention as cantools and SocketCAN)
STD_MASK, EXT_MASK = 0x7FF, 0x1FFFFFFF
TAU = 2.0 * math.pi


class FeedbackKind(IntEnum):
    ENCODER = 1  # position and/or velocity of the wheel
    STEERING = 2  # steering angle and rate
    HEARTBEAT = 3  # drive state / error code


class FeedbackStatus(IntFlag):
    """Bits of :attr:`Feedback.status` (a plain int: test with ``fb.status & FeedbackStatus.FAULT``)."""

    ENABLED = 1
    FAULT = 2
    OVERCURRENT = 4
    ENCODER_ERROR = 8


class CommandKind(IntEnum):
    SETPOINT = 1
    ENABLE = 2
    ESTOP = 3
    HOST_HEARTBEAT = 4


class FrameError(ProtocolError):
    """A frame that does not decode or a value that does not encode.

    ``reason`` is one of ``"unknown_id"``, ``"bad_dlc"``, ``"counter"``, ``"crc"``, ``"range"``,
    ``"unsupported"`` (the profile or wheel has no such frame)."""

    UNKNOWN_ID = "unknown_id"
    BAD_DLC = "bad_dlc"
    COUNTER = "counter"
    CRC = "crc"
    RANGE = "range"
    UNSUPPORTED = "unsupported"

    def __init__(self, reason: str, message: str, *, arbitration_id: int | None = None,
                 is_extended_id: bool | None = None, frame: str | None = None,
                 signal: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.arbitration_id = arbitration_id
        self.is_extended_id = is_extended_id
        self.frame = frame
        self.signal = signal


class CanId(NamedTuple):
    arbitration_id: int
    is_extended_id: bool

    @property
    def key(self) -> int:
        return self.arbitration_id | (EXT_FLAG if self.is_extended_id else 0)

    def __str__(self) -> str:
        if self.is_extended_id:
            return f"0x{self.arbitration_id:08X} (extended)"
        return f"0x{self.arbitration_id:03X}"


@dataclass(frozen=True, slots=True)
class CounterSpec:
    """A wrapping position counter as the DBC signal defines it (``bits`` wide, two's complement if
    ``signed``), ``ticks_per_wheel_rev`` = encoder ticks per motor revolution * gear ratio, ``direction``
    -1 for an inverted motor. Odometry unwraps with :meth:`delta` / :meth:`delta_rad`."""

    bits: int
    signed: bool
    ticks_per_wheel_rev: float
    direction: int

    def delta(self, previous: int, current: int) -> int:
        """Ticks from ``previous`` to ``current`` raw count across a wrap (|result| ≤ 2**(bits-1))."""
        return wrap_delta_unchecked(previous, current, self.bits)  # bits checked by the DBC signal

    def delta_rad(self, previous: int, current: int) -> float:
        """Wheel rotation in rad from ``previous`` to ``current`` raw count."""
        return self.direction * self.delta(previous, current) * TAU / self.ticks_per_wheel_rev

    def to_rad(self, raw: int) -> float:
        """Wheel angle in rad of a raw count (not unwrapped)."""
        return raw * (self.direction * TAU / self.ticks_per_wheel_rev)

    def from_rad(self, position_rad: float) -> int:
        """The raw count real firmware sends for a continuous wheel angle: rounded, wrapped to ``bits``."""
        n = round(position_rad * self.direction * self.ticks_per_wheel_rev / TAU) & ((1 << self.bits) - 1)
        return n - (1 << self.bits) if self.signed and n >= 1 << (self.bits - 1) else n


class Feedback(NamedTuple):
    """One decoded drive → host frame. Fields a frame does not carry are None.

    ``position_rad`` wheel angle [rad]; from a tick counter it is ``raw_count`` converted (it wraps with
    the counter: unwrap with ``counter_spec.delta_rad``). ``velocity_rad_s`` wheel speed [rad/s].
    ``steering_rad`` wheel heading [rad], ``steering_rate_rad_s`` [rad/s]. ``status`` FeedbackStatus bits.
    ``state`` / ``error_code`` raw drive state and error. ``counter`` rolling counter. ``source`` index in
    :attr:`Protocol.rx_messages`. ``timestamp`` [s] as given to decode."""

    wheel: int
    kind: FeedbackKind
    source: int
    timestamp: float
    position_rad: float | None
    velocity_rad_s: float | None
    raw_count: int | None
    counter_spec: CounterSpec | None
    steering_rad: float | None
    steering_rate_rad_s: float | None
    status: int
    state: int | None
    error_code: int | None
    counter: int | None


class HostCommand(NamedTuple):
    """One decoded host → drive frame (firmware side). ``wheel`` is None for broadcast frames.
    ``speed_rad_s`` wheel speed [rad/s]; ``steering_rad`` None unless the frame commands steering;
    ``enabled`` False when the frame disables the drive; ``mode`` / ``state`` raw enum values."""

    kind: CommandKind
    wheel: int | None
    speed_rad_s: float | None
    steering_rad: float | None
    mode: int | None
    enabled: bool | None
    state: int | None
    counter: int | None


@dataclass(frozen=True, slots=True)
class RxMessage:
    """A frame the bridge consumes. ``cycle_time_s`` from ``GenMsgCycleTime`` (None if not cyclic)."""

    can_id: CanId
    name: str
    wheel: int
    kind: FeedbackKind
    length: int
    cycle_time_s: float | None
    counter_modulus: int | None
    fast: bool


@dataclass(frozen=True, slots=True)
class WheelProtocol:
    """A wheel's resolved mapping: ``messages`` is the effective key → DBC name mapping."""

    index: int
    name: str
    node_id: int | None
    steering: bool
    gear_ratio: float
    invert: bool
    counter: CounterSpec | None
    messages: Mapping[str, str]
