"""The drive plant: what each motor, encoder and the ground do, advanced by an explicit ``dt`` (no I/O, no clock).

Per wheel, every :meth:`Plant.step`::

    target u ──► first-order lag (τ) ──► acceleration limit (a_max) ──► wheel speed ψ̇ ──► wheel angle ψ
                 ψ̇_lag = u + (ψ̇ − u)·e^(−dt/τ)     |Δψ̇| ≤ a_max·dt          ψ += mean ψ̇ over the step
    heading setpoint ──► rate limit (max_steering_rate), shortest way round ──► heading φ

The lag uses its exact discretisation, so ψ̇(t) = u·(1 − e^(−t/τ)) and ψ(t) = u·(t − τ·(1 − e^(−t/τ))) hold at
every step whatever dt is; τ = 0 is instant, and with τ = 0 the acceleration ramp is integrated exactly too.
Steering is modelled as a continuous joint (slip ring), so it turns the short way and the heading wraps.

The target ``u`` is the last setpoint only while the drive is :attr:`DriveState.ENABLED`; otherwise it is 0
(the wheel runs down along the same lag and limit; steering holds where it is):

- DISABLED: never enabled, or disabled by the host (amr_drive ControlMode DISABLED, ODrive IDLE).
- TIMEOUT: enabled, but no setpoint for ``setpoint_timeout`` (or no OPERATIONAL host heartbeat for
  ``host_timeout``): like real firmware the drive stops until setpoints (heartbeats) come back; not latched.
- ESTOP: latched by :meth:`Plant.estop`. How it is released depends on the drive (:class:`EstopRelease`).

Ground truth: each wheel's ground speed is its own speed, except a slipping wheel (``slip_scale`` × own speed)
and a locked wheel (own speed 0: its contact holds unless the other wheels drag it). The body twist comes from
the contact points' motion (:mod:`amrbridge.sim.ground`, derived apart from the bridge's
``DriveModel.forward`` so that comparing odometry with it can find a kinematics bug) — a least-squares fit, so
slip on a redundant drive gives the compromise motion — integrated with the exact SE(2) step. Faults change
the truth, not the encoders (except that a locked wheel's encoder does not turn, and a stuck encoder stops
counting).

Times are plant time (the sum of the dt given to :meth:`step`); commands take effect at the next step, as
firmware that latches its inputs at the start of each control cycle.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import Enum

from amrbridge.can.protocol import FeedbackStatus
from amrbridge.kinematics.angles import wrap_angle
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType
from amrbridge.odometry import Integration, Pose2D, Twist2D, integrate
from amrbridge.sim.ground import GroundTruth

__all__ = ["DriveState", "EstopRelease", "Faults", "Plant", "PlantParams", "WheelState"]


class DriveState(Enum):
    DISABLED = "disabled"  # torque off: not enabled by the host
    ENABLED = "enabled"  # following its setpoint
    TIMEOUT = "timeout"  # enabled, but the setpoint or host heartbeat watchdog expired: target 0
    ESTOP = "estop"  # e-stop latched: target 0 until released


class EstopRelease(Enum):
    """What clears a latched e-stop, as the real drives do it."""

    #: amr_drive ("cleared only by HOST_HB"): an OPERATIONAL host heartbeat once no e-stop frame has come
    #: for ``estop_quiet`` (the host sends ESTOP every 10 ms while active, so a gap means it let go).
    HOST_HEARTBEAT = "host_heartbeat"
    #: ODrive: Estop disarms the axis (IDLE, ESTOP_REQUESTED); it drives again after Set_Axis_State
    #: CLOSED_LOOP_CONTROL. A real ODrive also needs Clear_Errors first; that frame is not in the DBC.
    ENABLE = "enable"
    #: VESC: no latch in the drive; SET_CURRENT 0 A releases the motor and the next SET_RPM takes over.
    SETPOINT = "setpoint"


@dataclass(frozen=True, slots=True)
class PlantParams:
    """Dynamics and firmware rules of every drive of the robot.

    time_constant [s] (0 = instant), max_acceleration [rad/s²] and max_steering_rate [rad/s] (> 0, inf
    allowed), setpoint_timeout [s], host_timeout [s] or None (no host heartbeat watchdog), estop_quiet [s],
    start_enabled: the drives follow setpoints from power-up without an enable frame (VESC).
    Raises ValueError for a value out of range."""

    time_constant: float = 0.05
    max_acceleration: float = 20.0
    max_steering_rate: float = 4.0
    setpoint_timeout: float = 0.1
    host_timeout: float | None = None
    estop_release: EstopRelease = EstopRelease.ENABLE
    estop_quiet: float = 0.05
    start_enabled: bool = False

    def __post_init__(self) -> None:
        for name in ("time_constant", "estop_quiet"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 s, got {v!r}")
        for name in ("max_acceleration", "max_steering_rate", "setpoint_timeout"):
            v = getattr(self, name)
            if not v > 0:  # also refuses NaN; inf means "no limit"
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.host_timeout is not None and not self.host_timeout > 0:
            raise ValueError(f"host_timeout must be > 0 s or None, got {self.host_timeout!r}")


@dataclass(frozen=True, slots=True)
class Faults:
    """Injected faults, by wheel index (None = none). ``slip_scale`` = ground speed / own speed (≥ 0) of
    ``slip_wheel``; ``lock_wheel`` cannot turn (it skids); ``stuck_encoder``'s reading stops counting and
    its velocity reads 0 while the wheel keeps following its setpoint (the drive does not notice)."""

    slip_wheel: int | None = None
    slip_scale: float = 0.5
    lock_wheel: int | None = None
    stuck_encoder: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slip_scale) and self.slip_scale >= 0):
            raise ValueError(f"slip_scale must be a finite number >= 0, got {self.slip_scale!r}")


@dataclass(frozen=True, slots=True)
class WheelState:
    """One wheel at the last step: true angle ψ [rad], true speed ψ̇ [rad/s], ground speed [rad/s equivalent],
    heading φ [rad] and its rate (steerable wheels; fixed ones report their mounting heading and 0), the last
    commanded speed and heading (None before any), and the drive state."""

    name: str
    angle: float
    speed: float
    ground_speed: float
    heading: float
    steering_rate: float
    commanded_speed: float | None
    commanded_heading: float | None
    state: DriveState


class Plant:
    """All drives of one robot plus the ground truth. Mutable state, pure transitions (see module docstring).

    ``initial_angles`` are the wheel angles at power-up [rad] (e.g. to start an encoder counter near its wrap).
    """

    __slots__ = ("_angle", "_commanded", "_enabled", "_estop", "_faults", "_ground", "_heading", "_heading_cmd",
                 "_host_ok", "_last_estop", "_last_host", "_last_setpoint", "_model", "_n", "_params", "_pose",
                 "_rate", "_speed", "_steer_idx", "_stuck_at", "_target", "_time", "_truth", "_twist")

    def __init__(self, model: DriveModel, params: PlantParams | None = None, faults: Faults | None = None, *,
                 initial_angles: Sequence[float] | None = None) -> None:
        n = model.n_wheels
        self._model, self._n = model, n
        self._truth = GroundTruth(model)
        self._params = params or PlantParams()
        self._steer_idx = tuple(i for i, w in enumerate(model.wheels) if w.type is WheelType.STEERABLE)
        angles = [0.0] * n if initial_angles is None else [float(a) for a in initial_angles]
        if len(angles) != n or not all(math.isfinite(a) for a in angles):
            raise ValueError(f"initial_angles: expected {n} finite angles, got {initial_angles!r}")
        self._angle = angles
        self._speed = [0.0] * n
        self._ground = [0.0] * n
        self._heading = [w.heading for w in model.wheels]
        self._heading_cmd: list[float | None] = [None] * n
        self._rate = [0.0] * n
        self._target = [0.0] * n
        self._commanded: list[float | None] = [None] * n
        self._enabled = [self._params.start_enabled] * n
        self._estop = [False] * n
        self._last_setpoint = [-math.inf] * n
        self._last_estop = [-math.inf] * n
        self._last_host = -math.inf
        self._host_ok = False
        self._time = 0.0
        self._pose = Pose2D()
        self._twist = Twist2D()
        self._faults = Faults()
        self._stuck_at: float | None = None
        self.faults = faults or Faults()

    # ------------------------------------------------------------------ configuration
    @property
    def model(self) -> DriveModel:
        return self._model

    @property
    def params(self) -> PlantParams:
        return self._params

    @property
    def faults(self) -> Faults:
        return self._faults

    @faults.setter
    def faults(self, faults: Faults) -> None:
        """Change the injected faults at any time (a stuck encoder freezes at the angle it has now)."""
        for name in ("slip_wheel", "lock_wheel", "stuck_encoder"):
            i = getattr(faults, name)
            if i is not None and not 0 <= i < self._n:
                raise ValueError(f"{name}: no wheel index {i} (the drive has {self._n} wheels)")
        if faults.stuck_encoder != self._faults.stuck_encoder:
            self._stuck_at = None if faults.stuck_encoder is None else self._angle[faults.stuck_encoder]
        self._faults = faults

    # ------------------------------------------------------------------ host commands
    def command(self, wheel: int, speed_rad_s: float | None, heading_rad: float | None = None,
                enabled: bool | None = None) -> None:
        """A setpoint frame: wheel speed [rad/s] (None: a steering-only frame), heading [rad] (None: hold),
        ``enabled`` when the frame also carries the enable state (amr_drive ControlMode)."""
        if enabled is not None:
            self._enabled[wheel] = enabled
        if speed_rad_s is not None:
            if self._estop[wheel] and self._params.estop_release is EstopRelease.SETPOINT:
                self._estop[wheel] = False
            self._target[wheel] = self._commanded[wheel] = float(speed_rad_s)
            self._last_setpoint[wheel] = self._time
        if heading_rad is not None and wheel in self._steer_idx:
            self._heading_cmd[wheel] = wrap_angle(float(heading_rad))

    def enable(self, wheel: int, on: bool) -> None:
        """An enable / disable frame (ODrive Set_Axis_State). Enabling releases an ENABLE-released e-stop,
        starts from target 0 and feeds the watchdog (the axis must not jump to a stale setpoint)."""
        if on:
            if self._estop[wheel] and self._params.estop_release is EstopRelease.ENABLE:
                self._estop[wheel] = False
            if not self._enabled[wheel]:
                self._target[wheel] = 0.0
                self._last_setpoint[wheel] = self._time
        self._enabled[wheel] = on

    def estop(self, wheels: Iterable[int] | None = None) -> None:
        """An e-stop frame for ``wheels`` (None: every drive): latch the stop."""
        disarm = self._params.estop_release is EstopRelease.ENABLE  # ODrive: the axis drops to IDLE
        for i in range(self._n) if wheels is None else wheels:
            self._estop[i] = True
            self._last_estop[i] = self._time
            if disarm:
                self._enabled[i] = False

    def host_heartbeat(self, operational: bool) -> None:
        """A host heartbeat; drives follow setpoints only while the host is OPERATIONAL (when watched)."""
        self._last_host = self._time
        self._host_ok = operational
        p = self._params
        if operational and p.estop_release is EstopRelease.HOST_HEARTBEAT:
            for i in range(self._n):
                if self._estop[i] and self._time - self._last_estop[i] >= p.estop_quiet:
                    self._estop[i] = False

    # ------------------------------------------------------------------ dynamics
    def state(self, wheel: int) -> DriveState:
        if self._estop[wheel]:
            return DriveState.ESTOP
        if not self._enabled[wheel]:
            return DriveState.DISABLED
        p, t = self._params, self._time
        if t - self._last_setpoint[wheel] > p.setpoint_timeout:
            return DriveState.TIMEOUT
        if p.host_timeout is not None and not (self._host_ok and t - self._last_host <= p.host_timeout):
            return DriveState.TIMEOUT
        return DriveState.ENABLED

    def step(self, dt: float) -> None:
        """Advance every wheel, the steering and the ground truth by ``dt`` [s] (> 0, finite)."""
        if not 0.0 < dt < math.inf:
            raise ValueError(f"dt must be a finite duration > 0 s, got {dt!r}")
        p, f = self._params, self._faults
        self._time += dt
        tau, a_max = p.time_constant, p.max_acceleration
        decay = math.exp(-dt / tau) if tau > 0 else 0.0
        gain = tau * (1.0 - decay) / dt if tau > 0 else 0.0  # mean of the lag's decaying part over the step
        lim = a_max * dt
        ground = self._ground
        moving = False
        for i in range(self._n):
            w = self._speed[i]
            if i == f.lock_wheel:
                w_new = mean = 0.0
            else:
                u = self._target[i] if self.state(i) is DriveState.ENABLED else 0.0
                w_new, mean = _speed_step(w, u, decay, gain, lim, a_max, dt)
            self._speed[i] = w_new
            self._angle[i] += mean * dt
            g = mean * f.slip_scale if i == f.slip_wheel else mean
            ground[i] = g
            moving = moving or g != 0.0
        headings = self._step_steering(dt)
        if not moving:  # standing still (steering on the spot moves no steerable standard wheel's mount)
            self._twist = Twist2D()
            return
        self._twist = Twist2D(*self._truth.twist(ground, headings))
        self._pose = integrate(self._pose, self._twist, dt, Integration.EXACT)

    def _step_steering(self, dt: float) -> list[float] | None:
        """Rate-limited headings; returns the mean heading of each steerable wheel over the step."""
        if not self._steer_idx:
            return None
        lim = self._params.max_steering_rate * dt
        means = []
        for i in self._steer_idx:
            h, cmd = self._heading[i], self._heading_cmd[i]
            d = 0.0
            if cmd is not None and self.state(i) is not DriveState.ESTOP:
                d = max(-lim, min(lim, wrap_angle(cmd - h)))
            self._rate[i] = d / dt
            self._heading[i] = wrap_angle(h + d)
            means.append(h + 0.5 * d)
        return means

    # ------------------------------------------------------------------ readings (what the drive reports)
    def encoder(self, wheel: int) -> tuple[float, float]:
        """(wheel angle [rad, continuous], wheel speed [rad/s]) as the encoder reads them."""
        if wheel == self._faults.stuck_encoder and self._stuck_at is not None:
            return self._stuck_at, 0.0
        return self._angle[wheel], self._speed[wheel]

    def steering(self, wheel: int) -> tuple[float, float]:
        """(heading [rad], heading rate [rad/s]) of a wheel."""
        return self._heading[wheel], self._rate[wheel]

    def status(self, wheel: int) -> int:
        """FeedbackStatus bits: ENABLED while following setpoints, OVERCURRENT while a locked wheel is
        asked to turn (the drive sits in its current limit)."""
        s = 0
        if self.state(wheel) is DriveState.ENABLED:
            s = FeedbackStatus.ENABLED
            if wheel == self._faults.lock_wheel and self._target[wheel] != 0.0:
                s |= FeedbackStatus.OVERCURRENT
        return int(s)

    # ------------------------------------------------------------------ ground truth and state
    @property
    def time(self) -> float:
        """Plant time [s]: the sum of every dt stepped."""
        return self._time

    @property
    def truth_pose(self) -> Pose2D:
        """Where the robot really is (odom frame, starts at the origin)."""
        return self._pose

    @property
    def truth_twist(self) -> Twist2D:
        """The body twist of the last step (mean over the step)."""
        return self._twist

    @property
    def angles(self) -> tuple[float, ...]:
        """True wheel angles [rad]."""
        return tuple(self._angle)

    @property
    def speeds(self) -> tuple[float, ...]:
        """True wheel speeds [rad/s] at the end of the last step."""
        return tuple(self._speed)

    @property
    def headings(self) -> tuple[float, ...]:
        """True heading of every wheel [rad] (fixed wheels: their mounting heading)."""
        return tuple(self._heading)

    @property
    def commanded_speeds(self) -> tuple[float | None, ...]:
        """The last commanded speed of each wheel [rad/s] (None before any setpoint)."""
        return tuple(self._commanded)

    @property
    def commanded_headings(self) -> tuple[float | None, ...]:
        return tuple(self._heading_cmd)

    def wheel(self, i: int) -> WheelState:
        return WheelState(self._model.wheels[i].name, self._angle[i], self._speed[i], self._ground[i],
                          self._heading[i], self._rate[i], self._commanded[i], self._heading_cmd[i], self.state(i))

    def wheels(self) -> tuple[WheelState, ...]:
        return tuple(self.wheel(i) for i in range(self._n))


def _speed_step(w: float, u: float, decay: float, gain: float, lim: float, a_max: float,
                dt: float) -> tuple[float, float]:
    """(speed at the end of the step, mean speed over it) of the lag toward ``u`` under the acceleration limit."""
    if w == u:
        return u, u
    w_lag = u + (w - u) * decay
    dv = w_lag - w
    if -lim <= dv <= lim:
        if decay == 0.0:  # τ = 0: ramp at a_max until u, then hold; integrated exactly
            t_ramp = abs(u - w) / a_max
            return u, u - 0.5 * (u - w) * t_ramp / dt
        return w_lag, u + (w - u) * gain
    dv = lim if dv > 0 else -lim
    return w + dv, w + 0.5 * dv  # on the limit the whole step: a straight ramp
