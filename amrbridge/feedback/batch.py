"""The batch executor: the feedback plan and the step rule over a whole log at once, with numpy.

:func:`run` takes every frame of a log as arrays (:class:`amrbridge.can.candump.Frames`) and executes the
same :class:`~amrbridge.feedback.plan.FeedbackPlan` the per-frame handlers execute: per receive id, in one
batch, the checks (DLC, CRC with the layout's CRC register, signal ranges from the layouts' bounds, rolling
counters, plausibility against the plan's ``max_speed``), the decode (numpy views from the public
:class:`~amrbridge.can.protocol.layouts.SignalLayout` of each signal) and the wheel samples; then the step
rule of :mod:`amrbridge.feedback.estimator` over all sets, forward kinematics and
:func:`~amrbridge.odometry.integrate_many`. Every expression is the per-frame handler's, in the same order,
so stamps, wheel speeds and twists come out bit for bit equal and poses to round-off (integrate_many sums
in one pass where the handler integrates step by step).

Where a log needs what only a frame-by-frame run can decide, :func:`run` raises :class:`NotApplicable`
(the reason in its message) instead of guessing, and the caller runs the per-frame pipeline. That is:

- a frame the per-frame pipeline would refuse (bad DLC, CRC, range, rolling counter, implausible): it must
  count it, and a refused frame changes the pairing of samples;
- a set that is not one sample of every measured wheel, a sample carried into the next set, or a set less
  than ``MIN_STEP`` after the previous (lost frames, irregular order, clock steps);
- position frames missing in the middle of a wheel's feedback (a wheel with both: speed integration
  between position frames);
- a drive with steerable or unmeasured wheels (steering headings per step; sets without them), weights;
- a message layout the fast decoder does not cover, more than one position or speed-only message per wheel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from amrbridge.can.fastdecode import CRC8_SAE_J1850_TABLE
from amrbridge.can.protocol.records import EXT_FLAG, TAU, FeedbackKind, FrameError
from amrbridge.feedback.estimator import HISTORY
from amrbridge.feedback.plan import FeedbackPlan, RxPlan
from amrbridge.feedback.rules import CARRY, JUMP_WINDOW, MIN_STEP
from amrbridge.kinematics.wheels import WheelType
from amrbridge.odometry import Integration, Pose2D, integrate_many

if TYPE_CHECKING:
    from amrbridge.can.candump import Frames

__all__ = ["BatchResult", "NotApplicable", "check_plan", "run", "signal_values"]

_CRC_TABLE = np.array(CRC8_SAE_J1850_TABLE, dtype=np.uint8)


class NotApplicable(Exception):
    """The batch executor cannot promise the per-frame pipeline's result for this log; ``str(exc)`` says why."""


@dataclass(frozen=True)
class BatchResult:
    """What the per-frame pipeline would have produced: one entry per step in ``t`` (step time [s]), ``pose``
    ((steps + 1) × 3: the origin, then the pose after each step), ``twist`` (vx, vy, wz per step); ``used``
    frames consumed (every frame of a plan id), ``frames`` in the log."""

    t: np.ndarray
    pose: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    wz: np.ndarray
    frames: int
    used: int

    @property
    def final(self) -> Pose2D:
        return Pose2D(float(self.pose[-1, 0]), float(self.pose[-1, 1]), float(self.pose[-1, 2]))


def check_plan(plan: FeedbackPlan) -> None:
    """NotApplicable for a drive or a mapping the batch executor does not run (before reading any log)."""
    model = plan.model
    if any(w.type is WheelType.STEERABLE for w in model.wheels) or not model.fixed_geometry:
        raise NotApplicable(f"{model.name}: steered drive (the heading of each step needs the steering frames)")
    if len(plan.measured) != model.n_wheels:
        raise NotApplicable("a wheel without feedback, or a castor")
    for wheel in range(model.n_wheels):
        enc = [e for e in plan.wheel_entries(wheel) if e.kind is FeedbackKind.ENCODER]
        if sum(e.carries.position for e in enc) > 1 or sum(e.velocity_only for e in enc) > 1:
            raise NotApplicable(f"wheel {model.wheels[wheel].name}: more than one position or speed-only message")
        if not enc:
            raise NotApplicable(f"wheel {model.wheels[wheel].name}: no encoder feedback")
    for e in plan.entries:
        if e.layout.signals is None or e.layout.length > 8:
            raise NotApplicable(f"{e.name}: a layout the batch decoder does not cover")
        if e.kind is FeedbackKind.STEERING:
            raise NotApplicable(f"{e.name}: steering feedback")


