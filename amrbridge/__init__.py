"""amrbridge — CAN-bus drive bridge: wheel feedback → odometry over Zenoh, velocity commands → wheel setpoints.

::

    from amrbridge import Bridge, load_config
    async with Bridge(load_config("robot.yaml")) as bridge:
        await bridge.run()

    from amrbridge import RobotClient            # the application side, over Zenoh
    async with RobotClient("tcp/127.0.0.1:7447", robot="r1") as robot:
        await robot.command(0.2, 0.0, 0.1)
        async for pose in robot.poses(): ...
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from amrbridge.errors import (
    AmrBridgeError,
    ConfigError,
    LinkError,
    LinkTimeout,
    ProtocolError,
    SafetyStop,
)

__version__ = "0.1.0"

if TYPE_CHECKING:
    from amrbridge.client import RobotClient, Verdict
    from amrbridge.config import Config, load_config
    from amrbridge.kinematics import DriveModel, DriveType, Wheel, WheelType
    from amrbridge.service import Bridge

# Imported on first use, so that e.g. `amrbridge kinematics` does not load Zenoh.
_LAZY = {
    "Bridge": "amrbridge.service",
    "Config": "amrbridge.config",
    "RobotClient": "amrbridge.client",
    "Verdict": "amrbridge.client",
    "load_config": "amrbridge.config",
    "DriveModel": "amrbridge.kinematics",
    "DriveType": "amrbridge.kinematics",
    "Wheel": "amrbridge.kinematics",
    "WheelType": "amrbridge.kinematics",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'amrbridge' has no attribute {name!r}")


__all__ = [
    "AmrBridgeError",
    "Bridge",
    "Config",
    "ConfigError",
    "DriveModel",
    "DriveType",
    "LinkError",
    "LinkTimeout",
    "ProtocolError",
    "RobotClient",
    "SafetyStop",
    "Verdict",
    "Wheel",
    "WheelType",
    "__version__",
    "load_config",
]
