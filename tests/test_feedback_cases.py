"""One rule everywhere (issue 9, "Must show"): for every shipped drive and profile, and for the VESC cases of
the issue — position frames (STATUS_5) from t = 0, from t = 0.5 s, none at all — ``replay`` (frame by frame),
the batch replay (``replay_fast``) and a live bridge on the virtual bus give the same steps and pose, and the
pose is the truth of the constant twist the frames were made from, within what the encoders resolve.

The bound is derived from the encoders, not from the estimator: each wheel's angle at the last step is off by
at most ε (a tick counter: one tick, q = 2π / ticks per wheel revolution — q/2 at each end, the angle
differences telescope; a speed-only wheel: half a speed unit over the time it integrates; a float32 angle:
its rounding), and forward kinematics maps those angles linearly into the pose: |δx|, |δy| ≤ Σ |g_i| ε_i,
|δθ| ≤ Σ |g_θi| ε_i with g the forward-kinematics gains (the twist of one rad/s at wheel i, at the measured
headings), plus the heading error turning the path of length L: L · |δθ|; steering headings add their
resolution turning the path. Twice that is the tolerance.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import can
import numpy as np
import pytest
from feedback_logs import START, cycles, write_log
from helpers import test_config

from amrbridge import Bridge
from amrbridge.can.protocol import compile_protocol
from amrbridge.config import load_config
from amrbridge.feedback import compile_plan
from amrbridge.odometry import Pose2D, Twist2D, integrate
from amrbridge.replay import replay
from amrbridge.replay_fast import replay_fast

CFG = Path(__file__).resolve().parents[1] / "config"
TAU = 2 * math.pi
CYCLES = 101  # 1 s at 100 Hz
DRIVES = sorted(p.stem for p in CFG.glob("*.yaml") if p.stem != "differential_vcan")
VESC_CASES = {"position from 0": 0.0, "position from 0.5 s": 0.5, "no position": None}
CASES = [(d, c) for d in DRIVES for c in (VESC_CASES if load_config(CFG / f"{d}.yaml").protocol.profile == "vesc"
                                          else ["position from 0"])]


def make(name: str, case: str):
    cfg = load_config(CFG / f"{name}.yaml")
    p = compile_protocol(cfg.protocol)
    model = cfg.drive.model
    twist = model.project_feasible([0.4, 0.2, 0.3])
    inv = model.inverse(twist, None if not model.steer_indices else np.zeros(len(model.steer_indices)))
    speeds = np.asarray(inv.wheel_speeds, dtype=float)
    heads = list(inv.steering) if model.steer_indices else None
    from_t = VESC_CASES[case]
    tachometer = {p.database.get_message_by_name(w.messages["position_feedback"]).frame_id
                  for w in p.wheels if "position_feedback" in w.messages}

    def keep(i, m, t):  # VESC STATUS_5 only from ``from_t`` on (never if None)
        return m.arbitration_id not in tachometer or (from_t is not None and t >= from_t - 1e-9)

    msgs = cycles(p, CYCLES, lambda i, t: float(speeds[i] * t), lambda i, t: float(speeds[i]), keep=keep,
                  steering=heads)
    return cfg, p, twist, inv, msgs, from_t


def tolerance(cfg, p, twist, inv, duration: float, from_t: float | None) -> tuple[float, float]:
    model = cfg.drive.model
    steering = None if not model.steer_indices else np.asarray(inv.steering)
    eps = []
    for i, w in enumerate(p.wheels):
        link = cfg.protocol.wheels[i]
        speed_unit = 0.0
        if "position_feedback" in w.messages:  # VESC: ERPM = wheel rpm × gear × pole pairs, integers
            speed_unit = TAU / 60 / (link.gear_ratio * link.pole_pairs)
        if w.counter is not None and from_t is not None:
            e = TAU / w.counter.ticks_per_wheel_rev + 0.5 * speed_unit * from_t
        elif w.counter is not None:
            e = TAU / w.counter.ticks_per_wheel_rev
        elif speed_unit:
            e = 0.5 * speed_unit * duration
        else:  # a float32 angle (ODrive motor revolutions)
            e = 2.0 ** -23 * abs(float(inv.wheel_speeds[i])) * duration * link.gear_ratio + 1e-9
        eps.append(e)
    gains = [model.forward([1.0 if j == i else 0.0 for j in range(model.n_wheels)], steering).twist
             for i in range(model.n_wheels)]
    dxy = sum(math.hypot(g[0], g[1]) * e for g, e in zip(gains, eps, strict=True))
    dth = sum(abs(g[2]) * e for g, e in zip(gains, eps, strict=True))
    length = math.hypot(twist[0], twist[1]) * duration
    steer_res = 1e-4 if model.steer_indices else 0.0  # STEER_FB_n angle resolution [rad]
    return 2 * (dxy + length * (dth + steer_res)), 2 * dth + steer_res


async def live(cfg_path: Path, msgs: list[can.Message]):
    """The same frames on the virtual bus to a running bridge: its pose and step count once it read them."""
    cfg = test_config(cfg_path)
    async with Bridge(cfg) as bridge:
        tx = can.Bus(interface="virtual", channel=cfg.can.channel, preserve_timestamps=True)
        try:
            for m in msgs:
                tx.send(m)
            for _ in range(1500):
                if bridge.counters.frames >= len(msgs):
                    break
                await asyncio.sleep(0.01)
        finally:
            tx.shutdown()
        assert bridge.counters.frames == len(msgs), "the bridge did not read every frame"
        return bridge.estimator.pose, bridge.estimator.seq, dict(bridge.counters.bad_frames)


def replay_file(path: Path, cfg, p):
    with can.LogReader(path) as reader:
        return replay(reader, p, cfg.drive.model, cfg.drive.odometry.integration,
                      max_speed=cfg.control.max_feedback_speed)


def assert_same_steps(a, b) -> None:
    assert (a.steps, a.used, a.bad) == (b.steps, b.used, b.bad)
    for c in ("t", "vx", "vy", "wz"):
        assert np.array_equal(getattr(a, c), getattr(b, c)), c
    assert math.hypot(a.pose.x - b.pose.x, a.pose.y - b.pose.y) < 1e-9 and abs(a.pose.theta - b.pose.theta) < 1e-9


@pytest.mark.parametrize("name, case", CASES)
def test_replay_batch_and_live_agree_with_the_truth(tmp_path, name, case):
    cfg, p, twist, inv, msgs, from_t = make(name, case)
    model = cfg.drive.model
    per_frame = replay(msgs, p, model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed)
    assert per_frame.bad == {} and per_frame.used == len(msgs)
    assert per_frame.steps == CYCLES - 1  # the first cycle baselines, the clock starts at its latest sample

    # the batch replay of the log file: the same steps, stamps and twists bit for bit as the per-frame replay of
    # that file (its stamps have the file's µs digits), or it steps aside (steered drives)
    path = write_log(tmp_path / "log.log", msgs)
    reasons: list[str] = []
    batch = replay_fast(path, p, model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed,
                        explain=reasons.append)
    if model.steer_indices:
        assert batch is None and "steered" in reasons[0]
    else:
        assert batch is not None, reasons
        assert_same_steps(batch, replay_file(path, cfg, p))

    # the live bridge: the very same code on the same frames (a CiA 402 bridge first brings its drives up over
    # NMT/SDO, which these bare feedback frames cannot answer: its live leg is tests/test_cia402_bridge.py, whose
    # candump log of a running bridge replays to that bridge's pose)
    if cfg.protocol.profile != "cia402":
        pose, seq, bad = asyncio.run(live(CFG / f"{name}.yaml", msgs))
        assert bad == {} and seq == per_frame.steps
        assert (pose.x, pose.y, pose.theta) == (per_frame.pose.x, per_frame.pose.y, per_frame.pose.theta)

    # the truth: the constant twist from the clock start (each wheel's first encoder frame, in cycle 0, is its
    # baseline; the clock starts at the latest of them) to the last step
    first = {}
    for m in msgs:
        fb = p.decode_message(m)
        if fb.kind == 1 and fb.wheel not in first:
            first[fb.wheel] = m.timestamp
    duration = per_frame.t[-1] - max(first.values())
    truth = integrate(Pose2D(), Twist2D(*twist), duration)
    pos_tol, th_tol = tolerance(cfg, p, twist, inv, duration, from_t)
    got = per_frame.pose
    assert math.hypot(got.x - truth.x, got.y - truth.y) <= pos_tol, (got, truth, pos_tol)
    assert abs(math.remainder(got.theta - truth.theta, TAU)) <= th_tol, (got, truth, th_tol)


def test_the_cases_are_what_the_issue_measured():
    # the log of the VESC cases: STATUS every 10 ms per wheel; STATUS_5 from t = 0, from t = 0.5 s, or none
    for case, from_t in VESC_CASES.items():
        cfg, p, *_, msgs, _ = make("vesc_differential", case)
        plan = compile_plan(p, cfg.drive.model)
        kinds = [plan.by_key[m.arbitration_id | 0x80000000].velocity_only for m in msgs]
        first_tach = min((m.timestamp for m, v in zip(msgs, kinds, strict=True) if not v), default=None)
        assert kinds.count(True) == 2 * CYCLES
        assert (first_tach is None) == (from_t is None)
        if first_tach is not None:
            assert first_tach - START == pytest.approx(from_t, abs=1e-3)


@pytest.mark.parametrize("case", list(VESC_CASES))
def test_the_vesc_cases_against_the_simulators_truth(tmp_path, case):
    # the firmware simulator's plant drives 8 s of changing twist and stops; STATUS_5 from 0 / 0.5 s / never
    from feedback_logs import simulated_log

    cfg = load_config(CFG / "vesc_differential.yaml")
    p = compile_protocol(cfg.protocol)
    model = cfg.drive.model
    from_t = VESC_CASES[case]
    tach = {p.database.get_message_by_name(w.messages["position_feedback"]).frame_id for w in p.wheels}

    def keep(i, m, t):
        return m.arbitration_id not in tach or (from_t is not None and t >= from_t - 1e-9)

    msgs, plant = simulated_log(p, model, keep=keep)
    res = replay(msgs, p, model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed)
    path = write_log(tmp_path / "sim.log", msgs)
    batch = replay_fast(path, p, model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed)
    assert res.bad == {} and batch is not None and batch.steps == res.steps == 900
    assert_same_steps(batch, replay_file(path, cfg, p))
    # within what the encoders resolve: the tachometer (6 × 7 pole pairs × gear 5 = 210 ticks per wheel turn)
    # rounds each wheel's angle by ≤ q/2 at either end of its use, ERPM integers the speed by ≤ half a unit
    link = cfg.protocol.wheels[0]
    q = TAU / p.wheels[0].counter.ticks_per_wheel_rev
    erpm = TAU / 60 / (link.gear_ratio * link.pole_pairs)
    angle = {0.0: q, 0.5: q + 0.5 * erpm * 0.5, None: 0.5 * erpm * 9.0}[from_t]
    r, d = model.wheels[0].radius, model.wheels[0].l
    truth = plant.truth_pose
    heading = r * angle / d  # θ = r (φ_r − φ_l) / (2d), each wheel off by ≤ angle
    length = 3.5  # m, the path (≥ the 3.04 m between start and end)
    assert abs(math.remainder(res.pose.theta - truth.theta, TAU)) <= heading
    assert math.hypot(res.pose.x - truth.x, res.pose.y - truth.y) <= length * heading + r * angle