def run(frames: Frames, plan: FeedbackPlan, integration: Integration = Integration.EXACT) -> BatchResult:
    """The plan over every frame of a log (file order). Raises NotApplicable (see the module docstring)."""
    check_plan(plan)
    key = frames.arbitration_id | np.where(frames.extended, EXT_FLAG, 0)
    entries = sorted(plan.entries, key=lambda e: e.key)
    keys = np.array([e.key for e in entries], dtype=np.int64)
    at = np.minimum(np.searchsorted(keys, key), len(keys) - 1)
    entry_of = np.where(keys[at] == key, at, -1)
    used = int(np.count_nonzero(entry_of >= 0))
    per_wheel: list[dict[str, tuple[RxPlan, np.ndarray, _Values]]] = [{} for _ in plan.model.wheels]
    for j, e in enumerate(entries):
        idx = np.flatnonzero(entry_of == j)
        if not len(idx):
            continue
        values = _checked(e, frames, idx, plan.max_speed)
        if e.kind is FeedbackKind.ENCODER:
            per_wheel[e.wheel]["position" if e.carries.position else "speed"] = (e, idx, values)
    samples = [_samples(plan, w, per_wheel[w], frames.stamp) for w in range(plan.model.n_wheels)]
    t, speeds, dt = _steps(samples)
    twist = _forward(plan, speeds)
    pose = integrate_many(Pose2D(), np.column_stack(twist), dt, integration) if len(t) else np.zeros((1, 3))
    return BatchResult(t, pose, *twist, frames=len(frames.stamp), used=used)


# ---------------------------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class _Values:
    """What the wheel samples need of one receive id's frames: the position signal's physical value (None:
    none), the wheel speed [rad/s] (None: none)."""

    position: np.ndarray | None
    speed: np.ndarray | None


def _checked(e: RxPlan, frames: Frames, idx: np.ndarray, max_speed: float) -> _Values:
    """The frames ``idx`` of receive id ``e``, checked as its plan says."""
    lay = e.layout
    if np.any(frames.dlc[idx] != lay.length):
        raise NotApplicable(f"{e.name}: a frame whose DLC is not {lay.length} (bad_dlc)")
    rows = frames.data[idx]
    if lay.crc is not None:
        crc = np.full(len(rows), lay.crc_init, dtype=np.uint8)
        for j in range(lay.length - 1):
            crc = _CRC_TABLE[crc ^ rows[:, j]]
        crc ^= 0xFF
        if int(crc[0]) != lay.crc(bytes(rows[0, :lay.length])):
            raise NotApplicable(f"{e.name}: the batch CRC disagrees with the protocol's")
        if np.any(crc != rows[:, lay.length - 1]):
            raise NotApplicable(f"{e.name}: a CRC error (crc)")
    signals = lay.signals
    assert signals is not None  # the plan took only layouts the batch decoder covers
    values: dict[int, np.ndarray] = {}

    def value(i: int) -> np.ndarray:
        if i not in values:
            values[i] = signal_values(e, rows, i)
        return values[i]

    for s in lay.checked:
        v = value(signals.index(s))
        assert s.bounds is not None  # lay.checked: the signals with bounds
        lo, hi = s.bounds
        if not np.all((lo <= v) & (v <= hi)):  # also NaN
            raise NotApplicable(f"{e.name}: {s.name} out of its DBC range (range)")
    if lay.counter >= 0 and len(rows) > 1:
        c = value(lay.counter)
        if np.any((c[1:] - c[:-1]) % lay.counter_modulus != 1):
            raise NotApplicable(f"{e.name}: the rolling counter does not advance by one (counter)")
    speed = None
    if lay.velocity >= 0:
        speed = value(lay.velocity) * lay.velocity_factor
        if not np.all(np.abs(speed) <= max_speed):
            raise NotApplicable(f"{e.name}: a speed beyond {max_speed} rad/s or NaN (implausible)")
    return _Values(value(lay.position) if lay.position >= 0 else None, speed)


