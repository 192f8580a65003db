"""The bridge's observable state: lifecycle state, counters and the last error (for ``…/status``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class State(Enum):
    STARTING = "starting"  # waiting for the first complete set of wheel feedback
    RUNNING = "running"
    FAULT = "fault"  # feedback or heartbeat lost, bus error: setpoints are zero
    ESTOP = "estop"  # latched emergency stop: zero setpoints + e-stop frames until cleared
    STOPPED = "stopped"


@dataclass
class Counters:
    frames: int = 0  # CAN frames received
    feedback: int = 0  # decoded feedback frames
    error_frames: int = 0
    bad_frames: Counter = field(default_factory=Counter)  # by FrameError reason
    poses: int = 0
    commands: int = 0  # valid cmd_vel samples
    bad_commands: Counter = field(default_factory=Counter)  # by PayloadError reason
    stale_commands: int = 0  # replaced before the loop saw them (latest wins)
    refused_commands: Counter = field(default_factory=Counter)  # by safety reason
    setpoint_frames: int = 0
    send_errors: int = 0
    estops: int = 0
    reconnects: int = 0
    slip: Counter = field(default_factory=Counter)  # times each slip check was raised

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames, "feedback": self.feedback, "error_frames": self.error_frames,
            "bad_frames": dict(self.bad_frames), "poses": self.poses, "commands": self.commands,
            "bad_commands": dict(self.bad_commands), "stale_commands": self.stale_commands,
            "refused_commands": dict(self.refused_commands), "setpoint_frames": self.setpoint_frames,
            "send_errors": self.send_errors, "estops": self.estops, "reconnects": self.reconnects,
            "slip": dict(self.slip),
        }
