"""Odometry from recorded CAN frames: the pure, reusable part of ``amrbridge replay``.

:func:`replay` feeds an iterable of :class:`can.Message` (typically a ``can.LogReader`` over a candump
``.log``, ``.asc`` or ``.blf`` file) through the bridge's own :class:`~amrbridge.feedback.FeedbackPipeline`
— the same plan, checks and step rule as live — and returns the final pose, the trajectory (one row per
odometry step) and frame counts. Time is the frames' timestamps (also as the receive time); no I/O, no clock.

Cost per frame is kept to what decoding needs: the id is looked up in a frozenset before anything else
(frames the protocol does not consume cost one set lookup), no per-frame Python object is kept, and the
trajectory goes into ``array('d')`` columns (contiguous C doubles, exposed as numpy views at the end).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from amrbridge.can.protocol.records import EXT_FLAG, FrameError
from amrbridge.feedback import FeedbackPipeline, ImplausibleFeedback
from amrbridge.kinematics.model import DriveModel
from amrbridge.odometry import Integration, Pose2D

if TYPE_CHECKING:
    import can

    from amrbridge.can.protocol.compiled import Protocol

__all__ = ["COLUMNS", "PROGRESS_EVERY", "ReplayResult", "replay"]

#: Trajectory columns, in CSV order: stamp [s], pose (x [m], y [m], theta [rad]), body twist (vx, vy [m/s], wz [rad/s]).
COLUMNS = ("t", "x", "y", "theta", "vx", "vy", "wz")
#: ``progress`` is called every this many frames (a power of two: the test is one AND per frame).
PROGRESS_EVERY = 1 << 11


@dataclass(frozen=True)
class ReplayResult:
    """What a replay produced.

    ``pose`` is the final pose (the origin if no step ran). ``t`` … ``wz`` are float64 arrays with one
    entry per odometry step (see :data:`COLUMNS`). ``frames`` counts every message read, ``used`` those
    decoded and consumed, ``ignored`` those whose id the protocol does not receive (plus error and remote
    frames), ``bad`` the frames with a consumed id that failed to decode, by ``FrameError.reason``
    (``bad_dlc``, ``crc``, ``range``, …). ``first_stamp`` / ``last_stamp`` span every message read.
    """

    pose: Pose2D
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    wz: np.ndarray
    frames: int
    used: int
    ignored: int
    bad: dict[str, int] = field(default_factory=dict)
    first_stamp: float | None = None
    last_stamp: float | None = None

    @property
    def steps(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Time spanned by the log [s] (0 for fewer than two frames)."""
        if self.first_stamp is None or self.last_stamp is None:
            return 0.0
        return self.last_stamp - self.first_stamp

    def trajectory(self) -> np.ndarray:
        """The trajectory as one (steps × 7) array, columns as :data:`COLUMNS`."""
        return np.column_stack([getattr(self, c) for c in COLUMNS]) if self.steps else np.empty((0, 7))

    def summary(self) -> dict[str, Any]:
        """The final pose and counts as plain JSON-able data (what ``amrbridge replay`` prints)."""
        return {"x": self.pose.x, "y": self.pose.y, "theta": self.pose.theta, "frames": self.frames,
                "steps": self.steps, "duration": round(self.duration, 6), "used": self.used, "ignored": self.ignored,
                "bad": dict(sorted(self.bad.items()))}


def replay(frames: Iterable[can.Message], protocol: Protocol, model: DriveModel,
           integration: Integration = Integration.EXACT,
           progress: Callable[[int], None] | None = None, *, max_speed: float = math.inf) -> ReplayResult:
    """Run recorded frames through the bridge's feedback pipeline, in log order.

    Frames are checked as the bridge checks them (they go through the same
    :class:`~amrbridge.feedback.FeedbackPipeline`): DLC, CRC, ranges, rolling counters (a frame whose counter
    did not advance by one counts as ``bad["counter"]`` and is not used; a position counter loses no travel by
    it), and feedback faster than ``max_speed`` [rad/s] (the config's ``control.max_feedback_speed``) counts
    as ``bad["implausible"]``, the wheel re-baselined. Every consumed frame that passes counts as ``used``
    (heartbeats and VESC ``STATUS`` speed frames too); the rule that turns wheel samples into steps is the
    estimator's (:mod:`amrbridge.feedback.estimator`).

    ``progress(frames_read)`` is called every :data:`PROGRESS_EVERY` frames and once at the end.

    Raises:
        ValueError: the protocol and the drive model disagree on the wheel count.
        whatever iterating ``frames`` raises (e.g. a log reader on a malformed file); decode failures are
        counted in ``bad``, never raised.
    """
    pipe = FeedbackPipeline(protocol, model, integration=integration, max_speed=max_speed)
    on_frame = pipe.on_frame
    rx_keys = frozenset(pipe.plan.by_key)
    refused = (FrameError, ImplausibleFeedback)
    ext = EXT_FLAG
    mask = PROGRESS_EVERY - 1

    cols = tuple(array("d") for _ in COLUMNS)
    at, ax, ay, ath, avx, avy, awz = (c.append for c in cols)
    bad: dict[str, int] = {}
    n = used = ignored = 0
    first_stamp = last_stamp = None
    msg = None
    for n, msg in enumerate(frames, 1):
        if first_stamp is None:
            first_stamp = msg.timestamp
        if progress is not None and not n & mask:
            progress(n)
        key = msg.arbitration_id | ext if msg.is_extended_id else msg.arbitration_id
        if key not in rx_keys or msg.is_error_frame or msg.is_remote_frame:
            ignored += 1
            continue
        stamp = msg.timestamp
        try:
            step = on_frame(key, msg.data, stamp, stamp)
        except refused as e:
            bad[e.reason] = bad.get(e.reason, 0) + 1
            continue
        used += 1
        if step is not None:
            pose, tw = step.pose, step.twist
            at(step.stamp)
            ax(pose.x)
            ay(pose.y)
            ath(pose.theta)
            avx(tw.vx)
            avy(tw.vy)
            awz(tw.wz)
    if msg is not None:
        last_stamp = msg.timestamp
    if progress is not None:
        progress(n)
    t, x, y, theta, vx, vy, wz = (np.frombuffer(c, dtype=np.float64) if len(c) else np.empty(0) for c in cols)
    return ReplayResult(pipe.estimator.pose, t, x, y, theta, vx, vy, wz, frames=n, used=used, ignored=ignored, bad=bad,
                        first_stamp=first_stamp, last_stamp=last_stamp)