def signal_values(e: RxPlan, rows: np.ndarray, i: int) -> np.ndarray:
    """Physical values of signal ``i`` (of the decoded tuple) of receive id ``e`` in every row of ``rows``
    (frames × 8 payload bytes), as the generated decoder computes them: the raw field from its
    :class:`SignalLayout` (numpy dtype = its struct code), then ``raw * scale + offset``. The first and last
    rows are cross-checked against the decoder itself (NotApplicable if they differ)."""
    signals = e.layout.signals
    assert signals is not None  # the plan took only layouts the batch decoder covers
    s = signals[i]
    if s.code is not None and not (s.size == 8 and not s.is_float):  # a field; int64 beyond float64's 2**53: not here
        raw = np.ndarray((len(rows),), np.dtype((s.order or "") + s.code), buffer=rows, offset=s.byte,
                         strides=(rows.strides[0],))
        raw = raw.astype(np.float64 if s.is_float else np.int64)
    elif s.code is None:  # not s.is_field
        raw = (rows[:, s.byte].astype(np.int64) >> s.shift) & ((1 << s.length) - 1)
        if s.signed:
            sign = 1 << (s.length - 1)
            raw = (raw ^ sign) - sign
    else:
        raise NotApplicable(f"{e.name}: signal {s.name} is a 64-bit integer")
    value = raw if s.identity else raw * s.scale + s.offset
    for r in (0, -1):
        try:
            want = e.layout.unpack(bytes(rows[r, :e.layout.length]))[i]
        except FrameError as exc:  # another checked signal of this frame, not yet looked at
            raise NotApplicable(f"{exc} ({exc.reason})") from None
        if not (value[r] == want or (math.isnan(want) and math.isnan(value[r]))):
            raise NotApplicable(f"{e.name}: batch decode of {s.name} disagrees with the decoder")
    return value


# ---------------------------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class _Samples:
    """One wheel's samples in log order: frame index, stamp, angle φ."""

    index: np.ndarray
    stamp: np.ndarray
    angle: np.ndarray


def _samples(plan: FeedbackPlan, wheel: int, feeds: dict, stamps: np.ndarray) -> _Samples:
    """The wheel's samples (the estimator's rule for wheel samples, see its module docstring)."""
    position, speed = feeds.get("position"), feeds.get("speed")
    both = plan.mixed[wheel]
    empty = _Samples(np.empty(0, np.int64), np.empty(0), np.empty(0))
    max_speed = plan.max_speed
    if not both:
        if position is not None:
            e, idx, values = position
            return _position_track(e, idx, values, stamps[idx], 0.0, max_speed)
        if speed is not None:
            e, idx, values = speed
            return _speed_track(idx, stamps[idx], values.speed, 0.0)
        return empty
    # position and speed-only frames: speed integration until the first position frame, then position only
    p_idx = position[1] if position is not None else np.empty(0, np.int64)
    s_idx = speed[1] if speed is not None else np.empty(0, np.int64)
    if position is None or not len(p_idx):
        if speed is None:
            return empty
        e, idx, values = speed
        return _speed_track(idx, stamps[idx], values.speed, 0.0)
    first = p_idx[0]
    before = s_idx < first
    after = s_idx[~before]
    if len(after):  # every speed frame after the first position frame must follow a position frame
        previous = np.searchsorted(p_idx, after) - 1  # the position frames before each
        followed = np.concatenate(([True], np.searchsorted(p_idx, after[1:]) - 1 > previous[:-1]))
        if not np.all(followed):
            raise NotApplicable(f"wheel {plan.model.wheels[wheel].name}: position frames missing mid-log "
                                "(speed integration between position frames)")
    e_p, _, p_values = position
    if speed is not None and np.any(before):
        v = speed[2].speed[before]
        head = _speed_track(s_idx[before], stamps[s_idx[before]], v, 0.0)
        # anchored where the speed took the wheel: the latest speed (the position frame's own, if it has one)
        velocity = p_values.speed[0] if p_values.speed is not None else v[-1]
        anchor = head.angle[-1] + velocity * (stamps[first] - head.stamp[-1])
        tail = _position_track(e_p, p_idx, p_values, stamps[p_idx], anchor, max_speed, baseline=False)
        return _Samples(np.concatenate((head.index, tail.index)), np.concatenate((head.stamp, tail.stamp)),
                        np.concatenate((head.angle, tail.angle)))
    return _position_track(e_p, p_idx, p_values, stamps[p_idx], 0.0, max_speed)


