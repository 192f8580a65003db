"""The live view: the robot's pose, path, wheel speeds and status served to Foxglove (``amrbridge view``).

``LiveView`` (``view/foxglove_view.py``) needs the optional ``foxglove-sdk`` package (``pip install
amrbridge[view]``); importing this package does not load it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from amrbridge.view.foxglove_view import LiveView


def __getattr__(name: str) -> Any:
    if name == "LiveView":
        from amrbridge.view.foxglove_view import LiveView

        return LiveView
    raise AttributeError(f"module 'amrbridge.view' has no attribute {name!r}")


__all__ = ["LiveView"]
