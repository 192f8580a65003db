"""A fake clock and a fake drive for the core tests: no bus, no thread, no sleep.

:class:`Drive` is the other end of the bus as the core sees it: it reads the core's setpoint frames (decoded
as the firmware does, ``Protocol.decode_command``) and answers with encoder, steering and heartbeat frames
from the protocol's drive-side encoders. Each wheel follows its setpoint at once (a perfect drive), unless
it is ``locked`` (it reads 0 whatever it is told). :func:`run` alternates control ticks and feedback on a
fake clock.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

from amrbridge.can.protocol import CommandKind, FrameError
from amrbridge.service.core import BridgeCore


@dataclass
class Clock:
    t: float = 100.0

    def advance(self, dt: float) -> float:
        self.t += dt
        return self.t


@dataclass
class Sent:
    """What the core put on the bus, decoded: per tick, setpoints by wheel, enables and e-stops."""

    setpoints: list[dict[int, tuple[float | None, float | None]]] = field(default_factory=list)
    enables: list[tuple[int, bool]] = field(default_factory=list)
    estops: int = 0

    def speeds(self, tick: int = -1) -> list[float]:
        sp = self.setpoints[tick]
        return [sp[i][0] for i in sorted(sp)]


class Drive:
    def __init__(self, core: BridgeCore, *, locked: set[int] = frozenset(), heartbeats: bool = True) -> None:
        self.core = core
        self.protocol = core.protocol
        n = core.model.n_wheels
        self.speed = [0.0] * n
        self.pos = [0.0] * n
        self.steer = list(core.model.default_steering())
        self.locked = set(locked)
        self.heartbeats = heartbeats
        self.counter = 0
        self.sent = Sent()

    def receive(self, frames) -> None:
        """The core's frames of one tick (or one e-stop), as the drives decode them."""
        tick: dict[int, tuple[float | None, float | None]] = {}
        for m in frames:
            cmd = self.protocol.decode_command(m)
            if cmd.kind is CommandKind.SETPOINT:
                tick[cmd.wheel] = (cmd.speed_rad_s, cmd.steering_rad)
                if cmd.speed_rad_s is not None:
                    self.speed[cmd.wheel] = 0.0 if cmd.wheel in self.locked else cmd.speed_rad_s
                if cmd.steering_rad is not None:
                    k = self.core.model.steer_indices.index(cmd.wheel)
                    self.steer[k] = cmd.steering_rad
            elif cmd.kind is CommandKind.ENABLE:
                self.sent.enables.append((cmd.wheel, bool(cmd.enabled)))
            elif cmd.kind is CommandKind.ESTOP:
                self.sent.estops += 1
                self.speed = [0.0] * len(self.speed)
        if tick:
            self.sent.setpoints.append(tick)

    def feedback(self, stamp: float, dt: float):
        """One set of feedback frames at ``stamp``, the wheels having turned for ``dt`` s."""
        p, out = self.protocol, []
        for i, s in enumerate(self.speed):
            self.pos[i] += s * dt
            out += p.encode_feedback(i, self.pos[i], s, counter=self.counter, timestamp=stamp)
        for k, i in enumerate(self.core.model.steer_indices):
            out += p.encode_steering_feedback(i, self.steer[k], counter=self.counter, timestamp=stamp)
        if self.heartbeats:
            for i in range(len(self.speed)):
                with contextlib.suppress(FrameError):  # a profile without drive heartbeats
                    out += p.encode_drive_heartbeat(i, 1, counter=self.counter, timestamp=stamp)
        self.counter += 1
        return out


def run(core: BridgeCore, drive: Drive, clock: Clock, seconds: float, *, feedback: bool = True,
        on_tick=None) -> None:
    """``seconds`` of control ticks (one period apart), each followed by one set of feedback (unless
    ``feedback`` is False); ``on_tick(core, clock)`` runs before each tick."""
    period = core.period
    for _ in range(round(seconds / period)):
        now = clock.advance(period)
        if on_tick is not None:
            on_tick(core, clock)
        drive.receive(core.tick(now))
        if feedback:
            core.on_frames(drive.feedback(now, period), now)


def started(core: BridgeCore, clock: Clock, drive: Drive) -> None:
    """Start the core and give it two sets of feedback (the first baselines, the second makes the first
    odometry step): running from here."""
    core.start(clock.t)
    core.on_frames(drive.feedback(clock.t, 0.0), clock.t)
    now = clock.advance(0.001)
    core.on_frames(drive.feedback(now, 0.001), now)
