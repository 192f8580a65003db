"""The robot configuration: one YAML file describes a robot. ``load_config(path)`` validates all of it.

Shape (every key but ``drive.type`` and the drive's geometry has a default)::

    robot:    {name: r1}
    drive:    {type: differential, wheel_radius: 0.1, wheel_separation: 0.5,
               odometry: {integration: exact}, wheels: [...], steering_groups: [...]}
    can:      {interface: virtual, channel: amr0, fd: false, bitrate: 1000000, options: {}}
    protocol: {profile: amr_drive, dbc: null, wheels: {left: {node_id: 1, gear_ratio: 1.0}, ...}}
    zenoh:    {mode: peer, listen: [tcp/127.0.0.1:7447], connect: [], config_file: null, key_prefix: null}
    control:  {control_rate: 50, publish_rate: null, cmd_vel_timeout: 0.5, ...}
    limits:   {linear: {x: {max_velocity: 1.0, max_acceleration: 2.0, ...}}, angular: {z: {...}},
               max_wheel_speed: 40, steering: {min_angle, max_angle, max_rate}}
    safety:   {infeasible: reject, traction: {mu: 0.6}, residual: {...}, tracking: {...}}
    sim:      {time_constant: 0.05, ...}

Parameter names follow ros2_controllers where the concept is the same. Errors are ConfigError naming the
file, line and YAML path, e.g. ``robot.yaml:14: drive.wheels[2].gamma: expected a number, got 'abc'``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amrbridge import schema
from amrbridge.errors import ConfigError
from amrbridge.kinematics.drives import PRESETS, DriveType
from amrbridge.kinematics.model import Coupling, DriveModel, SteeringGroup
from amrbridge.kinematics.wheels import Wheel, WheelType, beta_from_heading
from amrbridge.odometry import Integration
from amrbridge.ros2.config import Ros2Section, load_ros2  # issue 12: the ros2 section
from amrbridge.safety.config import Limits, Safety, nan_to_none
from amrbridge.schema import spec
from amrbridge.yamldoc import YamlDoc, load_yaml, parse_yaml

DEFAULT_CONFIG = Path(__file__).parent / "data" / "default.yaml"


# ---------------------------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class RobotSection:
    name: str = spec("r1", doc="robot name; the Zenoh key prefix defaults to amr/<name>", rule="name")


@dataclass(frozen=True)
class OdometrySection:
    integration: Integration = spec(Integration.EXACT, doc="exact | rk2 | euler")


@dataclass(frozen=True)
class CanSection:
    interface: str = spec("virtual", doc="any python-can interface: socketcan, virtual, pcan, …")
    channel: str = spec("amr0", doc="bus channel, e.g. vcan0 / can0")
    fd: bool = spec(False, doc="CAN FD")
    bitrate: int = spec(1_000_000, unit="bit/s", doc="nominal bitrate (where the interface sets it)",
                        rule="gt0")
    receive_own_messages: bool = spec(False, doc="python-can receive_own_messages")
    options: dict[str, Any] = spec(factory=dict, doc="extra keyword arguments for can.Bus")


@dataclass(frozen=True)
class ControlSection:
    control_rate: float = spec(50.0, unit="Hz", doc="setpoint frames per second", rule="gt0")
    publish_rate: float | None = spec(None, unit="Hz",
                                      doc="pose publish rate; null = on every complete set of feedback",
                                      rule="gt0")
    cmd_vel_timeout: float = spec(0.5, unit="s", doc="zero setpoints when no command for this long; 0 = off",
                                  rule="ge0")
    immediate_commands: bool = spec(True, doc="act on a fresh valid cmd_vel at once (at most once between two "
                                              "control ticks) instead of at the next tick; not while a jerk "
                                              "limit is set (its second difference assumes equal steps)")
    feedback_timeout: float = spec(0.25, unit="s", doc="fault when a wheel's feedback is older", rule="gt0")
    heartbeat_rate: float = spec(10.0, unit="Hz", doc="host heartbeat frames per second", rule="gt0")
    heartbeat_timeout: float = spec(0.5, unit="s", doc="fault when the firmware heartbeat is older",
                                    rule="gt0")
    status_rate: float = spec(2.0, unit="Hz", doc="status and wheels publish rate", rule="gt0")
    max_feedback_speed: float = spec(500.0, unit="rad/s", doc="feedback faster than this is refused as "
                                                               "implausible (corrupted frames)", rule="gt0")
    frame_id: str = spec("odom", doc="nav_msgs/Odometry header.frame_id")
    child_frame_id: str = spec("base_link", doc="nav_msgs/Odometry child_frame_id")


@dataclass(frozen=True)
class SimSection:
    """The built-in drive firmware simulator (``amrbridge sim`` and the embedded default)."""

    time_constant: float = spec(0.05, unit="s", doc="first-order lag of each wheel's speed", rule="ge0")
    max_acceleration: float = spec(20.0, unit="rad/s^2", doc="wheel acceleration limit", rule="gt0")
    max_steering_rate: float = spec(4.0, unit="rad/s", doc="steering rate limit", rule="gt0")
    feedback_period: float | None = spec(None, unit="s", doc="null = the DBC's cycle time", rule="gt0")
    heartbeat_period: float = spec(0.1, unit="s", doc="drive heartbeat period", rule="gt0")
    watchdog: float | None = spec(None, unit="s", doc="setpoint timeout of the drives; null = the profile's "
                                                     "(amr_drive: 5 setpoint cycles, ODrive/VESC 0.1 s)", rule="gt0")
    slip_wheel: str | None = spec(None, doc="fault: this wheel slips (its ground speed = slip_scale × own)")
    slip_scale: float = spec(0.5, doc="fault: ground/own speed ratio of the slipping wheel; 0 = spinning in "
                                      "place", rule="ge0")
    lock_wheel: str | None = spec(None, doc="fault: this wheel is locked (encoder reads 0, it skids)")
    drop_rate: float = spec(0.0, doc="fault: probability of dropping each feedback frame", rule="unit_interval")
    stuck_encoder: str | None = spec(None, doc="fault: this wheel's encoder stops counting")
    counter_start: int | None = spec(None, doc="fault: start every encoder counter at this raw value "
                                               "(e.g. near wrap-around)")
    latency: float = spec(0.0, unit="s", doc="fault: feedback latency", rule="ge0")
    heartbeat_loss: bool = spec(False, doc="fault: the drives send no heartbeat")
    seed: int = spec(1, doc="random seed of the fault injection")


@dataclass(frozen=True)
class DriveConfig:
    type: DriveType
    params: Mapping[str, float]
    odometry: OdometrySection
    model: DriveModel


@dataclass(frozen=True)
class Config:
    """A whole robot, validated. ``protocol`` and ``zenoh`` are the CAN and middleware layers' own types."""

    robot: RobotSection
    drive: DriveConfig
    can: CanSection
    protocol: Any
    zenoh: Any
    control: ControlSection
    sim: SimSection
    limits: Limits = field(default_factory=Limits)
    safety: Safety = field(default_factory=Safety)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    source: str = "<embedded default>"
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)

    @property
    def key_prefix(self) -> str:
        return self.zenoh.key_prefix or f"amr/{self.robot.name}"

    def as_dict(self) -> dict[str, Any]:
        """The effective configuration as plain data (for ``…/config`` and ``--print-config``)."""
        d = {
            "source": self.source,
            "robot": {"name": self.robot.name},
            "drive": {"type": self.drive.type.value, **self.drive.params,
                      "odometry": {"integration": self.drive.odometry.integration.value},
                      "wheels": [_wheel_dict(w) for w in self.drive.model.wheels]},
            "can": _plain(self.can),
            "protocol": _plain(self.protocol),
            "zenoh": self.zenoh.as_dict() | {"key_prefix": self.key_prefix},
            "control": _plain(self.control),
            "limits": _plain(self.limits),
            "safety": _plain(self.safety),
            "sim": _plain(self.sim),
            "ros2": _plain(self.ros2),
        }
        return d


