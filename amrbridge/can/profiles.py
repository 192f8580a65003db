"""The CAN mapping of a robot: which DBC, which messages and signals carry each wheel (input side).

:class:`WheelLink` and :class:`ProtocolSpec` are what the config loader builds from the robot YAML;
:func:`amrbridge.can.protocol.compile_protocol` turns them into a :class:`~amrbridge.can.protocol.Protocol`.
A named profile ("amr_drive", "odrive", "vesc", "cia402") fills every wheel's ``messages`` from its node id; a
``messages`` mapping given with a named profile overrides single keys; "custom" needs the full mapping. The
"cia402" profile generates its DBC from each drive's EDS/DCF (``amrbridge/can/cia402/od.py``).

``messages`` keys (values are DBC names; see :data:`MESSAGE_KEYS` for the one-line meaning of each):

- messages, drive -> host: ``feedback``, ``position_feedback``, ``steering_feedback``, ``heartbeat``
- messages, host -> drive: ``setpoint``, ``steering_setpoint``, ``enable``, ``estop``, ``host_heartbeat``
- signals, each inside one of those messages (:data:`SIGNAL_HOME`): ``position``, ``velocity``,
  ``steering_angle``, ``steering_rate``, ``heartbeat_state``, ``heartbeat_error``, ``setpoint_velocity``,
  ``setpoint_steering``, ``setpoint_mode``, ``enable_state``, ``host_heartbeat_state``
- signals looked up by name in every mapped message of the wheel: ``flag_enabled``, ``flag_fault``,
  ``flag_overcurrent``, ``flag_encoder_error``, ``counter`` (rolling counter), ``crc`` (CRC-8/SAE-J1850
  over id + payload, last byte, as amr_drive defines it)
- VAL_ names (or integers) of an enum signal (:data:`VALUE_OF`): ``heartbeat_enabled_state``,
  ``setpoint_mode_velocity``, ``setpoint_mode_steer``, ``enable_on``, ``enable_off``

Units come from the DBC signal (:data:`ANGLE_UNITS`, :data:`RATE_UNITS`, :data:`TICK_UNITS`,
:data:`ERPM_UNITS`). Drive-side positions and velocities are those of the MOTOR shaft; ``gear_ratio``
(motor revolutions per wheel revolution) maps them to the wheel. Steering angles are the wheel heading.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

from amrbridge.errors import ConfigError

__all__ = [
    "ANGLE_UNITS",
    "ERPM_UNITS",
    "MESSAGE_KEYS",
    "PROFILES",
    "RATE_UNITS",
    "SIGNAL_HOME",
    "TICK_UNITS",
    "VALUE_OF",
    "Profile",
    "ProtocolSpec",
    "WheelLink",
    "dbc_path",
]

TAU = 2.0 * math.pi

MESSAGE_KEYS: Mapping[str, str] = MappingProxyType({
    # drive -> host
    "feedback": "encoder feedback message: velocity, and position unless position_feedback is set",
    "position_feedback": "message carrying the position signal when it is not feedback (VESC STATUS_5)",
    "steering_feedback": "steering feedback message (steering wheels)",
    "heartbeat": "drive heartbeat message",
    # host -> drive
    "setpoint": "velocity setpoint message",
    "steering_setpoint": "steering setpoint message when it is not setpoint",
    "enable": "message that enables / disables the drive (may be setpoint)",
    "estop": "e-stop message (may be shared by every wheel)",
    "host_heartbeat": "host heartbeat message (may be shared by every wheel)",
    # signals inside one message (SIGNAL_HOME)
    "position": "motor position: rad | deg | rev, or a tick counter (ticks, needs ticks_per_rev)",
    "velocity": "motor velocity: rad/s | deg/s | rev/s | rpm | ERPM",
    "steering_angle": "wheel heading: rad | deg | rev",
    "steering_rate": "wheel heading rate: rad/s | deg/s | rev/s | rpm",
    "heartbeat_state": "drive state enum in heartbeat",
    "heartbeat_error": "drive error code in heartbeat (non-zero = FAULT)",
    "setpoint_velocity": "motor velocity setpoint: rad/s | deg/s | rev/s | rpm | ERPM",
    "setpoint_steering": "wheel heading setpoint: rad | deg | rev",
    "setpoint_mode": "control mode enum in setpoint",
    "enable_state": "requested state enum in enable",
    "host_heartbeat_state": "host state enum in host_heartbeat",
    # signals found by name in any mapped message of the wheel
    "flag_enabled": "1-bit (non-zero) flag: power stage enabled",
    "flag_fault": "flag: drive fault",
    "flag_overcurrent": "flag: overcurrent",
    "flag_encoder_error": "flag: encoder error",
    "counter": "rolling counter signal name",
    "crc": "CRC-8/SAE-J1850 signal name (8 bits, last byte)",
    # VAL_ names (or integer literals) of enum signals (VALUE_OF)
    "heartbeat_enabled_state": "heartbeat_state value meaning 'enabled'",
    "setpoint_mode_velocity": "setpoint_mode value sent with a velocity-only setpoint",
    "setpoint_mode_steer": "setpoint_mode value sent with velocity + steering",
    "enable_on": "enable_state value that enables",
    "enable_off": "enable_state value that disables",
})

RX_MESSAGE_KEYS = ("feedback", "position_feedback", "steering_feedback", "heartbeat")
TX_MESSAGE_KEYS = ("setpoint", "steering_setpoint", "enable", "estop", "host_heartbeat")
SHARED_TX_KEYS = ("estop", "host_heartbeat")

#: signal key -> message keys it is looked up in, first mapped one wins
SIGNAL_HOME: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "position": ("position_feedback", "feedback"),
    "velocity": ("feedback",),
    "steering_angle": ("steering_feedback",),
    "steering_rate": ("steering_feedback",),
    "heartbeat_state": ("heartbeat",),
    "heartbeat_error": ("heartbeat",),
    "setpoint_velocity": ("setpoint",),
    "setpoint_steering": ("steering_setpoint", "setpoint"),
    "setpoint_mode": ("setpoint",),
    "enable_state": ("enable",),
    "host_heartbeat_state": ("host_heartbeat",),
})
ANY_MESSAGE_SIGNAL_KEYS = ("flag_enabled", "flag_fault", "flag_overcurrent", "flag_encoder_error",
                           "counter", "crc")
#: value key -> the signal key whose value table it names
VALUE_OF: Mapping[str, str] = MappingProxyType({
    "heartbeat_enabled_state": "heartbeat_state",
    "setpoint_mode_velocity": "setpoint_mode",
    "setpoint_mode_steer": "setpoint_mode",
    "enable_on": "enable_state",
    "enable_off": "enable_state",
})
STEERING_KEYS = ("steering_feedback", "steering_setpoint", "steering_angle", "steering_rate",
                 "setpoint_steering", "setpoint_mode_steer")

#: DBC unit -> SI factor (rad per unit, rad/s per unit)
ANGLE_UNITS: Mapping[str, float] = MappingProxyType({"rad": 1.0, "deg": math.pi / 180.0, "rev": TAU})
RATE_UNITS: Mapping[str, float] = MappingProxyType({"rad/s": 1.0, "deg/s": math.pi / 180.0, "rev/s": TAU,
                                                    "rpm": TAU / 60.0})
TICK_UNITS = frozenset({"ticks", "tick", "counts", "cnt"})
CIA402_MODES = ("pv", "csv")  # profile velocity (3), cyclic synchronous velocity (9)
ERPM_UNITS = frozenset({"ERPM", "erpm"})  # electrical rpm = motor rpm * pole_pairs


def _fail(path: str, message: str) -> ConfigError:
    return ConfigError(message, path=path)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclass(frozen=True)
class WheelLink:
    """One drive wheel's CAN mapping.

    - ``wheel``: wheel name from the drive config.
    - ``node_id``: drive node / ODrive node / VESC controller id for the named profiles.
    - ``gear_ratio``: motor revolutions per wheel revolution (> 0).
    - ``steering``: the wheel has steering feedback and a steering setpoint.
    - ``invert``: motor mounted mirrored; negates wheel speed and position (not steering).
    - ``pole_pairs``: VESC only, ERPM = motor rpm * pole_pairs.
    - ``ticks_per_rev``: encoder counts per MOTOR revolution, required when the position signal is a
      tick counter (amr_drive; VESC defaults to its tachometer's 6 * pole_pairs).
    - ``messages``: DBC names per key (see the module docstring); overrides the profile's defaults.
    - ``eds``, ``mode``, ``velocity_factor``: cia402 only: the drive's EDS/DCF (default: the shipped generic
      drive), ``pv`` or ``csv``, drive velocity units per motor revolution per second (default ticks_per_rev).

    Raises ConfigError with ``path`` relative to the wheel (e.g. ``gear_ratio``).
    """

    wheel: str
    node_id: int | None = None
    gear_ratio: float = 1.0
    steering: bool = False
    invert: bool = False
    pole_pairs: int = 7
    ticks_per_rev: int | None = None
    messages: Mapping[str, str] | None = field(default=None, hash=False)
    eds: str | None = None
    mode: str | None = None
    velocity_factor: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.wheel, str) or not self.wheel:
            raise _fail("wheel", f"expected a non-empty wheel name, got {self.wheel!r}")
        if self.node_id is not None and (not isinstance(self.node_id, int) or isinstance(self.node_id, bool)
                                         or not 0 <= self.node_id <= 0x1FFFFFFF):
            raise _fail("node_id", f"expected a non-negative integer node id, got {self.node_id!r}")
        if not _is_number(self.gear_ratio) or not math.isfinite(self.gear_ratio) or self.gear_ratio <= 0:
            raise _fail("gear_ratio", f"expected a finite number > 0, got {self.gear_ratio!r}")
        for name in ("steering", "invert"):
            if not isinstance(getattr(self, name), bool):
                raise _fail(name, f"expected true or false, got {getattr(self, name)!r}")
        if not isinstance(self.pole_pairs, int) or isinstance(self.pole_pairs, bool) or self.pole_pairs < 1:
            raise _fail("pole_pairs", f"expected an integer >= 1, got {self.pole_pairs!r}")
        if self.ticks_per_rev is not None and (not isinstance(self.ticks_per_rev, int)
                                               or isinstance(self.ticks_per_rev, bool)
                                               or self.ticks_per_rev < 1):
            raise _fail("ticks_per_rev", f"expected an integer >= 1, got {self.ticks_per_rev!r}")
        if self.messages is not None:
            if not isinstance(self.messages, Mapping):
                raise _fail("messages", f"expected a mapping of key -> DBC name, got {self.messages!r}")
            for key, value in self.messages.items():
                if key not in MESSAGE_KEYS:
                    raise _fail(f"messages.{key}", f"unknown key; expected one of {', '.join(MESSAGE_KEYS)}")
                if not isinstance(value, str) or not value:
                    raise _fail(f"messages.{key}", f"expected a DBC name, got {value!r}")
            object.__setattr__(self, "messages", MappingProxyType(dict(self.messages)))
        if self.eds is not None and (not isinstance(self.eds, str) or not self.eds):
            raise _fail("eds", f"expected an EDS/DCF file path, got {self.eds!r}")
        if self.mode is not None and self.mode not in CIA402_MODES:
            raise _fail("mode", f"expected one of {' | '.join(CIA402_MODES)}, got {self.mode!r}")
        if self.velocity_factor is not None and (not _is_number(self.velocity_factor)
                                                 or not math.isfinite(self.velocity_factor)
                                                 or self.velocity_factor <= 0):
            raise _fail("velocity_factor", f"expected a finite number > 0, got {self.velocity_factor!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, path: str) -> WheelLink:
        """Build from a YAML mapping; errors carry the full path (``path`` + field)."""
        return _build(cls, data, path)


@dataclass(frozen=True)
class Profile:
    """A named DBC profile: its file in ``dbc/``, its node ids and its per-node default mapping."""

    name: str
    dbc_file: str | None
    node_ids: range | None
    defaults: Callable[[int, bool], dict[str, str]] | None
    ticks_per_rev: Callable[[WheelLink], int | None] = lambda link: link.ticks_per_rev
    #: a profile whose DBC is generated from the spec (cia402: from the drives' EDS): spec → DBC path
    generate: Callable[[ProtocolSpec], Path] | None = None


def _amr_drive(n: int, steering: bool) -> dict[str, str]:
    m = {
        "feedback": f"ENC_FB_{n}", "position": "Position", "velocity": "Velocity",
        "flag_enabled": "Enabled", "flag_fault": "Fault", "flag_overcurrent": "Overcurrent",
        "flag_encoder_error": "EncoderError", "counter": "RollingCounter", "crc": "Crc",
        "heartbeat": f"DRIVE_HB_{n}", "heartbeat_state": "DriveState", "heartbeat_error": "ErrorCode",
        "heartbeat_enabled_state": "ENABLED",
        "setpoint": f"SETPOINT_{n}", "setpoint_velocity": "VelocityCmd", "setpoint_mode": "ControlMode",
        "setpoint_mode_velocity": "VELOCITY",
        "enable": f"SETPOINT_{n}", "enable_state": "ControlMode", "enable_on": "VELOCITY",
        "enable_off": "DISABLED",
        "estop": "ESTOP", "host_heartbeat": "HOST_HB", "host_heartbeat_state": "HostState",
    }
    if steering:
        m |= {"steering_feedback": f"STEER_FB_{n}", "steering_angle": "SteerAngle",
              "steering_rate": "SteerRate", "setpoint_steering": "SteerAngleCmd",
              "setpoint_mode_steer": "VELOCITY_STEER"}
    return m


def _odrive(n: int, steering: bool) -> dict[str, str]:
    ax = f"Axis{n}"
    return {
        "feedback": f"{ax}_Get_Encoder_Estimates", "position": "Pos_Estimate", "velocity": "Vel_Estimate",
        "heartbeat": f"{ax}_Heartbeat", "heartbeat_state": "Axis_State", "heartbeat_error": "Axis_Error",
        "heartbeat_enabled_state": "CLOSED_LOOP_CONTROL",
        "setpoint": f"{ax}_Set_Input_Vel", "setpoint_velocity": "Input_Vel",
        "enable": f"{ax}_Set_Axis_State", "enable_state": "Axis_Requested_State",
        "enable_on": "CLOSED_LOOP_CONTROL", "enable_off": "IDLE",
        "estop": f"{ax}_Estop",
    }


def _vesc(c: int, steering: bool) -> dict[str, str]:
    return {
        "feedback": f"STATUS_{c}", "velocity": "ERPM",
        "position_feedback": f"STATUS_5_{c}", "position": "Tachometer",
        "setpoint": f"SET_RPM_{c}", "setpoint_velocity": "ERPM",
        "estop": f"SET_CURRENT_{c}",  # 0 A: torque off, the motor coasts
    }


def _cia402(n: int, steering: bool) -> dict[str, str]:
    from amrbridge.can.cia402.od import wheel_messages  # canopen is imported only when the profile is used

    return wheel_messages(n, steering)


def _cia402_dbc(spec: ProtocolSpec) -> Path:
    from amrbridge.can.cia402.od import generated_dbc

    return generated_dbc(spec)


def _vesc_ticks(link: WheelLink) -> int:
    return link.ticks_per_rev if link.ticks_per_rev is not None else 6 * link.pole_pairs


PROFILES: Mapping[str, Profile] = MappingProxyType({
    "amr_drive": Profile("amr_drive", "amr_drive.dbc", range(1, 9), _amr_drive),
    "odrive": Profile("odrive", "odrive_cansimple.dbc", range(0, 64), _odrive),
    "vesc": Profile("vesc", "vesc.dbc", range(0, 256), _vesc, _vesc_ticks),
    "cia402": Profile("cia402", None, range(1, 128), _cia402, generate=_cia402_dbc),
    "custom": Profile("custom", None, None, None),
})

_DBC_DIRS = (Path(__file__).resolve().parents[2] / "dbc", Path(__file__).resolve().parents[1] / "data")


def dbc_path(spec: ProtocolSpec) -> Path:
    """The DBC file of ``spec``: ``spec.dbc`` if given, else the profile's file in the repo's ``dbc/``."""
    if spec.dbc is not None:
        return Path(spec.dbc)
    if PROFILES[spec.profile].generate is not None:
        return PROFILES[spec.profile].generate(spec)
    name = PROFILES[spec.profile].dbc_file
    assert name is not None
    for folder in _DBC_DIRS:
        if (folder / name).is_file():
            return folder / name
    return _DBC_DIRS[0] / name


@dataclass(frozen=True)
class ProtocolSpec:
    """The robot's CAN protocol: a profile, its DBC (required for "custom") and one link per wheel.

    Raises ConfigError with ``path`` relative to the protocol section (e.g. ``wheels[1].node_id``)."""

    profile: str
    dbc: str | None
    wheels: tuple[WheelLink, ...]
    host_node_id: int | None = None  # cia402: the host's own node id (its heartbeat, the drives' consumer)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise _fail("profile", f"unknown profile {self.profile!r}; expected one of {', '.join(PROFILES)}")
        if self.dbc is not None and (not isinstance(self.dbc, str) or not self.dbc):
            raise _fail("dbc", f"expected a DBC file path, got {self.dbc!r}")
        if self.profile == "custom" and self.dbc is None:
            raise _fail("dbc", "profile 'custom' needs a DBC file")
        if isinstance(self.wheels, list):
            object.__setattr__(self, "wheels", tuple(self.wheels))
        if not isinstance(self.wheels, tuple) or not self.wheels:
            raise _fail("wheels", "expected a non-empty list of wheel links")
        profile = PROFILES[self.profile]
        names: dict[str, int] = {}
        nodes: dict[int, int] = {}
        for i, link in enumerate(self.wheels):
            if not isinstance(link, WheelLink):
                raise _fail(f"wheels[{i}]", f"expected a WheelLink, got {type(link).__name__}")
            if link.wheel in names:
                raise _fail(f"wheels[{i}].wheel",
                            f"duplicate wheel {link.wheel!r} (also wheels[{names[link.wheel]}])")
            names[link.wheel] = i
            if profile.node_ids is None:
                if not link.messages:
                    raise _fail(f"wheels[{i}].messages", "profile 'custom' needs the message mapping")
                continue
            if link.node_id is None:
                raise _fail(f"wheels[{i}].node_id", f"profile {self.profile!r} needs a node id")
            if link.node_id not in profile.node_ids:
                ids = profile.node_ids
                raise _fail(f"wheels[{i}].node_id", f"node id {link.node_id} not in profile "
                                                     f"{self.profile!r} ({ids.start}..{ids.stop - 1})")
            if link.node_id in nodes:
                raise _fail(f"wheels[{i}].node_id",
                            f"node id {link.node_id} already used by wheels[{nodes[link.node_id]}]")
            nodes[link.node_id] = i
        for i, link in enumerate(self.wheels):
            if self.profile != "cia402":
                for key in ("eds", "mode", "velocity_factor"):
                    if getattr(link, key) is not None:
                        raise _fail(f"wheels[{i}].{key}", "only for profile 'cia402'")
        if self.host_node_id is not None:
            if self.profile != "cia402":
                raise _fail("host_node_id", "only for profile 'cia402'")
            if (not isinstance(self.host_node_id, int) or isinstance(self.host_node_id, bool)
                    or not 1 <= self.host_node_id <= 127):
                raise _fail("host_node_id", f"expected a CANopen node id 1..127, got {self.host_node_id!r}")
            if self.host_node_id in nodes:
                raise _fail("host_node_id", f"node id {self.host_node_id} is wheels[{nodes[self.host_node_id]}]'s")

    def wheel_messages(self, index: int) -> dict[str, str]:
        """The effective mapping of wheel ``index``: profile defaults, then the wheel's own keys."""
        link = self.wheels[index]
        profile = PROFILES[self.profile]
        merged: dict[str, str] = {}
        if profile.defaults is not None and link.node_id is not None:
            merged = profile.defaults(link.node_id, link.steering)
        merged.update(link.messages or {})
        return merged

    def ticks_per_rev(self, index: int) -> int | None:
        """Encoder counts per motor revolution of wheel ``index`` (mapping, or the profile's default)."""
        return PROFILES[self.profile].ticks_per_rev(self.wheels[index])

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, path: str = "protocol") -> ProtocolSpec:
        """Build from a YAML mapping (``wheels`` as a list of mappings); errors carry full paths."""
        if not isinstance(data, Mapping):
            raise _fail(path, f"expected a mapping, got {type(data).__name__}")
        wheels = data.get("wheels")
        if not isinstance(wheels, list | tuple):
            raise _fail(f"{path}.wheels", "expected a list of wheel links")
        links = tuple(WheelLink.from_mapping(w, path=f"{path}.wheels[{i}]") for i, w in enumerate(wheels))
        return _build(cls, {**data, "wheels": links}, path, defaults={"dbc": None})


def _build(cls: type, data: Mapping[str, Any], path: str, defaults: Mapping[str, Any] | None = None):
    if not isinstance(data, Mapping):
        raise _fail(path, f"expected a mapping, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            raise _fail(f"{path}.{key}", f"unknown key; expected one of {', '.join(sorted(known))}")
    try:
        return cls(**{**(defaults or {}), **data})
    except ConfigError as e:
        raise ConfigError(e.reason, path=f"{path}.{e.path}" if e.path else path) from None
    except TypeError as e:  # a required field is missing
        raise _fail(path, str(e).split(".", 1)[-1].strip()) from None
