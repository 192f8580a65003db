"""The robot YAML's ``protocol:`` section → :class:`~amrbridge.can.protocol.ProtocolSpec`.

::

    protocol:
      profile: amr_drive          # amr_drive | odrive | vesc | cia402 | custom
      dbc: null                   # required for custom; a relative path is relative to the YAML file
      wheels:                     # every drive wheel, by name (default: node ids 1..n in wheel order)
        left:  {node_id: 1, gear_ratio: 1.0, invert: false, ticks_per_rev: 4096}
        right: {node_id: 2, invert: true}

    protocol:                     # CiA 402 drives (CANopen): the DBC is generated from each drive's EDS/DCF
      profile: cia402
      host_node_id: 127           # the bridge's own node id: its heartbeat, which the drives watch
      wheels:
        left:  {node_id: 1, ticks_per_rev: 4096, gear_ratio: 10, mode: pv, eds: vendor.eds, velocity_factor: 60}
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from amrbridge.can.protocol import ProtocolSpec, WheelLink
from amrbridge.errors import ConfigError
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType

PROFILES = ("amr_drive", "odrive", "vesc", "cia402", "custom")
_KEYS = {"profile", "dbc", "wheels", "host_node_id"}
_LINK_KEYS = {"node_id": int, "gear_ratio": float, "invert": bool, "steering": bool, "ticks_per_rev": int,
              "pole_pairs": int, "messages": dict, "eds": str, "mode": str, "velocity_factor": float}
#: Encoder resolution assumed when the mapping gives none (ticks per motor revolution; × gear ratio per wheel rev).
DEFAULT_TICKS_PER_REV = 4096


def _check(value: Any, kind: type, path: str) -> Any:
    ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not ok:
        raise ConfigError(f"expected {kind.__name__}, got {value!r}", path=path)
    return value


def protocol_spec_from_mapping(m: Mapping[str, Any] | None, model: DriveModel, *,
                               base_dir: Path | None = None) -> ProtocolSpec:
    """Validate the ``protocol:`` mapping against the drive's wheels. Raises ConfigError with the path."""
    m = {} if m is None else m
    if not isinstance(m, Mapping):
        raise ConfigError(f"expected a mapping, got {m!r}", path="protocol")
    for key in m:
        if key not in _KEYS:
            raise ConfigError(f"unknown key '{key}' (expected one of: {', '.join(sorted(_KEYS))})",
                              path=f"protocol.{key}")
    profile = m.get("profile", "amr_drive")
    if profile not in PROFILES:
        raise ConfigError(f"expected one of {' | '.join(PROFILES)}, got {profile!r}", path="protocol.profile")
    dbc = m.get("dbc")
    if dbc is not None:
        dbc = str(_check(dbc, str, "protocol.dbc"))
        if base_dir is not None and not Path(dbc).is_absolute():
            dbc = str(base_dir / dbc)
    elif profile == "custom":
        raise ConfigError("required for profile custom", path="protocol.dbc")
    steerable = {w.name for w in model.wheels if w.type is WheelType.STEERABLE}
    wheels_m = m.get("wheels")
    if wheels_m is None:
        if profile == "custom":
            raise ConfigError("required for profile custom: message and signal names per wheel",
                              path="protocol.wheels")
        wheels_m = {w.name: {"node_id": i + (0 if profile == "odrive" else 1)}
                    for i, w in enumerate(model.wheels)}
    if not isinstance(wheels_m, Mapping):
        raise ConfigError("expected a mapping of wheel name → link", path="protocol.wheels")
    names = set(model.wheel_names)
    for name in wheels_m:
        if name not in names:
            raise ConfigError(f"no wheel '{name}' in the drive (wheels: {', '.join(model.wheel_names)})",
                              path=f"protocol.wheels.{name}")
    missing = [n for n in model.wheel_names if n not in wheels_m]
    if missing:
        raise ConfigError(f"every drive wheel needs a CAN mapping; missing: {', '.join(missing)}",
                          path="protocol.wheels")
    links = []
    node_ids: dict[int, str] = {}
    for name in model.wheel_names:  # the drive's wheel order is the protocol's wheel index
        path = f"protocol.wheels.{name}"
        lm = wheels_m[name] or {}
        if not isinstance(lm, Mapping):
            raise ConfigError(f"expected a mapping, got {lm!r}", path=path)
        kw: dict[str, Any] = {}
        for key, value in lm.items():
            if key not in _LINK_KEYS:
                raise ConfigError(f"unknown key '{key}' (expected one of: {', '.join(sorted(_LINK_KEYS))})",
                                  path=f"{path}.{key}")
            kw[key] = _check(value, _LINK_KEYS[key], f"{path}.{key}")
        if profile != "custom" and "node_id" not in kw:
            raise ConfigError(f"required for profile {profile}", path=f"{path}.node_id")
        if "node_id" in kw:
            if kw["node_id"] in node_ids:
                raise ConfigError(f"node id {kw['node_id']} is already used by wheel '{node_ids[kw['node_id']]}'",
                                  path=f"{path}.node_id")
            node_ids[kw["node_id"]] = name
        if "gear_ratio" in kw and kw["gear_ratio"] <= 0:
            raise ConfigError(f"must be > 0, got {kw['gear_ratio']}", path=f"{path}.gear_ratio")
        kw.setdefault("steering", name in steerable)
        if kw["steering"] and name not in steerable:
            raise ConfigError(f"wheel '{name}' is not steerable in the drive", path=f"{path}.steering")
        if profile == "amr_drive":
            kw.setdefault("ticks_per_rev", DEFAULT_TICKS_PER_REV)
        if profile == "cia402":
            if "ticks_per_rev" not in kw:
                raise ConfigError("required for profile cia402: encoder counts per motor revolution",
                                  path=f"{path}.ticks_per_rev")
            if "eds" in kw and base_dir is not None and not Path(kw["eds"]).is_absolute():
                kw["eds"] = str(base_dir / kw["eds"])
        try:
            links.append(WheelLink(wheel=name, **kw))
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc), path=path) from None
    host = m.get("host_node_id")
    if host is None and profile == "cia402":
        from amrbridge.can.cia402.od import DEFAULT_HOST_NODE_ID  # no canopen import: od.py loads it lazily

        host = DEFAULT_HOST_NODE_ID
    try:
        spec = ProtocolSpec(profile=profile, dbc=dbc, wheels=tuple(links), host_node_id=host)
    except ConfigError as exc:
        if exc.path:
            raise ConfigError(exc.reason, path=_named_path(exc.path, model)) from None
        raise ConfigError(str(exc), path="protocol") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc), path="protocol") from None
    if profile == "cia402":  # the EDS/DCF of every drive, now, so the error names the YAML line
        from amrbridge.can.cia402.od import check_spec

        check_spec(spec, {i: f"protocol.wheels.{name}" for i, name in enumerate(model.wheel_names)})
    return spec


def _named_path(path: str, model: DriveModel) -> str:
    """``wheels[1].eds`` → ``protocol.wheels.right.eds`` (the YAML maps wheels by name)."""
    if path.startswith("wheels[") and "]" in path:
        i, rest = path[len("wheels["):].split("]", 1)
        if i.isdigit() and int(i) < model.n_wheels:
            return f"protocol.wheels.{model.wheel_names[int(i)]}{rest}"
    return f"protocol.{path}"
