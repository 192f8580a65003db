"""Transports: the Zenoh session side (``zenoh_config``).

Names are re-exported lazily so that importing a sibling module (e.g. a CAN transport) does not
load zenoh's native library.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = [
    "ZenohSettings",
    "build_config",
    "from_mapping",
    "init_logging",
    "loopback_config",
    "open_session",
    "parse_endpoint",
]

if TYPE_CHECKING:  # pragma: no cover
    from amrbridge.transport.zenoh_config import (
        ZenohSettings,
        build_config,
        from_mapping,
        init_logging,
        loopback_config,
        open_session,
        parse_endpoint,
    )


def __getattr__(name: str) -> Any:
    if name in __all__:
        from amrbridge.transport import zenoh_config

        return getattr(zenoh_config, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
