"""The fused per-frame path: one closure per consumed encoder message does decode → rolling-counter check →
the estimator's wheel update, with no Feedback tuple and no keyword call in between.

Pure (no I/O, no clocks). ``encoder_handlers(protocol, checker, estimator, last_rx)`` returns
``{key: handle}`` for the ENCODER messages of the protocol (key = arbitration id | EXT_FLAG for 29-bit ids);
``handle(data, timestamp, now)`` returns the :class:`~amrbridge.estimator.OdometryStep` the frame completes
(or None) and sets ``last_rx[wheel] = now``, or raises exactly what the generic path raises for the same
frame — :class:`~amrbridge.can.protocol.FrameError` (same reason, same message) or
:class:`~amrbridge.estimator.ImplausibleFeedback` — after the same state changes.

The generic path stays the reference: ``checker.check(protocol.decode(...))`` then ``Estimator.on_encoder``.
This module mirrors them line by line (it reads the same :class:`~amrbridge.can.protocol.RxLayout` table as
the generic decoder and updates the same CounterChecker list and Estimator / WheelState fields), and
``tests/test_fused_path.py`` feeds both identical frame streams for every config and compares everything.
Heartbeat and steering frames, and unknown ids, are not handled here: the caller uses the generic path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, MutableSequence

from amrbridge.can.fastdecode import RangeViolation
from amrbridge.can.protocol import TAU, CounterChecker, FeedbackKind, FrameError, Protocol, RxLayout
from amrbridge.estimator import JUMP_WINDOW, Estimator, ImplausibleFeedback, OdometryStep

Handler = Callable[[bytes, float, float], "OdometryStep | None"]

__all__ = ["Handler", "encoder_handlers"]


def encoder_handlers(protocol: Protocol, checker: CounterChecker, estimator: Estimator,
                     last_rx: MutableSequence[float]) -> dict[int, Handler]:
    """One fused handler per ENCODER rx message of ``protocol`` (see the module docstring). A custom mapping
    whose encoder message also carries the heartbeat's state or error code (no shipped profile does) stays on
    the generic path."""
    return {lay.key: _handler(protocol, lay, checker, estimator, last_rx) for lay in protocol.rx_layouts
            if lay.kind is FeedbackKind.ENCODER and lay.state < 0 and lay.error_code < 0}


def _handler(protocol: Protocol, lay: RxLayout, checker: CounterChecker, est: Estimator,
             last_rx: MutableSequence[float]) -> Handler:
    # ---- decode (Protocol._rx_handler)
    unpack, length, crc, error = lay.unpack, lay.length, lay.crc, lay.error
    BAD_DLC, CRC, RANGE = FrameError.BAD_DLC, FrameError.CRC, FrameError.RANGE  # noqa: N806
    i_pos, k_pos, i_vel, k_vel = lay.position, lay.position_factor, lay.velocity, lay.velocity_factor
    flags = lay.flags
    has_pos, has_vel = i_pos >= 0, i_vel >= 0
    # ---- rolling counter (CounterChecker.check)
    source, i_cnt = lay.source, lay.counter
    counters = checker.last_counters  # the checker's own list (reset() clears it in place)
    modulus = protocol.rx_messages[source].counter_modulus if i_cnt >= 0 else None  # as CounterChecker
    span = 1 + checker.allowed_skips
    counter_error = checker.error
    # ---- wheel update (Estimator.on_encoder)
    wheel = lay.wheel
    w = est.wheels[wheel]
    name = w.name
    spec = lay.counter_spec
    counted = spec is not None
    if counted:
        bits, direction, ticks = spec.bits, spec.direction, spec.ticks_per_wheel_rev
        mask, top, half = (1 << bits) - 1, 1 << bits, bits - 1
    # the estimator's own state, read and written as on_encoder does (this module is its fused twin)
    measured = est._is_measured[wheel]
    n_measured = len(est._measured)
    step = est._step
    inf = math.inf

    def handle(data: bytes, stamp: float, now: float) -> OdometryStep | None:
        if len(data) != length:
            raise error(BAD_DLC, f"expected {length} data bytes, got {len(data)}")
        if crc is not None and crc(data) != data[-1]:
            raise error(CRC, f"CRC 0x{data[-1]:02X} != computed 0x{crc(data):02X}")
        try:
            v = unpack(data)
        except RangeViolation as e:
            raise error(RANGE, str(e), e.name) from None
        status = 0
        for i, bit in flags:
            if v[i]:
                status |= bit
        if modulus is not None:
            c = v[i_cnt]
            last = counters[source]
            counters[source] = c
            if last is not None and not 1 <= (c - last) % modulus <= span:
                raise counter_error(source, last, c)
        # -- the wheel
        max_speed = est.max_speed
        velocity = v[i_vel] * k_vel if has_vel else None
        if velocity is not None and not abs(velocity) <= max_speed:  # also NaN
            raise ImplausibleFeedback(f"wheel '{name}': speed {velocity!r} rad/s beyond {max_speed}")
        w.status = status
        w.frames += 1
        previous_velocity = w.velocity
        if velocity is not None:
            w.velocity = velocity
        if counted:
            raw = v[i_pos]
            last_raw = w.last_raw
            first = last_raw is None
            if not first:
                d = (raw - last_raw) & mask
                if d >> half:
                    d -= top
                delta = direction * d * TAU / ticks
            w.last_raw = raw
        elif has_pos:
            position = v[i_pos] * k_pos
            last_position = w.last_position
            first = last_position is None
            if not first:
                delta = position - last_position
            w.last_position = position
        else:
            if w.last_raw is not None or w.last_position is not None:
                last_rx[wheel] = now
                return None  # velocity-only frame of a wheel whose position comes in another frame
            first = w.last_stamp is None
            if not first:
                delta = 0.5 * (previous_velocity + w.velocity) * (stamp - w.last_stamp)
        last_stamp = w.last_stamp
        w.last_stamp = stamp
        if not first and -inf < max_speed < inf:
            window = JUMP_WINDOW
            if last_stamp is not None and stamp - last_stamp > JUMP_WINDOW:
                window = stamp - last_stamp
            if not abs(delta) <= 2.0 * max_speed * window:
                raise ImplausibleFeedback(f"wheel '{name}': position step {delta!r} rad in {window:.3f} s "
                                          f"is faster than {max_speed} rad/s; re-baselined")
        if first:
            if measured and not w.baselined:
                w.baselined = True
                est._baselined += 1
                est._baseline_stamp = max(est._baseline_stamp, stamp)
                if est._baselined == n_measured:
                    est._last_step_stamp = est._baseline_stamp
            last_rx[wheel] = now
            return None
        w.position += delta
        w.pending += delta
        if measured and not w.fresh:
            w.fresh = True
            est._missing -= 1
        if stamp > est._set_stamp:
            est._set_stamp = stamp
        if est._missing <= 0:
            out = step()
            last_rx[wheel] = now
            return out
        last_rx[wheel] = now
        return None

    return handle
