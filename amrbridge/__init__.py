"""amrbridge — CAN-bus drive bridge: wheel feedback → odometry over Zenoh, velocity commands → wheel setpoints."""

from amrbridge.errors import (
    AmrBridgeError,
    ConfigError,
    LinkError,
    LinkTimeout,
    ProtocolError,
    SafetyStop,
)

__version__ = "0.1.0"

__all__ = [
    "AmrBridgeError",
    "ConfigError",
    "LinkError",
    "LinkTimeout",
    "ProtocolError",
    "SafetyStop",
    "__version__",
]
