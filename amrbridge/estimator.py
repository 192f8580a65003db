"""From decoded wheel feedback to the robot's pose: per-wheel tracking, forward kinematics, integration.

Pure (no I/O, no clocks: time is the frames' timestamps). The bridge and ``amrbridge replay`` share it.

Each encoder frame adds the wheel's rotation since its previous frame (tick counters unwrapped across
wrap-around) to that wheel's pending travel. When every measured wheel has reported since the last step
(a *complete set*), one odometry step runs: wheel speeds ψ̇_i = Δφ_i / Δt with Δt between the newest
frames of two consecutive sets, forward kinematics with the latest steering headings, then the pose is
integrated over Δt. Wheels whose frames carry no position use their velocity signal instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from amrbridge.errors import ProtocolError
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType
from amrbridge.odometry import Integration, Pose2D, Twist2D, integrate, positional_new

#: A step shorter than this (s) is merged into the next one: two sets with the same stamp give no speed.
MIN_STEP = 1e-5
#: Shortest interval over which a position jump is judged against the speed limit [s] (frame jitter).
JUMP_WINDOW = 0.02


class ImplausibleFeedback(ProtocolError):
    """A frame that decodes but cannot be true (a wheel faster than any wheel of this robot turns): the
    profiles without a CRC (ODrive floats, VESC) let corrupted payloads through the decoder."""

    reason = "implausible"


@dataclass(slots=True)
class WheelState:
    """What the bridge knows of one wheel (angles in rad, speeds in rad/s, stamps in s)."""

    name: str
    position: float = 0.0  # unwrapped wheel angle since start
    velocity: float = 0.0  # from the velocity signal (or the position difference)
    steering: float = 0.0  # heading of a steerable wheel
    last_raw: int | None = None
    last_position: float | None = None
    last_stamp: float | None = None  # last encoder frame
    steering_stamp: float | None = None
    status: int = 0
    pending: float = 0.0  # travel since the last odometry step
    fresh: bool = False  # reported since the last odometry step
    baselined: bool = False  # has a first position (or velocity) sample
    frames: int = 0


@dataclass(frozen=True, slots=True)
class OdometryStep:
    stamp: float
    seq: int
    pose: Pose2D
    twist: Twist2D
    dt: float
    residual: float  # of the (weighted) forward solve [m/s]
    wheel_residuals: np.ndarray | None  # per wheel, unweighted; None on the fixed-geometry fast path
    wheel_speeds: tuple[float, ...]  # ψ̇ per wheel over the step [rad/s]
    raw_residual: float | None = None  # unweighted residual over all wheels [m/s]


_new_step = positional_new(OdometryStep)
_new_twist = positional_new(Twist2D)


class Estimator:
    """Wheel feedback → odometry steps. Feed it ``on_encoder`` / ``on_steering``; a returned
    :class:`OdometryStep` means a new pose is ready to publish."""

    def __init__(self, model: DriveModel, integration: Integration = Integration.EXACT,
                 pose: Pose2D | None = None, max_speed: float = math.inf) -> None:
        self.model = model
        self._fast = model.fixed_geometry
        self.max_speed = max_speed  # rad/s: faster feedback is refused (ImplausibleFeedback)
        self.integration = integration
        self.wheels = [WheelState(w.name) for w in model.wheels]
        self._measured = [i for i, w in enumerate(model.wheels)
                          if w.measured and w.type not in (WheelType.CASTOR, WheelType.SPHERICAL)]
        self._steer = [i for i, w in enumerate(model.wheels) if w.type is WheelType.STEERABLE]
        self._steering = model.default_steering()
        self._steering_at_step = self._steering.copy()  # headings at the previous step
        self._missing = len(self._measured)
        self._is_measured = [False] * model.n_wheels
        for i in self._measured:
            self._is_measured[i] = True
        self.pose = pose or Pose2D(0.0, 0.0, 0.0)
        self.twist = Twist2D(0.0, 0.0, 0.0)
        self.seq = 0
        self.weights: np.ndarray | None = None  # per-wheel weights (a flagged wheel can be down-weighted)
        self._last_step_stamp: float | None = None
        self._set_stamp = -math.inf
        self._baselined = 0
        self._baseline_stamp = -math.inf
        self._steer_slot = [-1] * model.n_wheels  # wheel index → position in the steering array
        for k, i in enumerate(self._steer):
            self._steer_slot[i] = k
        self.last: OdometryStep | None = None

    @property
    def steering(self) -> np.ndarray:
        """Latest measured headings of the steerable wheels, in order [rad]."""
        return self._steering

    # ------------------------------------------------------------------ input
    def on_encoder(self, wheel: int, stamp: float, *, raw_count: int | None = None, counter_spec=None,
                   position: float | None = None, velocity: float | None = None,
                   status: int = 0) -> OdometryStep | None:
        """One encoder frame of wheel index ``wheel``. Returns a step when this completes a set.

        Raises:
            ImplausibleFeedback: a speed, or a position step, beyond ``max_speed``; the wheel's baseline moves
                to the new reading so a genuine counter reset costs one interval, not every later frame.
        """
        w = self.wheels[wheel]
        if velocity is not None and not abs(velocity) <= self.max_speed:  # also NaN
            raise ImplausibleFeedback(f"wheel '{w.name}': speed {velocity!r} rad/s beyond {self.max_speed}")
        w.status = status
        w.frames += 1
        previous_velocity = w.velocity
        if velocity is not None:
            w.velocity = velocity
        counted = raw_count is not None and counter_spec is not None
        if not counted and position is None and (w.last_raw is not None or w.last_position is not None):
            return None  # velocity-only frame of a wheel whose position comes in another frame (VESC STATUS)
        delta = None
        if counted:
            first = w.last_raw is None
            if not first:
                delta = counter_spec.delta_rad(w.last_raw, raw_count)
            w.last_raw = raw_count
        elif position is not None:
            first = w.last_position is None
            if not first:
                delta = position - w.last_position
            w.last_position = position
        else:  # velocity-only feedback: trapezoid over the frame interval
            first = w.last_stamp is None
            if not first:
                delta = 0.5 * (previous_velocity + w.velocity) * (stamp - w.last_stamp)
        last_stamp, w.last_stamp = w.last_stamp, stamp
        if delta is not None and math.isfinite(self.max_speed):
            window = max(JUMP_WINDOW, stamp - last_stamp) if last_stamp is not None else JUMP_WINDOW
            if not abs(delta) <= 2.0 * self.max_speed * window:
                raise ImplausibleFeedback(f"wheel '{w.name}': position step {delta!r} rad in {window:.3f} s "
                                          f"is faster than {self.max_speed} rad/s; re-baselined")
        if first:
            if self._is_measured[wheel] and not w.baselined:
                # the clock starts when every measured wheel has its baseline: no motion is lost
                w.baselined = True
                self._baselined += 1
                self._baseline_stamp = max(self._baseline_stamp, stamp)
                if self._baselined == len(self._measured):
                    self._last_step_stamp = self._baseline_stamp
            return None
        w.position += delta
        w.pending += delta
        if self._is_measured[wheel] and not w.fresh:
            w.fresh = True
            self._missing -= 1
        if stamp > self._set_stamp:
            self._set_stamp = stamp
        if self._missing <= 0:
            return self._step()
        return None

    def on_steering(self, wheel: int, stamp: float, heading: float) -> None:
        """Measured heading of a steerable wheel [rad]."""
        w = self.wheels[wheel]
        w.steering = heading
        w.steering_stamp = stamp
        k = self._steer_slot[wheel]
        if k >= 0:
            self._steering[k] = heading
            if self._last_step_stamp is None or self.seq == 0:  # before the first step: nothing to average
                self._steering_at_step[k] = heading

    def rebaseline(self) -> None:
        """After a reconnect: forget counters and pending travel so odometry resumes without a jump."""
        for w in self.wheels:
            w.last_raw = None
            w.last_position = None
            w.last_stamp = None
            w.pending = 0.0
            w.fresh = False
            w.baselined = False
        self._missing = len(self._measured)
        self._last_step_stamp = None
        self._set_stamp = -math.inf
        self._baselined = 0
        self._baseline_stamp = -math.inf
        self._steering_at_step = self._steering.copy()

    # ------------------------------------------------------------------ step
    def _step(self) -> OdometryStep | None:
        stamp = self._set_stamp
        for i in self._measured:
            self.wheels[i].fresh = False
        self._missing = len(self._measured)
        if self._last_step_stamp is None:  # no clock yet (cannot happen after all baselines): start it
            self._last_step_stamp = stamp
            for w in self.wheels:
                w.pending = 0.0
            return None
        dt = stamp - self._last_step_stamp
        if dt < MIN_STEP:
            return None  # keep pending travel for the next set
        wheels = self.wheels
        speeds = tuple([w.pending / dt for w in wheels])
        for w in wheels:
            w.pending = 0.0
        if self._fast and self.weights is None:  # fixed geometry: precomputed gains, no numpy per step
            vx, vy, wz, residual = self.model.forward_fixed(speeds)
            wheel_res, raw = None, residual
        else:
            steering = None
            if self._steer:
                # the wheels turned during the step: use the mid-step heading (wrap-aware), not the latest
                prev, cur = self._steering_at_step, self._steering
                steering = prev + 0.5 * np.remainder(cur - prev + math.pi, 2 * math.pi) - 0.5 * math.pi
                self._steering_at_step = cur.copy()
            fk = self.model.forward(speeds, steering, weights=self.weights)
            vx, vy, wz = float(fk.twist[0]), float(fk.twist[1]), float(fk.twist[2])
            residual, wheel_res = fk.residual, fk.wheel_residuals
            raw = float(math.sqrt(wheel_res @ wheel_res))
        twist = _new_twist(vx, vy, wz)
        self.pose = pose = integrate(self.pose, twist, dt, self.integration)
        self.twist = twist
        self._last_step_stamp = stamp
        self.seq = seq = self.seq + 1
        self.last = last = _new_step(stamp, seq, pose, twist, dt, residual, wheel_res, speeds, raw)
        return last
