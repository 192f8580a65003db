"""The bridge: its pure core (``service.core``) and the asyncio shell around it (``service.bridge``).

``Bridge`` is imported on first use, so that importing the core loads no asyncio, zenoh or python-can.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from amrbridge.service.status import Fault, FaultKey, Reason, State

if TYPE_CHECKING:
    from amrbridge.service.bridge import Bridge


def __getattr__(name: str) -> Any:
    if name == "Bridge":
        from amrbridge.service.bridge import Bridge

        return Bridge
    raise AttributeError(f"module 'amrbridge.service' has no attribute {name!r}")


__all__ = ["Bridge", "Fault", "FaultKey", "Reason", "State"]