def _plain(obj: Any) -> Any:
    import dataclasses
    from enum import Enum

    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not f.name.startswith("_")}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list, frozenset, set)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _wheel_dict(w: Wheel) -> dict[str, Any]:
    d = {"name": w.name, "type": w.type.value, "alpha": w.alpha, "l": w.l, "radius": w.radius, "beta": w.beta}
    if w.type is WheelType.SWEDISH:
        d["gamma"] = w.gamma
    if w.type is WheelType.CASTOR:
        d["offset"] = w.offset
    d["measured"] = w.measured
    return d


# ---------------------------------------------------------------------------------------------- drive
_DRIVE_KEYS = {"type", "odometry", "wheels", "steering_groups"}
_WHEEL_KEYS = {"name", "type", "alpha", "l", "radius", "beta", "heading", "gamma", "offset", "measured", "skid"}


def _parse_wheel(doc: YamlDoc, path: str, m: Any, base: Wheel | None) -> Wheel:
    if not isinstance(m, dict):
        raise doc.error(path, f"expected a mapping, got {m!r}")
    unknown = sorted(set(m) - _WHEEL_KEYS)
    if unknown:
        raise doc.error(f"{path}.{unknown[0]}", f"unknown key '{unknown[0]}' "
                                                f"(expected one of: {', '.join(sorted(_WHEEL_KEYS))})")
    if "beta" in m and "heading" in m:
        raise doc.error(f"{path}.heading", "give beta or heading, not both")
    vals: dict[str, Any] = {}
    if base is not None:
        vals = {k: getattr(base, k) for k in ("name", "type", "alpha", "l", "radius", "beta", "gamma", "offset",
                                               "measured", "skid")}
    for key in ("alpha", "l", "radius", "beta", "heading", "gamma", "offset"):
        if key in m:
            vals[key] = schema.convert(m[key], float, doc, f"{path}.{key}")
    for key in ("measured", "skid"):
        if key in m:
            vals[key] = schema.convert(m[key], bool, doc, f"{path}.{key}")
    if "name" in m:
        vals["name"] = schema.convert(m["name"], str, doc, f"{path}.name")
    if "type" in m:
        vals["type"] = schema.convert(m["type"], WheelType, doc, f"{path}.type")
    for key in ("name", "type", "alpha", "l", "radius"):
        if key not in vals:
            raise doc.error(f"{path}.{key}", "required")
    if "heading" in vals:
        vals["beta"] = beta_from_heading(vals["alpha"], vals.pop("heading"))
    if "measured" not in vals:
        vals["measured"] = vals["type"] not in (WheelType.CASTOR, WheelType.SPHERICAL)
    try:
        return Wheel(**vals)
    except ValueError as exc:
        raise doc.error(path, str(exc)) from None


