"""Frame logs for the feedback tests, made with the firmware-side encoders of the compiled protocol.

Every wheel is sampled at its own frame's stamp (frames of one cycle ``SKEW`` apart, as on the wire), so a
log is physically consistent: the wheel angle in a frame is the angle at that frame's stamp.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import can
import numpy as np

from amrbridge.can.protocol import EXT_FLAG, FrameError, Protocol
from amrbridge.feedback import FeedbackPipeline, ImplausibleFeedback, OdometryStep
from amrbridge.sim.plant import Plant, PlantParams

START = 1_700_000_000.0  # absolute log time [s], like candump writes
RATE = 100.0  # cycles per second
SKEW = 1e-4  # between the frames of one cycle [s]

Keep = Callable[[int, can.Message, float], bool]


def cycles(p: Protocol, n: int, angle: Callable[[int, float], float], speed: Callable[[int, float], float], *,
           rate: float = RATE, skew: float = SKEW, keep: Keep | None = None, steering: Sequence[float] | None = None,
           order: Callable[[int], Sequence[int]] | None = None) -> list[can.Message]:
    """``n`` cycles of every wheel's encoder frames (and steering frames for the steerable wheels of
    ``steering``, a heading per steerable wheel), wheel ``i`` at angle ``angle(i, t)`` [rad] and speed
    ``speed(i, t)`` [rad/s] at its frame's stamp t. ``keep(wheel, msg, t)`` drops frames; ``order(k)`` the
    wheel order of cycle k."""
    out: list[can.Message] = []
    steer_wheels = [w.index for w in p.wheels if w.steering]
    for k in range(n):
        t = k / rate
        j = 0
        for i in (order(k) if order else range(len(p.wheels))):
            frames = []
            if steering is not None and i in steer_wheels:
                frames += p.encode_steering_feedback(i, steering[steer_wheels.index(i)], counter=k)
            frames += p.encode_feedback(i, angle(i, t + j * skew), speed(i, t + j * skew), counter=k)
            for m in frames:
                stamp = t + j * skew
                m.timestamp = START + stamp
                if keep is None or keep(i, m, stamp):
                    out.append(m)
                j += 1
    return out


def key(m: can.Message) -> int:
    return m.arbitration_id | EXT_FLAG if m.is_extended_id else m.arbitration_id


def feed(pipe: FeedbackPipeline, msgs: list[can.Message]) -> tuple[list[OdometryStep], dict[str, int]]:
    """Every frame through ``pipe.on_frame`` (receive time = stamp); the steps and the refusals by reason."""
    steps, bad = [], {}
    for m in msgs:
        try:
            s = pipe.on_frame(key(m), bytes(m.data), m.timestamp, m.timestamp)
        except (FrameError, ImplausibleFeedback) as e:
            bad[e.reason] = bad.get(e.reason, 0) + 1
            continue
        if s is not None:
            steps.append(s)
    return steps, bad


def write_log(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as logger:  # the writer from the suffix (candump .log here)
        for m in msgs:
            logger.on_message_received(m)
    return path


def twist_at(t: float, holonomic: bool = False) -> np.ndarray:
    """A twist that keeps changing, then stops: 0.4 m/s ± 0.3 with turns for 8 s, standing still after 8.5 s."""
    fade = 1.0 if t < 8.0 else max(0.0, 1.0 - (t - 8.0) / 0.5)
    return fade * np.array([0.4 + 0.3 * math.sin(0.7 * t), 0.25 * math.cos(0.9 * t) if holonomic else 0.0,
                            0.8 * math.sin(1.3 * t + 0.5)])


def simulated_log(p: Protocol, model, seconds: float = 9.0, *, holonomic: bool = False, substeps: int = 10,
                  skew: float = SKEW, keep: Keep | None = None) -> tuple[list[can.Message], Plant]:
    """The firmware simulator's plant (first-order lag, acceleration limit) following :func:`twist_at`, its
    encoders read at each frame's own stamp (the plant is stepped between the frames of a cycle); the plant
    holds the ground truth at the end (the robot at rest). ``keep(wheel, msg, t)`` drops frames."""
    plant = Plant(model, PlantParams(time_constant=0.05, max_acceleration=20.0, setpoint_timeout=1e9,
                                     start_enabled=True))
    n, dt = model.n_wheels, 1.0 / RATE
    out: list[can.Message] = []
    for k in range(int(round(seconds * RATE)) + 1):
        t = k * dt
        for i, s in enumerate(model.inverse(twist_at(t, holonomic)).wheel_speeds):
            plant.command(i, float(s))
        for i in range(n):
            angle, speed = plant.encoder(i)
            for m in p.encode_feedback(i, angle, speed, counter=k):
                m.timestamp = START + t + i * skew
                if keep is None or keep(i, m, t):
                    out.append(m)
            if skew:
                plant.step(skew)
        for _ in range(substeps):
            plant.step((dt - n * skew) / substeps)
    return out, plant
