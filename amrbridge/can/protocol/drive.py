"""The drives' side of the protocol (what the firmware simulator speaks): decode host commands, encode
feedback. :class:`DriveCodec` is a mixin of :class:`~amrbridge.can.protocol.compiled.Protocol`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from amrbridge.can.protocol.frames import can_filters, flag_values, state_value
from amrbridge.can.protocol.records import (
    EXT_FLAG,
    CanId,
    CommandKind,
    FeedbackKind,
    FrameError,
    HostCommand,
    WheelProtocol,
)

if TYPE_CHECKING:
    import can

    from amrbridge.can.protocol.frames import CommandPlan, Frame, WheelPlan

__all__ = ["DriveCodec"]


class DriveCodec:
    """Firmware side: :meth:`decode_command`, :meth:`decode_setpoint`, :meth:`encode_feedback`,
    :meth:`encode_steering_feedback`, :meth:`encode_drive_heartbeat`, :attr:`firmware_rx_ids`."""

    __slots__ = ()

    if TYPE_CHECKING:  # the tables it reads: fields of the Protocol dataclass it is mixed into
        wheels: tuple[WheelProtocol, ...]
        tx_ids: tuple[CanId, ...]
        _plans: tuple[WheelPlan, ...]
        _estop: tuple[Frame, ...]
        _commands: Mapping[int, CommandPlan]

    @property
    def firmware_rx_ids(self) -> tuple[CanId, ...]:
        """The ids the drive firmware consumes (= the bridge's tx ids)."""
        return self.tx_ids

    def firmware_can_filters(self) -> list[dict[str, Any]]:
        return can_filters(self.tx_ids)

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
        assert cmd.wheel is not None  # the compiler lets no two wheels share a setpoint frame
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
            values = flag_values(rx, status)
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
            values = flag_values(rx, status)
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
            values = flag_values(rx, status)
            if (role := rx.roles.get("heartbeat_state")) is not None:
                values[role.signal] = state_value(rx.frame, role.signal, state)
            if (role := rx.roles.get("heartbeat_error")) is not None:
                values[role.signal] = error_code
            out.append(rx.frame.encode(values, counter, timestamp))
        return out