def _parse_drive(doc: YamlDoc, m: Any) -> DriveConfig:
    path = "drive"
    if not isinstance(m, dict):
        raise doc.error(path, "required: a mapping with at least 'type'")
    if "type" not in m:
        raise doc.error("drive.type", "required (" + " | ".join(t.value for t in DriveType) + ")")
    kind = schema.convert(m["type"], DriveType, doc, "drive.type")
    odometry = schema.build(OdometrySection, doc, "drive.odometry", m.get("odometry"))
    params: dict[str, float] = {}
    model: DriveModel | None = None
    if kind is not DriveType.GENERIC:
        preset = PRESETS[kind]
        names = {p.name for p in preset.params}
        unknown = sorted(set(m) - names - _DRIVE_KEYS)
        if unknown:
            raise doc.error(f"drive.{unknown[0]}", f"unknown key '{unknown[0]}' for a {kind.value} drive "
                                                   f"(expected: {', '.join(sorted(names | _DRIVE_KEYS))})")
        for p in preset.params:
            sub = f"drive.{p.name}"
            if p.name not in m:
                if p.default is None:
                    raise doc.error(sub, f"required for a {kind.value} drive ({p.unit}, {p.description})")
                params[p.name] = p.default
                continue
            why = p.check(m[p.name])
            if why:
                raise doc.error(sub, why)
            params[p.name] = m[p.name]
        try:
            model = preset.build(**params)
        except ValueError as exc:
            raise doc.error(path, str(exc)) from None
    else:
        unknown = sorted(set(m) - _DRIVE_KEYS)
        if unknown:
            raise doc.error(f"drive.{unknown[0]}", f"unknown key '{unknown[0]}' for a generic drive "
                                                   f"(expected: {', '.join(sorted(_DRIVE_KEYS))})")
        if not m.get("wheels"):
            raise doc.error("drive.wheels", "required for a generic drive: a list of wheels")
    wheels_m = m.get("wheels")
    groups: tuple[SteeringGroup, ...] = model.groups if model is not None else ()
    if wheels_m is not None:
        if not isinstance(wheels_m, list):
            raise doc.error("drive.wheels", f"expected a list, got {wheels_m!r}")
        if model is None:
            wheels = tuple(_parse_wheel(doc, f"drive.wheels[{i}]", w, None) for i, w in enumerate(wheels_m))
        else:  # override a preset's geometry wheel by wheel, matched by name
            by_name = {w.name: w for w in model.wheels}
            over: dict[str, Wheel] = {}
            for i, w in enumerate(wheels_m):
                sub = f"drive.wheels[{i}]"
                name = w.get("name") if isinstance(w, dict) else None
                if name not in by_name:
                    raise doc.error(f"{sub}.name", f"no wheel {name!r} in a {kind.value} drive "
                                                   f"(wheels: {', '.join(by_name)})")
                over[name] = _parse_wheel(doc, sub, w, by_name[name])
            wheels = tuple(over.get(w.name, w) for w in model.wheels)
    else:
        wheels = model.wheels  # type: ignore[union-attr]
    if "steering_groups" in m:
        groups = _parse_groups(doc, m["steering_groups"])
    try:
        model = DriveModel(wheels=wheels, groups=groups, name=kind.value)
    except ValueError as exc:
        raise doc.error("drive.wheels" if wheels_m is not None else path, str(exc)) from None
    return DriveConfig(type=kind, params=params, odometry=odometry, model=model)


