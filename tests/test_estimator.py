"""``amrbridge.estimator``: baselining, complete sets, counter wrap-around, velocity-only feedback,
rebaseline after a reconnect, steering feedback."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from amrbridge.can.protocol import CounterSpec
from amrbridge.config import load_config
from amrbridge.estimator import MIN_STEP, Estimator, OdometryStep
from amrbridge.odometry import Integration, Pose2D, Twist2D, integrate

CFG = Path(__file__).resolve().parents[1] / "config"
TAU = 2 * math.pi
TICKS = 4096.0
SPEC = CounterSpec(bits=32, signed=True, ticks_per_wheel_rev=TICKS, direction=1)  # amr_drive ENC_FB_n
DT = 0.01
TWIST = np.array([0.5, 0.0, 0.3])


@pytest.fixture(scope="module")
def diff():
    return load_config(CFG / "differential.yaml").drive.model


@pytest.fixture(scope="module")
def steered():
    return load_config(CFG / "steered.yaml").drive.model


def raw_of(angle: float, offset: int = 0) -> int:
    """The signed 32-bit count of a wheel angle [rad], as the firmware sends it (wrapped)."""
    n = (round(angle * TICKS / TAU) + offset) & 0xFFFFFFFF
    return n - (1 << 32) if n >= 1 << 31 else n


def counts(est: Estimator, stamp: float, angles, offsets=(0, 0)) -> list[OdometryStep | None]:
    return [est.on_encoder(i, stamp, raw_count=raw_of(a, o), counter_spec=SPEC)
            for i, (a, o) in enumerate(zip(angles, offsets, strict=True))]


def since_clock_start(steps: list[OdometryStep]) -> float:
    """The time the steps integrate over: from the stamp that started the estimator's clock to the last
    step (the baseline frames or the first complete set after them; see the known issue at the end)."""
    return steps[-1].stamp - (steps[0].stamp - steps[0].dt)


def drive(est: Estimator, speeds, n: int, t0: float = 0.0, a0=None, offsets=(0, 0)):
    """n periods of constant wheel speeds from wheel angles a0 at t0; returns the steps and the angles."""
    a0 = np.zeros(len(speeds)) if a0 is None else np.asarray(a0, dtype=float)
    steps = []
    for k in range(n):
        steps += [s for s in counts(est, t0 + k * DT, a0 + np.asarray(speeds) * k * DT, offsets) if s]
    return steps, a0 + np.asarray(speeds) * (n - 1) * DT


def test_first_frame_only_baselines(diff):
    est = Estimator(diff)
    # a huge raw count on the first frame: only the baseline, no travel
    assert est.on_encoder(0, 1.0, raw_count=123_456_789, counter_spec=SPEC) is None
    assert est.on_encoder(1, 1.0, raw_count=-987_654_321, counter_spec=SPEC) is None
    assert [w.position for w in est.wheels] == [0.0, 0.0] and [w.pending for w in est.wheels] == [0.0, 0.0]
    assert [w.last_raw for w in est.wheels] == [123_456_789, -987_654_321]
    assert not any(w.fresh for w in est.wheels)
    assert est.pose == Pose2D() and est.seq == 0


def test_a_complete_set_triggers_a_step(diff):
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    counts(est, 0.0, [0.0, 0.0])  # baseline
    assert counts(est, DT, speeds * DT)[0] is None  # the left wheel alone does not complete a set
    seq = est.seq
    # the left wheel alone, even twice, is not a complete set
    assert est.on_encoder(0, 2 * DT - 0.001, raw_count=raw_of(speeds[0] * (2 * DT - 0.001)), counter_spec=SPEC) is None
    assert est.on_encoder(0, 2 * DT, raw_count=raw_of(speeds[0] * 2 * DT), counter_spec=SPEC) is None
    step = est.on_encoder(1, 2 * DT, raw_count=raw_of(speeds[1] * 2 * DT), counter_spec=SPEC)
    assert isinstance(step, OdometryStep)
    assert (step.seq, step.stamp, step.dt) == (seq + 1, 2 * DT, pytest.approx(DT))
    # one step of 10 ms: the speeds are quantised to a tick per step (q/dt = 0.15 rad/s per wheel)
    q = TAU / TICKS / DT
    assert np.all(np.abs(step.wheel_speeds - speeds) <= q)
    assert step.residual < 1e-12  # a differential drive's two wheels are always consistent
    assert step.pose == est.pose and est.pose.x > 0


def test_steps_follow_the_twist(diff):
    est = Estimator(diff, Integration.EXACT)
    speeds = diff.inverse(TWIST).wheel_speeds
    steps, _ = drive(est, speeds, 302)
    assert len(steps) in (300, 301)  # 302 sets: one baselines (and one starts the clock, today)
    assert [s.seq for s in steps] == list(range(1, len(steps) + 1))
    assert all(s.dt == pytest.approx(DT) for s in steps)
    want = integrate(Pose2D(), Twist2D(*TWIST), since_clock_start(steps))
    # wheel angles telescope: ≤ one tick per wheel end to end (see tests/test_replay.py for the bound)
    q = TAU / TICKS
    r, d = diff.wheels[0].radius, diff.wheels[0].l
    assert abs(est.pose.theta - want.theta) <= r * q / d
    assert math.hypot(est.pose.x - want.x, est.pose.y - want.y) <= 0.5 * 3.0 * r * q / d + r * q * 2
    assert est.twist.vx == pytest.approx(TWIST[0], abs=r * q / DT)


def test_counter_wrap_around_gives_no_jump(diff):
    speeds = diff.inverse(TWIST).wheel_speeds
    plain = Estimator(diff)
    drive(plain, speeds, 60)
    wrapped = Estimator(diff)
    # the left counter starts 300 ticks below +2**31 and wraps to -2**31 after ~0.4 s; the right one at -2**31
    offsets = (2**31 - 300, -(2**31))
    steps, _ = drive(wrapped, speeds, 60, offsets=offsets)
    raws = [raw_of(speeds[0] * k * DT, offsets[0]) for k in range(60)]
    assert raws[0] > 2**31 - 400 and raws[-1] < -(2**31) + 2000  # it did wrap
    assert wrapped.pose == plain.pose
    assert max(abs(s.twist.vx - TWIST[0]) for s in steps) < 0.05  # no step saw a 2**32-tick jump


def test_velocity_only_feedback(diff):
    # VESC STATUS: ERPM only, no position: the travel is speed × time since the wheel's previous frame
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    steps = [s for k in range(102) for i in (0, 1) if (s := est.on_encoder(i, k * DT, velocity=float(speeds[i])))]
    assert len(steps) in (100, 101)
    want = integrate(Pose2D(), Twist2D(*TWIST), since_clock_start(steps))
    assert (est.pose.x, est.pose.y, est.pose.theta) == pytest.approx((want.x, want.y, want.theta), abs=1e-12)
    assert (est.twist.vx, est.twist.wz) == pytest.approx((TWIST[0], TWIST[2]), abs=1e-12)


def test_position_feedback_without_counter(diff):
    # ODrive Pos_Estimate: an absolute angle [rad], no wrap
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    steps = [s for k in range(52) for i in (0, 1)
             if (s := est.on_encoder(i, k * DT, position=1000.0 + speeds[i] * k * DT, velocity=float(speeds[i])))]
    want = integrate(Pose2D(), Twist2D(*TWIST), since_clock_start(steps))
    assert (est.pose.x, est.pose.y, est.pose.theta) == pytest.approx((want.x, want.y, want.theta), abs=1e-9)


def test_rebaseline_prevents_a_jump_after_a_reconnect(diff):
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    _, angles = drive(est, speeds, 50)
    before, seq = est.pose, est.seq
    # the drives reboot: their counters restart far away (and the wheels moved while the bus was down)
    est.rebaseline()
    assert all(w.last_raw is None and w.pending == 0.0 for w in est.wheels)
    restart = (10_000_000, -5_000_000)
    counts(est, 2.0, angles + 7.0, restart)  # baseline again: nothing moves
    counts(est, 2.0 + DT, angles + 7.0, restart)  # standing still (the clock runs again)
    assert est.pose == before and est.seq >= seq
    steps, _ = drive(est, speeds, 50, t0=2.0 + 2 * DT, a0=angles + 7.0, offsets=restart)
    assert len(steps) == 50 and all(s.dt == pytest.approx(DT) for s in steps)
    moved = math.hypot(est.pose.x - before.x, est.pose.y - before.y)
    assert moved == pytest.approx(0.5 * 49 * DT, rel=0.01)  # 0.5 m/s for 49 periods (a chord), not 10**7 ticks


def test_without_rebaseline_a_reconnect_jumps(diff):
    # the control case: the same counters without rebaseline() give one absurd step
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    _, angles = drive(est, speeds, 5)
    step = [s for s in counts(est, 5 * DT, angles, (10_000_000, -5_000_000)) if s][0]
    assert abs(step.twist.vx) > 100


def test_sets_with_the_same_stamp_keep_their_travel(diff):
    est = Estimator(diff)
    counts(est, 0.0, [0.0, 0.0])
    counts(est, DT, [0.0, 0.0])
    a = 100 * TAU / TICKS
    assert counts(est, DT + MIN_STEP / 10, [a, a]) == [None, None]  # too short a step: merged into the next
    step = [s for s in counts(est, 2 * DT, [2 * a, 2 * a]) if s][0]
    assert step.dt == pytest.approx(DT)
    assert step.wheel_speeds == pytest.approx([2 * a / DT] * 2)


def test_steering_feedback_is_used(steered):
    # three steerable wheels (CROMSCI): FK needs the measured headings; IK gives speeds and headings
    twist = np.array([0.2, -0.3, 0.5])
    inv = steered.inverse(twist, np.zeros(3))
    spec = CounterSpec(32, True, TICKS, 1)

    def run(with_steering: bool) -> Estimator:
        est = Estimator(steered)
        for k in range(12):
            t = k * DT
            for i in range(3):
                if with_steering:
                    est.on_steering(i, t, float(inv.steering[i]))
                est.on_encoder(i, t, raw_count=raw_of(inv.wheel_speeds[i] * t), counter_spec=spec)
        return est

    est = run(True)
    assert est.seq in (10, 11)
    assert [w.steering for w in est.wheels] == pytest.approx(list(inv.steering))
    assert est.twist.vx == pytest.approx(0.2, abs=0.02)
    assert est.twist.vy == pytest.approx(-0.3, abs=0.02)
    assert est.twist.wz == pytest.approx(0.5, abs=0.05)
    assert est.last.residual < 0.02  # consistent wheels, up to the tick quantisation
    blind = run(False)  # the same encoders read with the wheels assumed at heading 0: wrong and inconsistent
    assert abs(blind.twist.vy - (-0.3)) > 0.1 or blind.last.residual > 0.05


def test_unmeasured_wheel_does_not_hold_up_a_set(diff):
    # a wheel that is not measured never has to report: a set is complete without it
    from dataclasses import replace

    from amrbridge.kinematics.model import DriveModel

    wheels = (diff.wheels[0], diff.wheels[1], replace(diff.wheels[1], name="spare", measured=False))
    est = Estimator(DriveModel(wheels=wheels))
    counts(est, 0.0, [0.0, 0.0])
    counts(est, DT, [0.1, 0.1])
    assert [s for s in counts(est, 2 * DT, [0.2, 0.2]) if s]


# ---------------------------------------------------------------------------------------------- regressions
def test_motion_of_the_first_period_is_kept(diff):
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    drive(est, speeds, 101)
    want = integrate(Pose2D(), Twist2D(*TWIST), 100 * DT)
    assert est.pose.theta == pytest.approx(want.theta, abs=TAU / TICKS)


def test_velocity_frames_of_a_position_tracked_wheel_add_nothing(diff):
    est = Estimator(diff)
    speeds = diff.inverse(TWIST).wheel_speeds
    for k in range(52):
        for i in (0, 1):
            est.on_encoder(i, k * DT, velocity=float(speeds[i]))  # STATUS: ERPM
            est.on_encoder(i, k * DT + 1e-4, raw_count=raw_of(speeds[i] * k * DT), counter_spec=SPEC)  # STATUS_5
    want = integrate(Pose2D(), Twist2D(*TWIST), 50 * DT)
    assert est.pose.theta == pytest.approx(want.theta, abs=0.01)


def test_implausible_feedback_is_refused_and_rebaselines():
    from amrbridge.estimator import ImplausibleFeedback
    from amrbridge.kinematics import drives

    model = drives.differential(0.1, 0.5)
    est = Estimator(model, max_speed=100.0)
    with pytest.raises(ImplausibleFeedback, match="speed"):
        est.on_encoder(0, 0.0, position=0.0, velocity=float("nan"))
    est.on_encoder(0, 0.0, position=0.0)
    est.on_encoder(1, 0.0, position=0.0)
    with pytest.raises(ImplausibleFeedback, match="position step"):
        est.on_encoder(0, 0.01, position=1e6)  # a corrupted float position: 1e8 rad/s
    est.on_encoder(1, 0.01, position=0.1)
    # the next frames continue from the new baseline: no jump of 1e6 rad enters the odometry
    est.on_encoder(0, 0.02, position=1e6 + 0.1)
    est.on_encoder(1, 0.02, position=0.2)
    assert abs(est.pose.x) < 0.1
