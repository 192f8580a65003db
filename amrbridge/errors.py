"""The exception tree of amrbridge, named by the phase in which things go wrong.

::

    AmrBridgeError                      root: catch this to catch everything amrbridge raises
     ├── ConfigError (ValueError)       a YAML file, CLI flag or DBC mapping is wrong; names the path
     ├── ProtocolError (ValueError)     a CAN frame or Zenoh payload does not decode or does not fit
     ├── LinkError (OSError)            the CAN bus or the Zenoh session cannot be opened or used
     ├── LinkTimeout (TimeoutError)     feedback, heartbeat or a command did not arrive in time
     └── SafetyStop                     the safety rules refused to move the motors (with the reason)

Examples: ``drive.wheels[2].gamma: expected a number, got 'abc'`` is a ConfigError;
a 3-byte encoder frame is a ProtocolError; ``vcan0`` missing is a LinkError.
"""

from __future__ import annotations


class AmrBridgeError(Exception):
    """Root of every error amrbridge raises on purpose."""


class ConfigError(AmrBridgeError, ValueError):
    """Configuration is invalid. ``path`` is the YAML path (e.g. ``drive.wheels[2].gamma``)."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None,
                 source: str | None = None) -> None:
        self.path = path
        self.line = line
        self.source = source
        where = ""
        if source:
            where += f"{source}"
            if line is not None:
                where += f":{line}"
            where += ": "
        if path:
            where += f"{path}: "
        super().__init__(f"{where}{message}")
        self.reason = message


class ProtocolError(AmrBridgeError, ValueError):
    """A frame or payload could not be decoded or encoded."""


class LinkError(AmrBridgeError, OSError):
    """The bus or the middleware session failed."""


class LinkTimeout(AmrBridgeError, TimeoutError):
    """Something expected did not arrive before its deadline."""


class SafetyStop(AmrBridgeError):
    """The safety rules refused a command or stopped the motors; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)