def _parse_groups(doc: YamlDoc, m: Any) -> tuple[SteeringGroup, ...]:
    if not isinstance(m, list):
        raise doc.error("drive.steering_groups", "expected a list of {coupling, wheels}")
    out = []
    for i, g in enumerate(m):
        sub = f"drive.steering_groups[{i}]"
        if not isinstance(g, dict) or set(g) != {"coupling", "wheels"}:
            raise doc.error(sub, "expected {coupling: ackermann | parallel, wheels: [names]}")
        coupling = schema.convert(g["coupling"], Coupling, doc, f"{sub}.coupling")
        names = schema.convert(g["wheels"], tuple[str, ...], doc, f"{sub}.wheels")
        out.append(SteeringGroup(coupling, names))
    return tuple(out)


# ---------------------------------------------------------------------------------------------- protocol, zenoh
def _parse_protocol(doc: YamlDoc, m: Any, model: DriveModel) -> Any:
    from amrbridge.can.mapping import protocol_spec_from_mapping

    try:
        return protocol_spec_from_mapping(m, model, base_dir=Path(doc.source).parent
                                          if not doc.source.startswith("<") else None)
    except ConfigError as exc:
        if exc.path and exc.line is None:
            raise doc.error(exc.path, exc.reason) from None
        raise


def _parse_zenoh(doc: YamlDoc, m: Any) -> Any:
    from amrbridge.transport.zenoh_config import ZenohSettings

    base = Path(doc.source).parent if not doc.source.startswith("<") else None
    try:
        return ZenohSettings.from_mapping(m, "zenoh", base_dir=base)
    except ConfigError as exc:
        if exc.path and exc.line is None:
            raise doc.error(exc.path, exc.reason) from None
        raise


# ---------------------------------------------------------------------------------------------- entry points
_SECTIONS = ("robot", "drive", "can", "protocol", "zenoh", "control", "limits", "safety", "sim", "ros2")


