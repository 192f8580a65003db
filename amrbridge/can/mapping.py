"""The robot YAML's ``protocol:`` section → :class:`~amrbridge.can.profiles.ProtocolSpec`.

::

    protocol:
      profile: amr_drive          # amr_drive | odrive | vesc | cia402 | custom
      dbc: null                   # required for custom; a relative path is relative to the YAML file,
                                  # amrbridge:NAME.dbc a DBC shipped with amrbridge
      wheels:                     # every drive wheel, by name (default: node ids 1..n in wheel order)
        left:  {node_id: 1, gear_ratio: 1.0, invert: false, ticks_per_rev: 4096}
        right: {node_id: 2, invert: true}

    protocol:                     # CiA 402 drives (CANopen): the DBC is generated from each drive's EDS/DCF
      profile: cia402
      host_node_id: 127           # the bridge's own node id: its heartbeat, which the drives watch
      wheels:
        left:  {node_id: 1, ticks_per_rev: 4096, gear_ratio: 10, mode: pv, eds: vendor.eds, velocity_factor: 60}

The keys are declared once, in :class:`ProtocolSection` and :class:`~amrbridge.can.profiles.WheelLink`;
:func:`protocol_spec` adds what depends on the drive (its wheel order, which wheels steer, default node ids).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from amrbridge import resources
from amrbridge.can.profiles import PROFILES, ProtocolSpec, WheelLink
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType
from amrbridge.schema import Checked, Invalid, between, one_of, spec

#: Encoder resolution assumed for amr_drive when the mapping gives none (ticks per motor revolution).
DEFAULT_TICKS_PER_REV = 4096


@dataclass(frozen=True)
class ProtocolSection(Checked):
    """``protocol:`` — which DBC profile the drives speak and how each wheel maps onto it."""

    profile: str = spec("amr_drive", rule=one_of(*PROFILES),
                        doc="DBC profile: amr_drive (the reference protocol), odrive (CANSimple), vesc, cia402 "
                            "(CANopen CiA 402 drives; the DBC is generated from each drive's EDS), or custom")
    dbc: str | None = spec(None, doc="DBC file; required for custom, else the profile's own; a path relative to "
                                     "the YAML file, or amrbridge:NAME.dbc for a DBC shipped with amrbridge")
    wheels: Mapping[str, WheelLink] | None = spec(
        None, doc="every drive wheel by name → its link; null = node ids 1..n (ODrive 0..n−1) in wheel order")
    host_node_id: int | None = spec(None, rule=between(1, 127),
                                    doc="cia402 only: the bridge's own CANopen node id (its heartbeat, which the "
                                        "drives watch); null = 127 for cia402")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.profile == "custom" and self.dbc is None:
            raise Invalid("required for profile custom", path="dbc")
        if self.profile == "custom" and self.wheels is None:
            raise Invalid("required for profile custom: message and signal names per wheel", path="wheels")
        if self.host_node_id is not None and self.profile != "cia402":
            raise Invalid("only for profile 'cia402'", path="host_node_id")


_INDEX = re.compile(r"^wheels\[(\d+)\]")


def protocol_spec(section: ProtocolSection, model: DriveModel, base_dir: Path | None = None) -> ProtocolSpec:
    """The protocol of this drive. Raises Invalid with a path relative to ``protocol`` (``wheels.left.node_id``).
    A relative ``dbc`` path is taken relative to ``base_dir`` (the YAML file's folder); ``amrbridge:NAME`` is
    a shipped DBC (amrbridge/resources.py)."""
    dbc = section.dbc
    if dbc is not None:
        dbc = str(Path(dbc).expanduser()) if not resources.is_shipped(dbc) else dbc
        if base_dir is not None and not resources.is_shipped(dbc) and not Path(dbc).is_absolute():
            dbc = str(Path(base_dir) / dbc)
    steerable = {w.name for w in model.wheels if w.type is WheelType.STEERABLE}
    links = section.wheels
    if links is None:
        first = 0 if section.profile == "odrive" else 1
        links = {w.name: WheelLink(w.name, node_id=i + first) for i, w in enumerate(model.wheels)}
    for name in links:
        if name not in model.wheel_names:
            raise Invalid(f"no wheel '{name}' in the drive (wheels: {', '.join(model.wheel_names)})",
                          path=f"wheels.{name}")
    missing = [n for n in model.wheel_names if n not in links]
    if missing:
        raise Invalid(f"every drive wheel needs a CAN mapping; missing: {', '.join(missing)}", path="wheels")
    ordered = []
    for name in model.wheel_names:  # the drive's wheel order is the protocol's wheel index
        link = links[name]
        if section.profile != "custom" and link.node_id is None:
            raise Invalid(f"required for profile {section.profile}", path=f"wheels.{name}.node_id")
        if link.steering and name not in steerable:
            raise Invalid(f"wheel '{name}' is not steerable in the drive", path=f"wheels.{name}.steering")
        changes: dict[str, Any] = {}
        if link.steering is None:
            changes["steering"] = name in steerable
        if section.profile == "amr_drive" and link.ticks_per_rev is None:
            changes["ticks_per_rev"] = DEFAULT_TICKS_PER_REV
        if section.profile == "cia402" and link.ticks_per_rev is None:
            raise Invalid("required for profile cia402: encoder counts per motor revolution",
                          path=f"wheels.{name}.ticks_per_rev")
        ordered.append(replace(link, **changes) if changes else link)
    host = section.host_node_id
    if host is None and section.profile == "cia402":
        from amrbridge.can.cia402.od import DEFAULT_HOST_NODE_ID  # no canopen import: od.py loads it lazily

        host = DEFAULT_HOST_NODE_ID
    try:
        spec = ProtocolSpec(profile=section.profile, dbc=dbc, wheels=tuple(ordered), host_node_id=host)
        if spec.profile == "cia402":  # every drive's EDS/DCF now, so that the error names the YAML line
            from amrbridge.can.cia402.od import check_spec

            check_spec(spec)
        return spec
    except Invalid as exc:  # ProtocolSpec names wheels by index; the YAML by name
        if section.wheels is None and exc.path and exc.path.endswith(".node_id") and (
                ids := PROFILES[section.profile].node_ids) is not None:
            raise Invalid(f"the default node ids do not fit: {len(ordered)} wheels, profile {section.profile} has "
                          f"node ids {ids.start}..{ids.stop - 1}; map the wheels in protocol.wheels",
                          path="wheels") from None
        m = _INDEX.match(exc.path or "")
        path = exc.path if m is None else f"wheels.{model.wheel_names[int(m.group(1))]}{m.string[m.end():]}"
        raise Invalid(exc.reason, path=path) from None
