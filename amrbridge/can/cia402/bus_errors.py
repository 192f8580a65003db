"""SocketCAN error frames (linux/can/error.h) → the controller's bus state, counted. Pure.

An error frame's id carries the error class bits, data[1] the controller status with ``CAN_ERR_CRTL``::

    class  0x004 CRTL      data[1]: 0x04 RX warning, 0x08 TX warning, 0x10 RX passive, 0x20 TX passive,
                                    0x40 back to error active
           0x040 BUSOFF    the controller is bus-off: it sends nothing until it is restarted
           0x100 RESTARTED the controller was restarted (``ip link set canX type can restart[-ms]``)

Nothing here is CiA 402 specific; it lives with the profile because the profile is what asked for it (the
bridge counts error frames for every profile, the cia402 master also tells the bus state).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

__all__ = ["BusState", "BusStateCounter"]

CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100
CTRL_WARNING, CTRL_PASSIVE, CTRL_ACTIVE = 0x04 | 0x08, 0x10 | 0x20, 0x40


class BusState(Enum):
    ERROR_ACTIVE = "error active"
    WARNING = "warning"  # an error counter above 96
    ERROR_PASSIVE = "error passive"  # above 127: the controller may no longer flag errors
    BUS_OFF = "bus-off"  # above 255: the controller is off the bus


@dataclass
class BusStateCounter:
    """Feed it every error frame (:meth:`on_error_frame`); it counts each kind of event and keeps the state."""

    state: BusState = BusState.ERROR_ACTIVE
    error_frames: int = 0
    warning: int = 0
    error_passive: int = 0
    bus_off: int = 0
    restarted: int = 0
    last: str | None = None

    def on_error_frame(self, arbitration_id: int, data: bytes) -> bool:
        """One error frame; True when it reports bus-off (the bus must be recovered)."""
        self.error_frames += 1
        status = data[1] if len(data) > 1 else 0
        events = []
        if arbitration_id & CAN_ERR_BUSOFF:
            self.bus_off += 1
            self.state = BusState.BUS_OFF
            events.append("bus-off")
        if arbitration_id & CAN_ERR_RESTARTED:
            self.restarted += 1
            self.state = BusState.ERROR_ACTIVE
            events.append("controller restarted")
        if arbitration_id & CAN_ERR_CRTL:
            if status & CTRL_PASSIVE:
                self.error_passive += 1
                self.state = BusState.ERROR_PASSIVE
                events.append("error passive")
            elif status & CTRL_WARNING:
                self.warning += 1
                if self.state is not BusState.ERROR_PASSIVE:
                    self.state = BusState.WARNING
                events.append("error warning")
            if status & CTRL_ACTIVE:
                self.state = BusState.ERROR_ACTIVE
                events.append("back to error active")
        if events:
            self.last = ", ".join(events)
        return bool(arbitration_id & CAN_ERR_BUSOFF)

    def recovered(self) -> None:
        """The bus was reopened: the controller starts error active."""
        self.state = BusState.ERROR_ACTIVE

    def as_dict(self) -> dict[str, Any]:
        return {"state": self.state.value, "error_frames": self.error_frames, "warning": self.warning,
                "error_passive": self.error_passive, "bus_off": self.bus_off, "restarted": self.restarted,
                "last": self.last}