def config_from_doc(doc: YamlDoc) -> Config:
    """Validate a parsed YAML document into a Config."""
    data = doc.data
    unknown = sorted(set(map(str, data)) - set(_SECTIONS))
    if unknown:
        raise doc.error(unknown[0], f"unknown section '{unknown[0]}' (expected: {', '.join(_SECTIONS)})")
    if "drive" not in data:
        raise doc.error("drive", "required")
    robot = schema.build(RobotSection, doc, "robot", data.get("robot"))
    drive = _parse_drive(doc, data["drive"])
    sim = schema.build(SimSection, doc, "sim", data.get("sim"))
    for key in ("slip_wheel", "lock_wheel", "stuck_encoder"):
        name = getattr(sim, key)
        if name is not None and name not in drive.model.wheel_names:
            raise doc.error(f"sim.{key}", f"no wheel {name!r} (wheels: {', '.join(drive.model.wheel_names)})")
    return Config(
        robot=robot,
        drive=drive,
        can=schema.build(CanSection, doc, "can", data.get("can")),
        protocol=_parse_protocol(doc, data.get("protocol"), drive.model),
        zenoh=_parse_zenoh(doc, data.get("zenoh")),
        control=schema.build(ControlSection, doc, "control", data.get("control")),
        sim=sim,
        limits=schema.build(Limits, doc, "limits", nan_to_none(data.get("limits"))),
        safety=schema.build(Safety, doc, "safety", nan_to_none(data.get("safety"))),
        ros2=load_ros2(doc, data.get("ros2")),
        source=doc.source,
        raw=data,
    )


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a robot YAML file; ``None`` loads the embedded default.

    Raises:
        ConfigError: unreadable file, invalid YAML, or any invalid value (message names file, line, path).
    """
    if path is None:
        doc = parse_yaml(DEFAULT_CONFIG.read_text(encoding="utf-8"), source="<embedded default>")
    else:
        doc = load_yaml(path)
    return config_from_doc(doc)


def load_config_text(text: str, source: str = "<string>") -> Config:
    """Validate a robot configuration given as YAML text (tests, ``…/config`` round trips)."""
    return config_from_doc(parse_yaml(text, source=source))


def reference_markdown() -> str:
    """The parameter reference (docs/configuration.md), generated from the declarations above."""
    from amrbridge.kinematics.drives import PRESETS

    out = ["# Configuration reference", "",
           "Generated from the parameter declarations (`amrbridge/config.py`, `amrbridge/safety/config.py`,",
           "`amrbridge/kinematics/drives.py`); `tests/test_docs.py` fails when this file drifts from them.", "",
           "## drive (per type)", "", "| type | parameters |", "|---|---|"]
    for kind, preset in PRESETS.items():
        params = ", ".join(f"`{p.name}` [{p.unit}]" + (f" = {p.default}" if p.default is not None else "")
                           for p in preset.params)
        out.append(f"| `{kind.value}` | {params} |")
    out += ["| `generic` | `wheels`: list of `{name, type, alpha, l, radius, beta or heading, gamma, offset, "
            "measured, skid}`, `steering_groups`: list of `{coupling: ackermann or parallel, wheels}` |", "",
            "Every drive also takes `odometry.integration` (exact, rk2, euler) and may override a preset wheel's "
            "geometry by name under `wheels`.", ""]
    from amrbridge.safety.config import Limits, Safety

    for name, cls in [("robot", RobotSection), ("can", CanSection), ("control", ControlSection),
                      ("limits", Limits), ("safety", Safety), ("sim", SimSection), ("ros2", Ros2Section)]:
        out += [f"## {name}", "", "| key | default | unit | meaning |", "|---|---|---|---|"]
        for path, default, unit, doc in schema.describe(cls, name + "."):
            out.append(f"| `{path}` | {default} | {unit} | {doc.replace('|', '/')} |")
        out.append("")
    out += ["## protocol and zenoh", "",
            "See the README: `protocol` maps every drive wheel to its CAN node (`amrbridge/can/mapping.py`), "
            "`zenoh` sets the session (`amrbridge/transport/zenoh_config.py`).", ""]
    return "\n".join(out)
