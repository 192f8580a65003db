"""Kinematics core (pure): frames, wheel constraints, the generic drive model and the named drives."""

from amrbridge.kinematics.drives import PRESETS, DriveType, Param, Preset
from amrbridge.kinematics.model import (
    Coupling,
    Degrees,
    DriveModel,
    ForwardResult,
    InverseResult,
    SteeringGroup,
)
from amrbridge.kinematics.wheels import (
    EPS,
    Wheel,
    WheelType,
    beta_from_heading,
    heading_from_beta,
    rolling_row,
    sliding_row,
)

__all__ = [
    "EPS",
    "PRESETS",
    "Coupling",
    "Degrees",
    "DriveModel",
    "DriveType",
    "ForwardResult",
    "InverseResult",
    "Param",
    "Preset",
    "SteeringGroup",
    "Wheel",
    "WheelType",
    "beta_from_heading",
    "heading_from_beta",
    "rolling_row",
    "sliding_row",
]
