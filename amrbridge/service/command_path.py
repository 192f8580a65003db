"""What a velocity command becomes on the bus, tick by tick: admission → the command gate → setpoint frames.

The bridge core runs one :class:`CommandPath` on every control tick; ``amrbridge frames`` runs the same
object from rest (the dry run), so the two cannot disagree. Pure: time is the ``dt`` passed in.

Rolling counters: each wheel's setpoint and enable frames share one 4-bit counter that moves by one per
frame actually built; a tick whose encoding fails builds none (the zero setpoints that replace it take
the next values), so the drive never sees a gap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from amrbridge.can.protocol import FrameError, Protocol
from amrbridge.config import Config
from amrbridge.kinematics.wheels import WheelType
from amrbridge.safety import Action, Admission, CommandGate, GateOutput, Refusal, Refused


@dataclass(frozen=True)
class PathStep:
    """One tick of the command path."""

    frames: list[Any]  # encoded frames, in send order
    output: GateOutput  # what the gate made of the command (zero after a refusal)
    refused: Refused | None  # not None: the command was dropped and zero setpoints built instead


class CommandPath:
    def __init__(self, config: Config, protocol: Protocol) -> None:
        self.model = config.drive.model
        self.protocol = protocol
        self.admission = Admission(self.model, config.safety)
        self.gate = CommandGate(self.model, config.limits, config.safety)
        n = self.model.n_wheels
        self._counter = [0] * n
        self._estop_counter = 0
        self._steerable = [i in self.model.steer_indices for i in range(n)]
        # passive wheels (castor, spherical) have no drive behind them: nothing is sent to their node
        self._driven = [w.type not in (WheelType.CASTOR, WheelType.SPHERICAL) for w in self.model.wheels]
        self.commanded: tuple[float, ...] = (0.0,) * n  # wheel speeds last built [rad/s]
        self.notes: tuple[str, ...] = ()  # the gate stages that acted on the last step

    def admit(self, twist: np.ndarray) -> Refused | None:
        """Caps and feasibility (the same tolerance the gate applies); None = admitted."""
        return self.admission.check(twist)

    def set_headings(self, headings: np.ndarray) -> None:
        """Where the steerable wheels really point (the flip rule starts from there)."""
        self.gate.headings = np.array(headings, dtype=float)

    def step(self, twist: np.ndarray, dt: float, *, flagged: tuple[Action, ...] = ()) -> PathStep:
        """One control period of ``dt`` [s] towards ``twist`` (vx, vy, wz)."""
        out = self.gate.step(twist, dt, flagged=flagged)
        self.notes = out.notes
        refused = out.refused
        if refused is None:
            frames, refused = self.encode(out.wheel_speeds, out.steering)
            if refused is None:
                return PathStep(frames, out, None)
            out = self.gate.zero()
        return PathStep(self.zero(), out, refused)

    def encode(self, speeds: np.ndarray, steering: np.ndarray) -> tuple[list[Any], Refused | None]:
        """Setpoint frames for wheel speeds [rad/s] and the steerable wheels' headings [rad], in wheel order;
        or no frames and a RANGE refusal naming the wheel whose value its DBC signal cannot carry (a stop
        rather than a clip; nothing is committed then)."""
        frames: list[Any] = []
        k = 0
        for i, wheel in enumerate(self.model.wheels):
            speed, heading = float(speeds[i]), None
            if self._steerable[i]:
                heading = float(steering[k])
                k += 1
            if not self._driven[i]:
                continue
            try:
                frames.extend(self.protocol.encode_setpoint(i, speed, heading, counter=self._counter[i]))
            except FrameError as exc:
                what = f"speed {speed:.6g} rad/s" + ("" if heading is None else f", heading {heading:.6g} rad")
                return [], Refused(Refusal.RANGE, f"wheel {wheel.name!r}: {what} cannot be encoded: {exc}")
        self._advance()
        self.commanded = tuple(float(v) for v in speeds)
        return frames, None

    def zero(self, *, estop: bool = False) -> list[Any]:
        """Zero setpoints (steering held), preceded by the e-stop frames with ``estop``; the limiters reset."""
        self.gate.reset()
        frames: list[Any] = []
        if estop:  # a rolling counter that moves, as on every other frame: a frozen host looks different
            frames.extend(self.protocol.encode_estop(counter=self._estop_counter))
            self._estop_counter = (self._estop_counter + 1) & 0xF
        for i in range(self.model.n_wheels):
            if self._driven[i]:
                frames.extend(self.protocol.encode_setpoint(i, 0.0, None, counter=self._counter[i]))
        self._advance()
        self.commanded = (0.0,) * self.model.n_wheels
        return frames

    def enable(self, on: bool) -> list[Any]:
        """Enable (ODrive closed-loop control, amr_drive velocity mode) or disable every drive."""
        frames: list[Any] = []
        for i in range(self.model.n_wheels):
            if self._driven[i]:
                frames.extend(self.protocol.encode_enable(i, on, counter=self._counter[i]))
        self._advance()
        return frames

    def _advance(self) -> None:
        self._counter = [(c + 1) & 0xF for c in self._counter]