def _position_track(e: RxPlan, idx: np.ndarray, values: _Values, stamp: np.ndarray, start: float,
                    max_speed: float, *, baseline: bool = True) -> _Samples:
    """Position samples: the first frame the baseline (``baseline``) or an anchor at ``start`` (not a sample),
    then φ continued by each change of the position (the handler's tick unwrapping / angle difference)."""
    lay = e.layout
    value = values.position
    assert value is not None  # a position feed
    spec = lay.counter_spec
    if spec is None:  # an angle: Δ of (value × factor)
        reading = value * lay.position_factor
        delta = reading[1:] - reading[:-1]
    else:
        if value.dtype.kind != "i" or spec.bits > 62:
            raise NotApplicable(f"{e.name}: tick counter not a small integer")
        d = (value[1:] - value[:-1]) & ((1 << spec.bits) - 1)  # the shortest way round
        d = np.where(d >> (spec.bits - 1), d - (1 << spec.bits), d)
        delta = spec.direction * d * TAU / spec.ticks_per_wheel_rev
    if math.isfinite(max_speed):
        window = np.diff(stamp)
        window = np.where(window > JUMP_WINDOW, window, JUMP_WINDOW)
        if not np.all(np.abs(delta) <= 2.0 * max_speed * window):
            raise NotApplicable(f"{e.name}: a position step faster than {max_speed} rad/s (implausible)")
    angle = np.cumsum(np.concatenate(([start], delta)))
    if baseline:
        return _Samples(idx, stamp, angle)
    return _Samples(idx[1:], stamp[1:], angle[1:])


def _speed_track(idx: np.ndarray, stamp: np.ndarray, speed: np.ndarray, start: float) -> _Samples:
    """Speed-only samples: the first the baseline, then the trapezoid of the speed between frames."""
    step = 0.5 * (speed[:-1] + speed[1:]) * (stamp[1:] - stamp[:-1])
    return _Samples(idx, stamp, np.cumsum(np.concatenate(([start], step))))


