"""The one feedback pipeline: a received frame → decode and check → the estimator's wheel state → maybe an
odometry step. The live bridge, ``replay`` and every tool feed frames through :meth:`FeedbackPipeline.on_frame`.

Pure: time is an argument (``stamp`` the frame's timestamp for integration, ``now`` the monotonic receive
time for the feedback and heartbeat timeouts).
"""

from __future__ import annotations

import math

import numpy as np

from amrbridge.can.protocol import EXT_FLAG, FeedbackKind, Protocol
from amrbridge.estimator import Estimator, OdometryStep
from amrbridge.ingest import encoder_handlers
from amrbridge.kinematics.model import DriveModel
from amrbridge.odometry import Integration


class FeedbackPipeline:
    """Frames in, odometry steps out. ``on_frame`` raises :class:`~amrbridge.can.protocol.FrameError` or
    :class:`~amrbridge.estimator.ImplausibleFeedback` (both carry ``reason``) for a frame it refuses; the
    refused frame changes nothing but the wheel's baseline (documented on the estimator)."""

    def __init__(self, protocol: Protocol, model: DriveModel, *, integration: Integration = Integration.EXACT,
                 max_speed: float = math.inf) -> None:
        self.protocol = protocol
        self.model = model
        self.estimator = Estimator(model, integration, max_speed=max_speed)
        self.checker = protocol.new_counter_checker()
        n = model.n_wheels
        self.last_rx = np.full(n, -math.inf)  # monotonic receive time of each wheel's encoder frame
        self.last_hb = np.full(n, -math.inf)  # ... and of its drive heartbeat
        self.heartbeat_expected = [False] * n
        for rx in protocol.rx_messages:
            if rx.kind is FeedbackKind.HEARTBEAT:
                self.heartbeat_expected[rx.wheel] = True
        # encoder frames: decode + counter check + wheel update fused per message id
        self._fused = encoder_handlers(protocol, self.checker, self.estimator, self.last_rx)

    def on_frame(self, key: int, data: bytes, stamp: float, now: float) -> OdometryStep | None:
        """One received data frame. ``key`` is the arbitration id, ``| EXT_FLAG`` for a 29-bit id."""
        handle = self._fused.get(key)
        if handle is not None:
            return handle(data, stamp, now)
        fb = self.checker.check(self.protocol.decode(key & ~EXT_FLAG, bool(key & EXT_FLAG), data, stamp))
        if fb.kind is FeedbackKind.ENCODER:
            step = self.estimator.on_encoder(fb.wheel, fb.timestamp, raw_count=fb.raw_count,
                                             counter_spec=fb.counter_spec, position=fb.position_rad,
                                             velocity=fb.velocity_rad_s, status=fb.status)
            self.last_rx[fb.wheel] = now
            return step
        if fb.kind is FeedbackKind.STEERING:
            self.estimator.on_steering(fb.wheel, fb.timestamp, fb.steering_rad)
        else:
            self.last_hb[fb.wheel] = now
        return None

    def restart_clocks(self, now: float) -> None:
        """Timeouts count from ``now`` (start-up)."""
        self.last_rx[:] = now
        self.last_hb[:] = now

    def rebaseline(self) -> None:
        """After a reconnect: counters and wheel baselines forgotten, odometry resumes without a jump."""
        self.estimator.rebaseline()
        self.checker.reset()
