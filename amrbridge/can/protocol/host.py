"""The bridge's side of the protocol: decode what the drives send, encode what the host sends.

:class:`HostCodec` is a mixin of :class:`~amrbridge.can.protocol.compiled.Protocol`; it reads the tables the
compiler froze into it and never changes them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from amrbridge.can.protocol.counters import CounterChecker
from amrbridge.can.protocol.frames import can_filters, state_value
from amrbridge.can.protocol.layouts import RxLayout
from amrbridge.can.protocol.records import EXT_FLAG, CanId, Feedback, FrameError, RxMessage, WheelProtocol

if TYPE_CHECKING:
    import can

    from amrbridge.can.protocol.frames import Frame, WheelPlan

__all__ = ["HostCodec", "feedback_decoder"]


class HostCodec:
    """Bridge side: :meth:`decode` (one dict lookup + a precompiled decoder), :meth:`encode_setpoint`,
    :meth:`encode_enable`, :meth:`encode_estop`, :meth:`encode_heartbeat`, :attr:`rx_ids`, :meth:`can_filters`."""

    __slots__ = ()

    if TYPE_CHECKING:  # the tables it reads: fields of the Protocol dataclass it is mixed into
        wheels: tuple[WheelProtocol, ...]
        rx_messages: tuple[RxMessage, ...]
        _rx: Mapping[int, Callable[[bytes | bytearray, float], Feedback]]
        _plans: tuple[WheelPlan, ...]
        _estop: tuple[Frame, ...]
        _host_heartbeat: tuple[tuple[Frame, str | None], ...]

    @property
    def rx_ids(self) -> tuple[CanId, ...]:
        """Exactly the ids the bridge consumes."""
        return tuple(m.can_id for m in self.rx_messages)

    def can_filters(self) -> list[dict[str, Any]]:
        """python-can / SocketCAN kernel filters for :attr:`rx_ids` (exact id, exact frame format)."""
        return can_filters(self.rx_ids)

    def decode(self, arbitration_id: int, is_extended_id: bool, data: bytes | bytearray,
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
            mode = plan.mode_velocity if steering_rad is None else plan.mode_steer
            assert mode is not None  # the compiler requires both mode values of a mapped setpoint_mode
            values[plan.mode] = mode
        elif steering_rad is None and plan.steer is not None and plan.steer_frame is None:
            # no mode signal to say "hold": sending the default angle would turn the wheel
            raise plan.setpoint.error(FrameError.UNSUPPORTED, "this mapping has no setpoint_mode to hold "
                                      "the steering angle; pass steering_rad")
        if steering_rad is None:
            return [plan.setpoint.encode(values, counter, timestamp)]
        assert plan.steer is not None  # a wheel without steering raised above
        if plan.steer_frame is not None:
            steer = {plan.steer.signal: steering_rad / plan.steer.factor}
            return [plan.setpoint.encode(values, counter, timestamp),
                    plan.steer_frame.encode(steer, counter, timestamp)]
        values[plan.steer.signal] = steering_rad / plan.steer.factor
        return [plan.setpoint.encode(values, counter, timestamp)]

    def encode_enable(self, wheel_index: int, enabled: bool, *, counter: int = 0,
                      timestamp: float = 0.0) -> list[can.Message]:
        """Enable / disable frame of a wheel ([] if the profile has none: VESC)."""
        plan = self._plans[wheel_index]
        if plan.enable is None:
            return []
        state = plan.enable_on if enabled else plan.enable_off
        assert plan.enable_state is not None and state is not None  # the compiler requires them with enable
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
            values = {} if signal is None else {signal: state_value(frame, signal, state)}
            out.append(frame.encode(values, counter, timestamp))
        return out


def feedback_decoder(lay: RxLayout) -> Callable[[bytes | bytearray, float], Feedback]:
    """The generic decoder of one rx message: its guarded decoder (DLC, CRC, ranges), then every field it
    carries as a :class:`Feedback` (what :meth:`HostCodec.decode` returns)."""
    unpack = lay.unpack
    wheel, kind, source, enabled_state = lay.wheel, lay.kind, lay.source, lay.enabled_state
    i_pos, k_pos, i_vel, k_vel = lay.position, lay.position_factor, lay.velocity, lay.velocity_factor
    i_ang, k_ang = lay.steering_angle, lay.steering_angle_factor
    i_rate, k_rate = lay.steering_rate, lay.steering_rate_factor
    i_state, i_err, i_cnt, flags = lay.state, lay.error_code, lay.counter, lay.flags
    spec = lay.counter_spec
    counting = spec is not None
    new = tuple.__new__

    def handle(data: bytes | bytearray, timestamp: float) -> Feedback:
        v = unpack(data)  # raises FrameError: bad_dlc, crc, range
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