# ---------------------------------------------------------------------------------------------- steps
def _steps(samples: list[_Samples]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The step rule over every set: (step times, sets × wheels speeds, dts)."""
    n = len(samples)
    none = (np.empty(0), np.empty((0, n)), np.empty(0))
    if any(not len(s.index) for s in samples):
        return none  # a wheel never reported: no clock
    if any(np.any(np.diff(s.stamp) <= 0) for s in samples):
        raise NotApplicable("a wheel's stamps do not increase (a clock step, or duplicated frames)")
    # the clock starts at the latest baseline, at the first sample after which every wheel's track reaches it
    t0 = max(float(s.stamp[0]) for s in samples)
    reach = [int(np.searchsorted(s.stamp, t0)) for s in samples]  # each wheel's first sample at or after t0
    if any(k == len(s.stamp) for s, k in zip(samples, reach, strict=True)):
        return none
    start = max(int(s.index[k]) for s, k in zip(samples, reach, strict=True))
    last = [int(np.searchsorted(s.index, start, side="right")) - 1 for s in samples]  # latest sample then
    base = np.empty(n)
    first = np.empty(n, dtype=np.int64)  # each wheel's sample in the first set
    for i, (s, k) in enumerate(zip(samples, last, strict=True)):
        t, p = s.stamp[k], s.angle[k]
        base[i], first[i] = p, k + 1
        if t > t0:
            tp, pp = s.stamp[k - 1], s.angle[k - 1]  # k ≥ 1: the baseline is at or before t0
            if tp > t0:  # reported twice since t0: the samples around it, from the estimator's history
                b = int(np.searchsorted(s.stamp, t0, side="right"))
                if k - b > HISTORY - 2:  # the estimator keeps the latest HISTORY samples
                    raise NotApplicable("more samples of a wheel before the clock's start than the estimator keeps")
                (ta, pa), (tb, pb) = (s.stamp[b - 1], s.angle[b - 1]), (s.stamp[b], s.angle[b])
                tp, pp = t0, pa + (pb - pa) * ((t0 - ta) / (tb - ta))
            base[i] = pp + (p - pp) * ((t0 - tp) / (t - tp))
            if t - t0 >= CARRY * (t - tp):  # already a sample of the first set
                first[i] = k
    sets = min(len(s.index) - f for s, f in zip(samples, first, strict=True))
    if sets <= 0:
        return none
    nums = first[None, :] + np.arange(sets)[:, None]  # sets × wheels: each wheel's sample number in each set
    index = np.stack([s.index[nums[:, i]] for i, s in enumerate(samples)], axis=1)
    # set j is complete at its last sample; every sample of set j + 1 must come after that
    if sets > 1 and np.any(index[1:] <= index[:-1].max(axis=1)[:, None]):
        raise NotApplicable("a set without one sample of every wheel (lost frames, or irregular order)")
    stamp = np.stack([s.stamp[nums[:, i]] for i, s in enumerate(samples)], axis=1)
    angle = np.stack([s.angle[nums[:, i]] for i, s in enumerate(samples)], axis=1)
    prev_stamp = np.stack([s.stamp[nums[:, i] - 1] for i, s in enumerate(samples)], axis=1)
    prev_angle = np.stack([s.angle[nums[:, i] - 1] for i, s in enumerate(samples)], axis=1)
    carried = first == np.array(last)  # its track runs from the start's base to that sample
    prev_stamp[0, carried], prev_angle[0, carried] = t0, base[carried]
    t = stamp.min(axis=1)
    dt = np.diff(t, prepend=t0)
    if not np.all(dt >= MIN_STEP):
        raise NotApplicable(f"two sets closer than MIN_STEP = {MIN_STEP} s (or time going backwards)")
    later = stamp > t[:, None]
    if np.any(later & (prev_stamp > t[:, None])):
        raise NotApplicable("a wheel reported twice since a step's time")
    interval = np.where(later, stamp - prev_stamp, 1.0)
    if np.any(later & (stamp - t[:, None] >= CARRY * interval)):
        raise NotApplicable("a sample carried into the next set")
    aligned = np.where(later, prev_angle + (angle - prev_angle) * ((t[:, None] - prev_stamp) / interval), angle)
    bases = np.vstack((base, aligned[:-1]))
    return t, (aligned - bases) / dt[:, None], dt


def _forward(plan: FeedbackPlan, speeds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DriveModel.forward_fixed on every row, the same sums in the same order (so bit for bit equal): it is
    linear, and its gains are forward_fixed of the unit speed vectors."""
    model = plan.model
    n = speeds.shape[1]
    gains = [model.forward_fixed([1.0 if j == i else 0.0 for j in range(n)])[:3] for i in range(n)]
    out = []
    for axis in range(3):
        acc = np.zeros(len(speeds))
        for i in range(n):
            acc = acc + gains[i][axis] * speeds[:, i]
        out.append(acc)
    if not all(np.all(np.isfinite(v)) for v in out):
        raise NotApplicable("a non-finite twist (the per-frame path raises on it)")
    return out[0], out[1], out[2]
