"""The feedback plan: compiled once from the protocol and the drive model, one entry per receive id.

Each :class:`RxPlan` says which wheel a received message belongs to, what it carries for that wheel
(:class:`Carries`: a position counter, an absolute position, a velocity, a steering heading, a heartbeat),
whether the wheel takes part in odometry steps, and how the frame is checked (:attr:`RxPlan.checks`: DLC,
CRC, signal ranges, rolling counter, plausibility). Every executor runs this one plan: the per-frame handlers
of :class:`~amrbridge.feedback.estimator.Estimator` (the live bridge and ``replay``) and the batch executor
of whole logs (:mod:`amrbridge.feedback.batch`).

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Flag, auto
from types import MappingProxyType
from typing import TYPE_CHECKING

from amrbridge.can.protocol.layouts import RxLayout
from amrbridge.can.protocol.records import FeedbackKind, FrameError
from amrbridge.feedback.rules import IMPLAUSIBLE
from amrbridge.kinematics.wheels import WheelType

if TYPE_CHECKING:
    from amrbridge.can.protocol.compiled import Protocol
    from amrbridge.kinematics.model import DriveModel

__all__ = ["Carries", "FeedbackPlan", "RxPlan", "compile_plan", "measured_wheels"]


class Carries(Flag):
    """What a received message carries for its wheel."""

    COUNTER = auto()  #: a wrapping tick counter: the wheel angle, unwrapped across wrap-around
    ANGLE = auto()  #: an absolute wheel angle (e.g. ODrive Pos_Estimate)
    VELOCITY = auto()  #: the wheel speed
    STEERING = auto()  #: the heading of a steerable wheel
    HEARTBEAT = auto()  #: the drive's state (alive, enabled, error)

    @property
    def position(self) -> bool:
        """A position of either kind: the frame is a sample of the wheel angle."""
        return bool(self & (Carries.COUNTER | Carries.ANGLE))


@dataclass(frozen=True, slots=True)
class RxPlan:
    """One receive id of the plan.

    ``key`` arbitration id | EXT_FLAG for 29-bit ids; ``wheel`` its wheel index (drive order); ``carries``
    what it carries; ``measured``: the wheel's encoder samples make up the sets of odometry steps (castors,
    spherical and unmeasured wheels do not); ``velocity_only``: an encoder message without a position (VESC
    STATUS, or a wheel with velocity feedback only); ``checks``: the FrameError / ImplausibleFeedback reasons a
    frame of this id can be refused for, in the order they are checked; ``layout``: the protocol's public
    layout of the message (decoder, indices, factors, signal layouts)."""

    key: int
    name: str
    wheel: int
    wheel_name: str
    kind: FeedbackKind
    carries: Carries
    measured: bool
    checks: tuple[str, ...]
    layout: RxLayout

    @property
    def source(self) -> int:
        """Index of the message in ``Protocol.rx_messages`` (and of its rolling counter)."""
        return self.layout.source

    @property
    def velocity_only(self) -> bool:
        return self.kind is FeedbackKind.ENCODER and not self.carries.position


@dataclass(frozen=True, slots=True)
class FeedbackPlan:
    """The whole plan: ``entries`` in ``Protocol.rx_messages`` order, ``by_key`` the same by receive key;
    ``measured`` the wheel indices whose samples make a set; ``heartbeat_expected`` per wheel; ``mixed`` per
    wheel: it has position frames *and* speed-only frames (VESC STATUS_5 and STATUS), so its speed frames move
    it only while its position frames are missing; ``max_speed`` [rad/s] the plausibility bound (inf: none)."""

    protocol: Protocol
    model: DriveModel
    max_speed: float
    entries: tuple[RxPlan, ...]
    by_key: Mapping[int, RxPlan]
    measured: tuple[int, ...]
    heartbeat_expected: tuple[bool, ...]
    mixed: tuple[bool, ...]

    def wheel_entries(self, wheel: int) -> tuple[RxPlan, ...]:
        return tuple(e for e in self.entries if e.wheel == wheel)

    def describe(self) -> list[str]:
        """One line per receive id: what it is for and how it is checked (for ``-v`` output and docs)."""
        out = []
        for e in self.entries:
            what = "|".join((c.name or "").lower() for c in Carries if c in e.carries) or "nothing"
            unmeasured = " (unmeasured)" if e.kind is FeedbackKind.ENCODER and not e.measured else ""
            out.append(f"{e.name} (0x{e.key & 0x1FFFFFFF:X}{' ext' if e.key > 0x1FFFFFFF else ''}): wheel "
                       f"{e.wheel_name} {what}{unmeasured}; checks {', '.join(e.checks)}")
        return out


def measured_wheels(model: DriveModel) -> tuple[int, ...]:
    """The wheels whose encoder samples make up a set: measured, and not a castor or spherical wheel."""
    return tuple(i for i, w in enumerate(model.wheels)
                 if w.measured and w.type not in (WheelType.CASTOR, WheelType.SPHERICAL))


def compile_plan(protocol: Protocol, model: DriveModel, *, max_speed: float = math.inf) -> FeedbackPlan:
    """The plan of ``protocol`` for ``model`` (the protocol's wheel index is the drive's wheel order).

    Raises:
        ValueError: the protocol and the drive disagree on the number of wheels, or ``max_speed`` is not > 0.
    """
    if len(protocol.wheels) != model.n_wheels:
        raise ValueError(f"protocol has {len(protocol.wheels)} wheels, the drive model {model.n_wheels}")
    if not max_speed > 0:
        raise ValueError(f"max_speed must be > 0 rad/s (inf: no bound), got {max_speed!r}")
    measured = measured_wheels(model)
    entries = []
    for lay in protocol.rx_layouts:
        carries = Carries(0)
        if lay.position >= 0:
            carries |= Carries.COUNTER if lay.counter_spec is not None else Carries.ANGLE
        if lay.velocity >= 0:
            carries |= Carries.VELOCITY
        if lay.steering_angle >= 0:
            carries |= Carries.STEERING
        if lay.kind is FeedbackKind.HEARTBEAT:
            carries |= Carries.HEARTBEAT
        checks = [FrameError.BAD_DLC]
        if lay.crc is not None:
            checks.append(FrameError.CRC)
        if lay.checked or lay.signals is None:
            checks.append(FrameError.RANGE)
        if lay.counter >= 0:
            checks.append(FrameError.COUNTER)
        if lay.kind is FeedbackKind.ENCODER and math.isfinite(max_speed):
            checks.append(IMPLAUSIBLE)
        entries.append(RxPlan(lay.key, lay.name, lay.wheel, model.wheels[lay.wheel].name, lay.kind, carries,
                              lay.wheel in measured, tuple(checks), lay))
    hb = tuple(any(e.wheel == i and e.kind is FeedbackKind.HEARTBEAT for e in entries)
               for i in range(model.n_wheels))
    mixed = tuple(any(e.wheel == i and e.velocity_only for e in entries) and
                  any(e.wheel == i and e.carries.position for e in entries) for i in range(model.n_wheels))
    return FeedbackPlan(protocol, model, max_speed, tuple(entries), MappingProxyType({e.key: e for e in entries}),
                        measured, hb, mixed)
