"""The compiled CAN protocol: DBC + wheel mapping, resolved once into frozen lookup tables.

:func:`compile_protocol` loads the DBC with cantools (``strict=True``), resolves every message and signal
each wheel needs (ConfigError naming the path otherwise) and returns a frozen :class:`Protocol`:

- bridge side: :meth:`Protocol.decode` (hot path: one dict lookup + a precompiled decoder, a few µs),
  :meth:`~Protocol.encode_setpoint`, :meth:`~Protocol.encode_enable`, :meth:`~Protocol.encode_estop`,
  :meth:`~Protocol.encode_heartbeat`, :attr:`~Protocol.rx_ids`, :meth:`~Protocol.can_filters`;
- firmware side (drive simulator): :meth:`~Protocol.decode_command`, :meth:`~Protocol.decode_setpoint`,
  :meth:`~Protocol.encode_feedback`, :meth:`~Protocol.encode_steering_feedback`,
  :meth:`~Protocol.encode_drive_heartbeat`, :attr:`~Protocol.firmware_rx_ids`.

Units inside: rad, rad/s of the WHEEL (after gear ratio and invert), s; steering angle = wheel heading
(rolling direction from the robot x axis, CCW positive). Rolling-counter continuity is state, so it lives
in :class:`CounterChecker`, which the bridge owns; the Protocol itself never changes.

Encoding never clips or wraps a physical value: NaN, inf and values outside the DBC range raise
:class:`FrameError` with ``reason == "range"``. Rolling counters (``counter=``) are taken modulo their range.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import bitstruct
import can
import cantools
from cantools.database.can.message import Message
from cantools.database.errors import EncodeError

from amrbridge.can import profiles as P
from amrbridge.can.fastdecode import Decoder, RangeViolation, compile_decoder, make_crc8_sae_j1850
from amrbridge.can.profiles import ProtocolSpec, WheelLink
from amrbridge.errors import ConfigError, ProtocolError
from amrbridge.odometry import wrap_delta_unchecked

__all__ = [
    "EXT_FLAG",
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
    "WheelLink",
    "WheelProtocol",
    "compile_protocol",
]

EXT_FLAG = 0x80000000  # key bit for 29-bit ids (same convention as cantools and SocketCAN)
STD_MASK, EXT_MASK = 0x7FF, 0x1FFFFFFF
FLOAT32_MAX = 3.4028234663852886e38
TAU = 2.0 * math.pi


# --------------------------------------------------------------------------------------------------------
# public records
# --------------------------------------------------------------------------------------------------------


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
class RxLayout:
    """How the decoded tuple of one rx message becomes :class:`Feedback` fields: the table the generic
    handler (:meth:`Protocol.decode`) and the fused ingest path (``amrbridge/ingest.py``) both read.

    ``unpack(data)`` is the message's precompiled decoder (tuple in DBC signal order; raises RangeViolation),
    ``crc(data)`` its CRC-8 over ``data[:-1]`` or None, ``error(reason, what, signal=None)`` builds the
    FrameError of this frame. Indices are positions in the decoded tuple, -1 when the message has no such
    signal; ``*_factor`` converts the physical DBC value to SI. ``counter_spec``: the wheel's tick counter
    when ``position`` is one (then Feedback.raw_count is the raw position), else None."""

    key: int  # arbitration id | EXT_FLAG for 29-bit ids
    source: int  # index in Protocol.rx_messages
    wheel: int
    kind: FeedbackKind
    length: int
    crc: Callable[[bytes], int] | None
    unpack: Callable[[bytes], tuple]
    error: Callable[..., FrameError]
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
    flags: tuple[tuple[int, int], ...]  # (index, FeedbackStatus bit)
    counter_spec: CounterSpec | None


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


class CounterChecker:
    """Rolling-counter continuity of the rx frames, owned by the bridge (one per bus reader).

    ``check(fb)`` returns ``fb`` or raises FrameError("counter") when the counter did not advance by 1
    (by 1..1+allowed_skips if frames may be dropped); a repeated counter (frozen firmware) is an error
    too. After an error it resynchronises on the frame it saw, so one glitch gives one error."""

    __slots__ = ("_allowed", "_last", "_modulus", "_rx")

    def __init__(self, protocol: Protocol, *, allowed_skips: int = 0) -> None:
        self._rx = protocol.rx_messages
        self._modulus = [m.counter_modulus for m in self._rx]
        self._last: list[int | None] = [None] * len(self._rx)
        self._allowed = allowed_skips

    def check(self, fb: Feedback) -> Feedback:
        c = fb.counter
        if c is None:
            return fb
        s = fb.source
        last = self._last[s]
        self._last[s] = c
        if last is None:
            return fb
        mod = self._modulus[s]
        if 1 <= (c - last) % mod <= 1 + self._allowed:
            return fb
        raise self.error(s, last, c)

    def error(self, source: int, last: int, counter: int) -> FrameError:
        """The FrameError("counter") of rx message ``source`` seeing ``counter`` after ``last``."""
        rx, mod = self._rx[source], self._modulus[source]
        return FrameError(FrameError.COUNTER,
                          f"{rx.can_id} {rx.name}: rolling counter {last} -> {counter}, expected {(last + 1) % mod}",
                          arbitration_id=rx.can_id.arbitration_id, is_extended_id=rx.can_id.is_extended_id,
                          frame=rx.name)

    @property
    def allowed_skips(self) -> int:
        return self._allowed

    @property
    def last_counters(self) -> list[int | None]:
        """The last counter seen per rx message (None: none yet), the very list :meth:`check` updates; it
        stays the same object across :meth:`reset`, so a fused ingest path (amrbridge/ingest.py) can hold it."""
        return self._last

    def reset(self, source: int | None = None) -> None:
        """Forget the last counter of one rx message (``source``) or of all (e.g. after a bus restart)."""
        if source is None:
            self._last[:] = [None] * len(self._rx)  # in place: see last_counters
        else:
            self._last[source] = None


# --------------------------------------------------------------------------------------------------------
# compiled frames (internal)
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Frame:
    """One DBC message ready to encode / decode: defaults for every signal, counter, CRC, decoder."""

    message: Message
    can_id: CanId
    base: Mapping[str, float]
    counter: str | None
    counter_modulus: int | None
    crc: Callable[[bytes], int] | None
    decoder: Decoder
    float32: frozenset[str]

    @property
    def label(self) -> str:
        return f"{self.can_id} {self.message.name}"

    def error(self, reason: str, what: str, signal: str | None = None) -> FrameError:
        return FrameError(reason, f"{self.label}: {what}", arbitration_id=self.can_id.arbitration_id,
                          is_extended_id=self.can_id.is_extended_id, frame=self.message.name, signal=signal)

    def check_payload(self, data: bytes) -> tuple:
        """DLC, CRC and range checks, then the decoded physical values (firmware side, not hot)."""
        if len(data) != self.message.length:
            raise self.error(FrameError.BAD_DLC,
                             f"expected {self.message.length} data bytes, got {len(data)}")
        if self.crc is not None and (want := self.crc(data)) != data[-1]:
            raise self.error(FrameError.CRC, f"CRC 0x{data[-1]:02X} != computed 0x{want:02X}")
        try:
            return self.decoder.unpack(data)
        except RangeViolation as e:
            raise self.error(FrameError.RANGE, str(e), e.name) from None

    def encode(self, values: Mapping[str, float], counter: int, timestamp: float) -> can.Message:
        for name, value in values.items():
            if not math.isfinite(value):
                raise self.error(FrameError.RANGE, f"signal '{name}' = {value!r} is not finite", name)
            if name in self.float32 and abs(value) > FLOAT32_MAX:
                raise self.error(FrameError.RANGE, f"signal '{name}' = {value!r} overflows float32", name)
        signals = {**self.base, **values}
        if self.counter is not None:
            signals[self.counter] = counter % self.counter_modulus
        try:
            data = bytearray(self.message.encode(signals, scaling=True, strict=True))
        except (EncodeError, ValueError, OverflowError, bitstruct.Error) as e:
            raise self.error(FrameError.RANGE, str(e)) from None
        if self.crc is not None:
            data[-1] = self.crc(data)
        return can.Message(timestamp=timestamp, arbitration_id=self.can_id.arbitration_id,
                           is_extended_id=self.can_id.is_extended_id, data=data, is_rx=False)


@dataclass(frozen=True, slots=True)
class _Role:
    signal: str
    factor: float  # SI value = physical DBC value * factor


@dataclass(frozen=True, slots=True)
class _RxPlan:
    frame: _Frame
    kind: FeedbackKind
    source: int
    roles: Mapping[str, _Role]
    flags: tuple[tuple[str, int], ...]


@dataclass(frozen=True, slots=True)
class _CmdPlan:
    frame: _Frame
    kind: CommandKind
    wheel: int | None
    roles: Mapping[str, _Role]
    mode_steer: int | None
    enable_off: int | None


@dataclass(frozen=True, slots=True)
class _WheelPlan:
    setpoint: _Frame
    velocity: _Role
    mode: str | None
    mode_velocity: int | None
    mode_steer: int | None
    steer_frame: _Frame | None
    steer: _Role | None
    enable: _Frame | None
    enable_state: str | None
    enable_on: int | None
    enable_off: int | None
    rx: tuple[_RxPlan, ...]
    counter: CounterSpec | None


# --------------------------------------------------------------------------------------------------------
# the protocol
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Protocol:
    """A compiled, immutable CAN protocol (build it with :func:`compile_protocol`)."""

    profile: str
    dbc_path: str
    database: cantools.database.can.Database = field(repr=False)
    wheels: tuple[WheelProtocol, ...] = field(repr=False)
    rx_messages: tuple[RxMessage, ...] = field(repr=False)
    tx_ids: tuple[CanId, ...] = field(repr=False)
    _rx: dict[int, Callable[[bytes, float], Feedback]] = field(repr=False)
    _plans: tuple[_WheelPlan, ...] = field(repr=False)
    _estop: tuple[_Frame, ...] = field(repr=False)
    _host_heartbeat: tuple[tuple[_Frame, str | None], ...] = field(repr=False)
    _commands: dict[int, _CmdPlan] = field(repr=False)
    rx_layouts: tuple[RxLayout, ...] = field(default=(), repr=False)  # in rx_messages order

    # ---- bridge side -------------------------------------------------------------------------------

    @property
    def rx_ids(self) -> tuple[CanId, ...]:
        """Exactly the ids the bridge consumes."""
        return tuple(m.can_id for m in self.rx_messages)

    def can_filters(self) -> list[dict[str, Any]]:
        """python-can / SocketCAN kernel filters for :attr:`rx_ids` (exact id, exact frame format)."""
        return _filters(self.rx_ids)

    def decode(self, arbitration_id: int, is_extended_id: bool, data: bytes,
               timestamp: float = 0.0) -> Feedback:
        """Decode one received frame. Raises FrameError: unknown_id, bad_dlc, crc, range."""
        handler = self._rx.get(arbitration_id | EXT_FLAG if is_extended_id else arbitration_id)
        if handler is None:
            cid = CanId(arbitration_id, bool(is_extended_id))
            raise FrameError(FrameError.UNKNOWN_ID, f"{cid}: not a frame this protocol receives",
                             arbitration_id=arbitration_id, is_extended_id=bool(is_extended_id))
        return handler(data, timestamp)

    def decode_message(self, msg: can.Message) -> Feedback:
        """:meth:`decode` of a python-can message."""
        return self.decode(msg.arbitration_id, msg.is_extended_id, msg.data, msg.timestamp)

    def new_counter_checker(self, *, allowed_skips: int = 0) -> CounterChecker:
        return CounterChecker(self, allowed_skips=allowed_skips)

    def encode_setpoint(self, wheel_index: int, speed_rad_s: float, steering_rad: float | None = None, *,
                        counter: int = 0, timestamp: float = 0.0) -> list[can.Message]:
        """Setpoint frame(s) for a wheel: speed [rad/s of the wheel], steering heading [rad] (steering
        wheels only; None = hold). amr_drive: SETPOINT_n; odrive: Set_Input_Vel [rev/s of the motor];
        vesc: SET_RPM [ERPM]. Out of range / NaN / inf → FrameError("range")."""
        plan = self._plans[wheel_index]
        values = {plan.velocity.signal: speed_rad_s / plan.velocity.factor}
        if steering_rad is not None and plan.steer is None:
            raise plan.setpoint.error(FrameError.UNSUPPORTED,
                                      f"wheel {self.wheels[wheel_index].name!r} has no steering")
        if plan.mode is not None:
            values[plan.mode] = plan.mode_velocity if steering_rad is None else plan.mode_steer
        elif steering_rad is None and plan.steer is not None and plan.steer_frame is None:
            # no mode signal to say "hold": sending the default angle would turn the wheel
            raise plan.setpoint.error(FrameError.UNSUPPORTED, "this mapping has no setpoint_mode to hold "
                                      "the steering angle; pass steering_rad")
        if steering_rad is None or plan.steer_frame is not None:
            out = [plan.setpoint.encode(values, counter, timestamp)]
            if steering_rad is not None:
                steer = {plan.steer.signal: steering_rad / plan.steer.factor}
                out.append(plan.steer_frame.encode(steer, counter, timestamp))
            return out
        values[plan.steer.signal] = steering_rad / plan.steer.factor
        return [plan.setpoint.encode(values, counter, timestamp)]

    def encode_enable(self, wheel_index: int, enabled: bool, *, counter: int = 0,
                      timestamp: float = 0.0) -> list[can.Message]:
        """Enable / disable frame of a wheel ([] if the profile has none: VESC)."""
        plan = self._plans[wheel_index]
        if plan.enable is None:
            return []
        state = plan.enable_on if enabled else plan.enable_off
        return [plan.enable.encode({plan.enable_state: state}, counter, timestamp)]

    def encode_estop(self, *, counter: int = 0, timestamp: float = 0.0) -> list[can.Message]:
        """E-stop frames: the amr_drive broadcast, ODrive Estop per axis, VESC SET_CURRENT 0 A per motor."""
        return [frame.encode({}, counter, timestamp) for frame in self._estop]

    def encode_heartbeat(self, state: int | str, counter: int = 0, *,
                         timestamp: float = 0.0) -> list[can.Message]:
        """Host heartbeat frames; ``state`` a number or a VAL_ name (amr_drive: "OPERATIONAL").
        [] for profiles without a host heartbeat (ODrive, VESC)."""
        out = []
        for frame, signal in self._host_heartbeat:
            values = {} if signal is None else {signal: _state_value(frame, signal, state)}
            out.append(frame.encode(values, counter, timestamp))
        return out

    # ---- firmware side -----------------------------------------------------------------------------

    @property
    def firmware_rx_ids(self) -> tuple[CanId, ...]:
        """The ids the drive firmware consumes (= the bridge's tx ids)."""
        return self.tx_ids

    def firmware_can_filters(self) -> list[dict[str, Any]]:
        return _filters(self.tx_ids)

    @property
    def estop_ids(self) -> tuple[CanId, ...]:
        """E-stop ids: a drive must stop on ANY frame with one of these ids, even one that fails to decode."""
        return tuple(frame.can_id for frame in self._estop)

    def decode_command(self, msg: can.Message) -> HostCommand:
        """Decode a host → drive frame as the firmware does (DLC, CRC, ranges checked). Raises FrameError;
        a frame on one of :attr:`estop_ids` must stop the drive even then."""
        key = msg.arbitration_id | (EXT_FLAG if msg.is_extended_id else 0)
        plan = self._commands.get(key)
        if plan is None:
            cid = CanId(msg.arbitration_id, bool(msg.is_extended_id))
            raise FrameError(FrameError.UNKNOWN_ID, f"{cid}: not a frame the drives receive",
                             arbitration_id=msg.arbitration_id, is_extended_id=bool(msg.is_extended_id))
        values = dict(zip(plan.frame.decoder.names, plan.frame.check_payload(bytes(msg.data)), strict=True))
        roles = plan.roles

        def get(key: str) -> Any:
            role = roles.get(key)
            return None if role is None else values[role.signal]

        speed = get("setpoint_velocity")
        if speed is not None:
            speed *= roles["setpoint_velocity"].factor
        mode = get("setpoint_mode")
        steering = get("setpoint_steering")
        if steering is not None:
            steering = steering * roles["setpoint_steering"].factor
            if mode is not None and mode != plan.mode_steer:
                steering = None
        state = get("enable_state")
        enabled = None if state is None else state != plan.enable_off
        if state is None:
            state = get("host_heartbeat_state")
        counter = values.get(plan.frame.counter) if plan.frame.counter else None
        return HostCommand(plan.kind, plan.wheel, speed, steering, mode, enabled, state, counter)

    def decode_setpoint(self, msg: can.Message) -> tuple[int, float | None, float | None]:
        """(wheel_index, speed_rad_s, steering_rad or None) of a setpoint frame; speed is None only for a
        separate steering setpoint frame."""
        cmd = self.decode_command(msg)
        if cmd.kind is not CommandKind.SETPOINT:
            raise FrameError(FrameError.UNSUPPORTED, f"{CanId(msg.arbitration_id, msg.is_extended_id)}: "
                             f"{cmd.kind.name} is not a setpoint", arbitration_id=msg.arbitration_id,
                             is_extended_id=msg.is_extended_id)
        return cmd.wheel, cmd.speed_rad_s, cmd.steering_rad

    def encode_feedback(self, wheel_index: int, position_rad: float, velocity_rad_s: float, *,
                        status: int = 0, counter: int = 0, timestamp: float = 0.0) -> list[can.Message]:
        """Encoder frame(s) as the drive sends them: wheel angle [rad, continuous] → motor ticks wrapped to
        the counter width (or motor rev), wheel speed [rad/s] → motor units; ``status`` FeedbackStatus."""
        plan = self._plans[wheel_index]
        out = []
        for rx in plan.rx:
            if rx.kind is not FeedbackKind.ENCODER:
                continue
            values = _flag_values(rx, status)
            if (role := rx.roles.get("position")) is not None:
                values[role.signal] = (plan.counter.from_rad(position_rad) if plan.counter is not None
                                       else position_rad / role.factor)
            if (role := rx.roles.get("velocity")) is not None:
                values[role.signal] = velocity_rad_s / role.factor
            out.append(rx.frame.encode(values, counter, timestamp))
        return out

    def encode_steering_feedback(self, wheel_index: int, steering_rad: float,
                                 steering_rate_rad_s: float = 0.0, *, status: int = 0, counter: int = 0,
                                 timestamp: float = 0.0) -> list[can.Message]:
        """Steering frame of a steering wheel: heading [rad], heading rate [rad/s]."""
        plan = self._plans[wheel_index]
        out = []
        for rx in plan.rx:
            if rx.kind is not FeedbackKind.STEERING:
                continue
            values = _flag_values(rx, status)
            values[rx.roles["steering_angle"].signal] = steering_rad / rx.roles["steering_angle"].factor
            if (role := rx.roles.get("steering_rate")) is not None:
                values[role.signal] = steering_rate_rad_s / role.factor
            out.append(rx.frame.encode(values, counter, timestamp))
        if not out:
            raise plan.setpoint.error(FrameError.UNSUPPORTED,
                                      f"wheel {self.wheels[wheel_index].name!r} has no steering feedback")
        return out

    def encode_drive_heartbeat(self, wheel_index: int, state: int | str, *, error_code: int = 0,
                               status: int = 0, counter: int = 0,
                               timestamp: float = 0.0) -> list[can.Message]:
        """Drive heartbeat frame ([] if the profile has none: VESC); ``state`` number or VAL_ name."""
        out = []
        for rx in self._plans[wheel_index].rx:
            if rx.kind is not FeedbackKind.HEARTBEAT:
                continue
            values = _flag_values(rx, status)
            if (role := rx.roles.get("heartbeat_state")) is not None:
                values[role.signal] = _state_value(rx.frame, role.signal, state)
            if (role := rx.roles.get("heartbeat_error")) is not None:
                values[role.signal] = error_code
            out.append(rx.frame.encode(values, counter, timestamp))
        return out


def _filters(ids: tuple[CanId, ...]) -> list[dict[str, Any]]:
    return [{"can_id": c.arbitration_id, "can_mask": EXT_MASK if c.is_extended_id else STD_MASK,
             "extended": c.is_extended_id} for c in ids]


def _flag_values(rx: _RxPlan, status: int) -> dict[str, float]:
    return {signal: 1 if status & bit else 0 for signal, bit in rx.flags}


def _state_value(frame: _Frame, signal: str, state: int | str) -> int:
    if isinstance(state, str):
        choices = frame.message.get_signal_by_name(signal).choices or {}
        for number, name in choices.items():
            if str(name) == state:
                return number
        raise frame.error(FrameError.RANGE, f"{state!r} is not a value of signal '{signal}'", signal)
    return state


# --------------------------------------------------------------------------------------------------------
# the hot path: one closure per rx message
# --------------------------------------------------------------------------------------------------------


def _rx_layout(plan: _RxPlan, key: int, wheel: int, enabled_state: int | None,
               counter: CounterSpec | None) -> RxLayout:
    frame = plan.frame
    names = frame.decoder.names

    def index(role_key: str) -> tuple[int, float]:
        role = plan.roles.get(role_key)
        return (-1, 0.0) if role is None else (names.index(role.signal), role.factor)

    i_pos, k_pos = index("position")
    i_vel, k_vel = index("velocity")
    i_ang, k_ang = index("steering_angle")
    i_rate, k_rate = index("steering_rate")
    return RxLayout(key, plan.source, wheel, plan.kind, frame.message.length, frame.crc, frame.decoder.unpack,
                    frame.error, i_pos, k_pos, i_vel, k_vel, i_ang, k_ang, i_rate, k_rate,
                    index("heartbeat_state")[0], index("heartbeat_error")[0], enabled_state,
                    names.index(frame.counter) if frame.counter else -1,
                    tuple((names.index(signal), bit) for signal, bit in plan.flags),
                    counter if i_pos >= 0 else None)


def _rx_handler(lay: RxLayout) -> Callable[[bytes, float], Feedback]:
    unpack, length, crc, error = lay.unpack, lay.length, lay.crc, lay.error
    wheel, kind, source, enabled_state = lay.wheel, lay.kind, lay.source, lay.enabled_state
    i_pos, k_pos, i_vel, k_vel = lay.position, lay.position_factor, lay.velocity, lay.velocity_factor
    i_ang, k_ang = lay.steering_angle, lay.steering_angle_factor
    i_rate, k_rate = lay.steering_rate, lay.steering_rate_factor
    i_state, i_err, i_cnt, flags = lay.state, lay.error_code, lay.counter, lay.flags
    spec = lay.counter_spec
    counting = spec is not None
    new = tuple.__new__

    def handle(data: bytes, timestamp: float) -> Feedback:
        if len(data) != length:
            raise error(FrameError.BAD_DLC, f"expected {length} data bytes, got {len(data)}")
        if crc is not None and crc(data) != data[-1]:
            raise error(FrameError.CRC, f"CRC 0x{data[-1]:02X} != computed 0x{crc(data):02X}")
        try:
            v = unpack(data)
        except RangeViolation as e:
            raise error(FrameError.RANGE, str(e), e.name) from None
        pos = raw = vel = ang = rate = state = err = cnt = None
        if i_pos >= 0:
            pos = v[i_pos] * k_pos
            if counting:
                raw = v[i_pos]
        if i_vel >= 0:
            vel = v[i_vel] * k_vel
        if i_ang >= 0:
            ang = v[i_ang] * k_ang
        if i_rate >= 0:
            rate = v[i_rate] * k_rate
        status = 0
        for i, bit in flags:
            if v[i]:
                status |= bit
        if i_state >= 0:
            state = v[i_state]
            if state == enabled_state:
                status |= 1
        if i_err >= 0:
            err = v[i_err]
            if err:
                status |= 2
        if i_cnt >= 0:
            cnt = v[i_cnt]
        return new(Feedback, (wheel, kind, source, timestamp, pos, vel, raw, spec, ang, rate, status, state,
                              err, cnt))

    return handle


# --------------------------------------------------------------------------------------------------------
# compile
# --------------------------------------------------------------------------------------------------------

_FLAG_BITS = {"flag_enabled": FeedbackStatus.ENABLED, "flag_fault": FeedbackStatus.FAULT,
              "flag_overcurrent": FeedbackStatus.OVERCURRENT,
              "flag_encoder_error": FeedbackStatus.ENCODER_ERROR}
_RX_SIGNAL_KEYS = ("position", "velocity", "steering_angle", "steering_rate", "heartbeat_state",
                   "heartbeat_error")
_CHECKED = ("position", "velocity", "steering_angle", "steering_rate", "heartbeat_state")
_CMD_SIGNAL_KEYS = ("setpoint_velocity", "setpoint_steering", "setpoint_mode", "enable_state",
                    "host_heartbeat_state")


def compile_protocol(spec: ProtocolSpec, *, source: str = "protocol") -> Protocol:
    """Load the DBC once (cantools, strict) and resolve every wheel's messages and signals.

    ``source`` prefixes ConfigError paths, e.g. ``protocol.wheels[1].messages.velocity: signal 'Vel' not in
    message 'MY_ENC' (dbc/x.dbc)``."""
    path = P.dbc_path(spec)
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as e:  # cantools raises many types (OSError, ParseError, UnsupportedDatabaseFormat...)
        raise ConfigError(f"cannot load DBC {str(path)!r}: {e}", path=f"{source}.dbc") from None
    return _Compiler(spec, db, path, source).run()


class _Compiler:
    def __init__(self, spec: ProtocolSpec, db: Any, path: Path, source: str) -> None:
        self.spec, self.db, self.path, self.source = spec, db, path, source
        self.frames: dict[str, _Frame] = {}
        self.rx_owner: dict[int, str] = {}
        self.tx_owner: dict[str, tuple[str, str]] = {}  # message -> (wheel path, key)
        self.rx_plans: list[_RxPlan] = []
        self.rx_meta: list[RxMessage] = []
        self.handlers: dict[int, Callable[[bytes, float], Feedback]] = {}
        self.layouts: list[RxLayout] = []
        self.commands: dict[str, dict[str, Any]] = {}  # message -> command plan parts
        self.estop: dict[str, _Frame] = {}
        self.host_hb: dict[str, tuple[_Frame, str | None]] = {}

    # ---- helpers -------------------------------------------------------------------------------------

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(message, path=f"{self.source}.{path}")

    def frame(self, message: Message, checked: set[str], counter: Any, crc: Any) -> _Frame:
        """The compiled frame of ``message`` (built once; shared broadcast frames are reused)."""
        if message.name in self.frames:
            return self.frames[message.name]
        cid = CanId(message.frame_id, bool(message.is_extended_frame))
        base = {s.name: _start_value(s) for s in message.signals}
        crc_fn = None
        if crc is not None:
            prefix = message.frame_id.to_bytes(4 if cid.is_extended_id else 2, "little")
            crc_fn = make_crc8_sae_j1850(prefix, message.length - 1)
        frame = _Frame(message, cid, MappingProxyType(base), None if counter is None else counter.name,
                       None if counter is None else 1 << counter.length, crc_fn,
                       compile_decoder(message, checked=checked),
                       frozenset(s.name for s in message.signals if s.is_float and s.length == 32))
        self.frames[message.name] = frame
        return frame

    # ---- main ----------------------------------------------------------------------------------------

    def run(self) -> Protocol:
        wheels, plans = [], []
        for i in range(len(self.spec.wheels)):
            info, plan = self.wheel(i)
            wheels.append(info)
            plans.append(plan)
        commands = {}
        for name, parts in self.commands.items():
            frame = self.frames[name]
            commands[frame.can_id.key] = _CmdPlan(frame, parts["kind"], parts["wheel"],
                                                  MappingProxyType(parts["roles"]), parts.get("mode_steer"),
                                                  parts.get("enable_off"))
        tx_ids = tuple(sorted({p.frame.can_id for p in commands.values()}))
        return Protocol(self.spec.profile, str(self.path), self.db, tuple(wheels), tuple(self.rx_meta),
                        tx_ids, self.handlers, tuple(plans), tuple(self.estop.values()),
                        tuple(self.host_hb.values()), commands, tuple(self.layouts))

    def wheel(self, i: int) -> tuple[WheelProtocol, _WheelPlan]:
        spec, link = self.spec, self.spec.wheels[i]
        wpath = f"wheels[{i}]"
        user = dict(link.messages or {})
        merged = spec.wheel_messages(i)
        dbc = str(self.path)

        def where(key: str) -> str:
            return f"{wpath}.messages.{key}"

        def origin(key: str) -> str:
            return "" if key in user else f", default of profile {spec.profile!r}"

        if not link.steering:
            for key in P.STEERING_KEYS:
                if key in user:
                    raise self.fail(where(key), "steering messages mapped but the wheel has steering: false")
                merged.pop(key, None)

        msgs: dict[str, Message] = {}
        for key in P.RX_MESSAGE_KEYS + P.TX_MESSAGE_KEYS:
            if key in merged:
                try:
                    msgs[key] = self.db.get_message_by_name(merged[key])
                except KeyError:
                    raise self.fail(where(key),
                                    f"message {merged[key]!r} not in {dbc}{origin(key)}") from None
        sigs: dict[str, tuple[Message, Any]] = {}
        for key, homes in P.SIGNAL_HOME.items():
            if key not in merged:
                continue
            home = next((h for h in homes if h in msgs), None)
            if home is None:
                raise self.fail(where(key), f"needs messages.{homes[-1]} (the message it lives in)")
            msg = msgs[home]
            sig = _signal(msg, merged[key])
            if sig is None:
                raise self.fail(where(key),
                                f"signal {merged[key]!r} not in message {msg.name!r} ({dbc}{origin(key)})")
            if sig.multiplexer_ids is not None or sig.is_multiplexer:
                raise self.fail(where(key), f"signal {msg.name}.{sig.name} is multiplexed; not supported")
            sigs[key] = (msg, sig)
        distinct = list({m.name: m for m in msgs.values()}.values())
        anywhere: dict[str, dict[str, Any]] = {}
        for key in P.ANY_MESSAGE_SIGNAL_KEYS:
            if key not in merged:
                continue
            found = {m.name: s for m in distinct if (s := _signal(m, merged[key])) is not None}
            if not found:
                names = ", ".join(m.name for m in distinct)
                raise self.fail(where(key),
                                f"signal {merged[key]!r} not in any mapped message ({names}) ({dbc})")
            if key == "crc":
                for name, s in found.items():
                    m = self.db.get_message_by_name(name)
                    if s.length != 8 or s.is_signed or s.is_float or s.start // 8 != m.length - 1 or (
                            s.start % 8 != (7 if s.byte_order == "big_endian" else 0)):
                        raise self.fail(where(key),
                                        f"CRC signal {name}.{s.name} must be the unsigned last byte")
            anywhere[key] = found
        values: dict[str, int] = {}
        for key, sigkey in P.VALUE_OF.items():
            if key not in merged:
                continue
            if sigkey not in sigs:
                raise self.fail(where(key), f"needs messages.{sigkey}")
            values[key] = _choice(sigs[sigkey][1], merged[key], lambda m, k=key: self.fail(where(k), m))

        # what every wheel needs
        if "feedback" not in msgs:
            raise self.fail(where("feedback"), "missing: every wheel needs its encoder feedback message")
        if "position" not in sigs and "velocity" not in sigs:
            raise self.fail(where("velocity"), "missing: feedback needs a position or velocity signal")
        for key in ("setpoint", "setpoint_velocity"):
            if key not in merged:
                raise self.fail(where(key), "missing: every wheel needs a velocity setpoint")
        if link.steering:
            for key in ("steering_feedback", "steering_angle", "setpoint_steering"):
                if key not in merged:
                    raise self.fail(where(key), f"missing: steering wheel needs it (profile {spec.profile!r} "
                                                "has no steering frames; map them in messages)")
        mode_keys = ["setpoint_mode_velocity"] + (["setpoint_mode_steer"] if link.steering else [])
        needs = {"setpoint_mode": mode_keys,
                 "enable": ["enable_state", "enable_on", "enable_off"]}
        for key, required in needs.items():
            for r in required:
                if key in merged and r not in merged:
                    raise self.fail(where(r), f"missing: needed with messages.{key}")

        # units → factors (SI per physical DBC unit)
        sign = -1.0 if link.invert else 1.0
        counter_spec = None
        factors: dict[str, float] = {}
        for key, (msg, sig) in sigs.items():
            unit = sig.unit or ""
            label = f"signal {msg.name}.{sig.name} has unit {unit!r}"
            if key == "position" and unit in P.TICK_UNITS:
                ticks = spec.ticks_per_rev(i)
                if ticks is None:
                    raise self.fail(f"{wpath}.ticks_per_rev",
                                    f"required: {msg.name}.{sig.name} counts ticks ({dbc})")
                if sig.is_float or sig.scale != 1 or sig.offset != 0:
                    raise self.fail(where(key), f"{label} but is not a raw integer counter")
                counter_spec = CounterSpec(sig.length, sig.is_signed, ticks * link.gear_ratio, int(sign))
                factors[key] = sign * TAU / counter_spec.ticks_per_wheel_rev
            elif key in ("position", "steering_angle", "setpoint_steering"):
                if unit not in P.ANGLE_UNITS:
                    extra = " | ticks" if key == "position" else ""
                    raise self.fail(where(key), f"{label}; expected {' | '.join(P.ANGLE_UNITS)}{extra}")
                drive = key == "position"
                factors[key] = P.ANGLE_UNITS[unit] * (sign / link.gear_ratio if drive else 1.0)
            elif key in ("velocity", "steering_rate", "setpoint_velocity"):
                drive = key != "steering_rate"
                if drive and unit in P.ERPM_UNITS:
                    base = TAU / 60.0 / link.pole_pairs
                elif unit in P.RATE_UNITS:
                    base = P.RATE_UNITS[unit]
                else:
                    extra = " | ERPM" if drive else ""
                    raise self.fail(where(key), f"{label}; expected {' | '.join(P.RATE_UNITS)}{extra}")
                factors[key] = base * (sign / link.gear_ratio if drive else 1.0)
            else:
                factors[key] = 1.0

        def roles_in(msg: Message, keys: tuple[str, ...]) -> dict[str, _Role]:
            return {k: _Role(sigs[k][1].name, factors[k]) for k in keys if k in sigs and sigs[k][0] is msg}

        def extras(msg: Message) -> tuple[Any, Any]:
            return anywhere.get("counter", {}).get(msg.name), anywhere.get("crc", {}).get(msg.name)

        # rx frames
        rx_plans = []
        for msg in {msgs[k].name: msgs[k] for k in P.RX_MESSAGE_KEYS if k in msgs}.values():
            roles = roles_in(msg, _RX_SIGNAL_KEYS)
            cid = CanId(msg.frame_id, bool(msg.is_extended_frame))
            key = next(k for k in P.RX_MESSAGE_KEYS if k in msgs and msgs[k] is msg)
            if cid.key in self.rx_owner or msg.name in self.tx_owner:
                other = self.rx_owner.get(cid.key) or self.tx_owner[msg.name][0]
                raise self.fail(where(key), f"message {msg.name!r} already used by {self.source}.{other}")
            self.rx_owner[cid.key] = wpath
            flags = tuple((s.name, int(_FLAG_BITS[k])) for k in _FLAG_BITS
                          if (s := anywhere.get(k, {}).get(msg.name)) is not None)
            counter, crc = extras(msg)
            checked = {r.signal for k, r in roles.items() if k in _CHECKED}
            frame = self.frame(msg, checked, counter, crc)
            kind = (FeedbackKind.ENCODER if {"position", "velocity"} & roles.keys() else
                    FeedbackKind.STEERING if {"steering_angle", "steering_rate"} & roles.keys() else
                    FeedbackKind.HEARTBEAT)
            plan = _RxPlan(frame, kind, len(self.rx_plans), MappingProxyType(roles), flags)
            self.rx_plans.append(plan)
            rx_plans.append(plan)
            self.rx_meta.append(RxMessage(cid, msg.name, i, kind, msg.length,
                                          msg.cycle_time / 1000.0 if msg.cycle_time else None,
                                          frame.counter_modulus, frame.decoder.fast))
            layout = _rx_layout(plan, cid.key, i, values.get("heartbeat_enabled_state"),
                                counter_spec if "position" in roles else None)
            self.layouts.append(layout)
            self.handlers[cid.key] = _rx_handler(layout)

        # tx frames
        tx: dict[str, _Frame] = {}
        for key in P.TX_MESSAGE_KEYS:
            if key not in msgs:
                continue
            msg = msgs[key]
            shared = key in P.SHARED_TX_KEYS
            owner = self.tx_owner.get(msg.name)
            cid = CanId(msg.frame_id, bool(msg.is_extended_frame))
            if cid.key in self.rx_owner:
                raise self.fail(where(key), f"message {msg.name!r} is received from the drives "
                                            f"({self.source}.{self.rx_owner[cid.key]})")
            if owner is not None and owner[0] != wpath and not (shared and owner[1] == key):
                raise self.fail(where(key), f"message {msg.name!r} already used by {self.source}.{owner[0]}")
            if owner is None:
                self.tx_owner[msg.name] = (wpath, key)
            if msg.name not in tx:
                counter, crc = extras(msg)
                # the firmware side checks every signal of what it receives
                tx[msg.name] = self.frame(msg, {s.name for s in msg.signals}, counter, crc)
            parts = self.commands.setdefault(msg.name, {"kind": None, "wheel": i, "roles": {}})
            kind = {"setpoint": CommandKind.SETPOINT, "steering_setpoint": CommandKind.SETPOINT,
                    "enable": CommandKind.ENABLE, "estop": CommandKind.ESTOP,
                    "host_heartbeat": CommandKind.HOST_HEARTBEAT}[key]
            if parts["kind"] is None or kind < parts["kind"]:
                parts["kind"] = kind
            if owner is not None and owner[0] != wpath:
                parts["wheel"] = None  # a broadcast frame shared by several wheels
            parts["roles"].update(roles_in(msg, _CMD_SIGNAL_KEYS))
            if "setpoint_mode_steer" in values and key == "setpoint":
                parts["mode_steer"] = values["setpoint_mode_steer"]
            if key == "enable":
                parts["enable_off"] = values["enable_off"]
            if key == "estop":
                self.estop.setdefault(msg.name, tx[msg.name])
            if key == "host_heartbeat":
                state = sigs.get("host_heartbeat_state")
                self.host_hb.setdefault(msg.name, (tx[msg.name], None if state is None else state[1].name))

        sp = tx[msgs["setpoint"].name]
        steer_msg = sigs["setpoint_steering"][0] if "setpoint_steering" in sigs else None
        separate = steer_msg is not None and steer_msg.name != sp.message.name
        plan = _WheelPlan(
            setpoint=sp,
            velocity=_Role(sigs["setpoint_velocity"][1].name, factors["setpoint_velocity"]),
            mode=sigs["setpoint_mode"][1].name if "setpoint_mode" in sigs else None,
            mode_velocity=values.get("setpoint_mode_velocity"),
            mode_steer=values.get("setpoint_mode_steer"),
            steer_frame=tx[steer_msg.name] if separate else None,
            steer=(_Role(sigs["setpoint_steering"][1].name, factors["setpoint_steering"])
                   if steer_msg else None),
            enable=tx[msgs["enable"].name] if "enable" in msgs else None,
            enable_state=sigs["enable_state"][1].name if "enable_state" in sigs else None,
            enable_on=values.get("enable_on"),
            enable_off=values.get("enable_off"),
            rx=tuple(rx_plans),
            counter=counter_spec,
        )
        info = WheelProtocol(i, link.wheel, link.node_id, link.steering, link.gear_ratio, link.invert,
                             counter_spec, MappingProxyType(merged))
        return info, plan


def _signal(message: Message, name: str) -> Any:
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        return None


def _choice(signal: Any, name: str, fail: Callable[[str], ConfigError]) -> int:
    choices = signal.choices or {}
    for number, text in choices.items():
        if str(text) == name:
            return int(number)
    try:
        return int(name, 0)
    except ValueError:
        known = ", ".join(str(t) for t in choices.values()) or "none"
        raise fail(f"{name!r} is not a value of signal {signal.name!r} (VAL_: {known})") from None


def _start_value(signal: Any) -> float:
    """The physical value sent for an unmapped signal: GenSigStartValue, else 0, else the minimum."""
    if signal.raw_initial is not None:
        return signal.conversion.raw_to_scaled(signal.raw_initial, decode_choices=False)
    lo, hi = signal.minimum, signal.maximum
    if (lo is None or lo <= 0) and (hi is None or hi >= 0):
        return 0
    return lo if lo is not None else hi
