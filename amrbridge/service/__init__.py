"""The imperative shell: the asyncio bridge service and its Zenoh key space."""

from amrbridge.service.bridge import Bridge
from amrbridge.service.status import State

__all__ = ["Bridge", "State"]
