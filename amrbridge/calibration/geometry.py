"""The geometry parameters of a robot's drive, and the drive model for any values of them.

Which numbers are "the geometry" follows the drive type (:data:`~amrbridge.kinematics.drives.PRESETS`):

* a preset: its length parameters (``wheel_separation``, ``wheelbase``, ``track_width``, ``wheel_distance``,
  …) and, instead of the common ``wheel_radius``, the radius of every measured wheel (``radius[left]``);
* a generic drive: each measured wheel's ``radius`` and each wheel's mounting distance ``l`` (``l[w1]``;
  not for a wheel at the centre, l = 0).

A model for new values is built by the configuration loader itself from the robot's ``drive:`` section with
those values written in (presets take per-wheel radii as ``wheels: [{name, radius}]`` overrides), so the
calibrated model is exactly what the daemon will build from the YAML :meth:`Geometry.drive_section` prints.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from amrbridge.kinematics.drives import PRESETS, DriveType
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType

if TYPE_CHECKING:
    import numpy as np

__all__ = ["Geometry", "Parameter"]

_PASSIVE = (WheelType.CASTOR, WheelType.SPHERICAL)


@dataclass(frozen=True)
class Parameter:
    """One geometry parameter: ``name`` as reported (``wheel_separation``, ``radius[left]``), its YAML
    ``key`` (a ``drive.*`` key, or a wheel field), ``wheel`` (None for a drive key), value [m]."""

    name: str
    key: str
    wheel: str | None
    value: float


class Geometry:
    """The geometry parameters of ``config``'s drive (a :class:`~amrbridge.config.Config`)."""

    def __init__(self, config: Any) -> None:
        drive = config.drive
        self.type: DriveType = drive.type
        self._raw = _plain(config.raw.get("drive", {})) if config.raw else _default_raw(drive)
        params: list[Parameter] = []
        model = drive.model
        if self.type is not DriveType.GENERIC:
            for p in PRESETS[self.type].params:
                if p.rule == "gt0" and p.name != "wheel_radius":
                    params.append(Parameter(p.name, p.name, None, float(drive.params[p.name])))
        for w in model.wheels:
            if w.measured and w.type not in _PASSIVE:
                params.append(Parameter(f"radius[{w.name}]", "radius", w.name, float(w.radius)))
        if self.type is DriveType.GENERIC:
            for w in model.wheels:
                if w.l > 0:
                    params.append(Parameter(f"l[{w.name}]", "l", w.name, float(w.l)))
        self.parameters: tuple[Parameter, ...] = tuple(params)
        self.model = model

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def values(self) -> tuple[float, ...]:
        return tuple(p.value for p in self.parameters)

    def drive_section(self, values: Sequence[float] | np.ndarray) -> dict[str, Any]:
        """The robot's ``drive:`` mapping with ``values`` (in :attr:`names` order) written in."""
        if len(values) != len(self.parameters):
            raise ValueError(f"expected {len(self.parameters)} values ({', '.join(self.names)}), got {len(values)}")
        m = copy.deepcopy(self._raw)
        for p, v in zip(self.parameters, values, strict=True):
            v = float(v)
            if p.wheel is None:
                m[p.key] = v
                continue
            wheels = m.setdefault("wheels", [])
            entry = next((w for w in wheels if isinstance(w, dict) and w.get("name") == p.wheel), None)
            if entry is None:
                entry = {"name": p.wheel}
                wheels.append(entry)
            entry[p.key] = v
        return m

    def build(self, values: Sequence[float] | np.ndarray) -> DriveModel:
        """The drive model for ``values``, built by the configuration loader from :meth:`drive_section`.

        Raises:
            ConfigError: the values make no valid drive (e.g. a radius <= 0).
        """
        import yaml

        from amrbridge.config import load_config_text

        text = yaml.safe_dump({"drive": self.drive_section(values)}, sort_keys=False)
        return load_config_text(text, source="<calibration>").drive.model


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def _default_raw(drive: Any) -> dict[str, Any]:
    """A ``drive:`` mapping for a config built without YAML (tests): the type and preset parameters."""
    return {"type": drive.type.value, **{k: float(v) for k, v in drive.params.items()},
            "odometry": {"integration": drive.odometry.integration.value}}
