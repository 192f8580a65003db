"""Time-aligned wheel samples (issue 9): a lost or refused frame costs one step, not a left/right pairing offset
for the rest of the run. Logs from the firmware simulator's plant (first-order lag, acceleration limit) driving
a changing twist for 8 s and then standing still; its ground truth is the reference.

The issue's case: flipping two bytes of one ``201#`` frame in a 9 s differential log (``bad: crc 1, counter 1``)
used to leave the pose 1.1 cm off and the heading biased 5–12 mrad; it must end within 2 mm of the truth.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import can
import numpy as np
import pytest
from feedback_logs import RATE, START, cycles, simulated_log

from amrbridge.can.protocol import compile_protocol
from amrbridge.config import load_config
from amrbridge.replay import replay

CFG = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture(scope="module")
def differential():
    cfg = load_config(CFG / "differential.yaml")
    p = compile_protocol(cfg.protocol)
    msgs, plant = simulated_log(p, cfg.drive.model)
    return cfg, p, msgs, plant.truth_pose


def run(cfg, p, msgs):
    return replay(msgs, p, cfg.drive.model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed)


def off(pose, truth) -> tuple[float, float]:
    return math.hypot(pose.x - truth.x, pose.y - truth.y), abs(math.remainder(pose.theta - truth.theta, 2 * math.pi))


def flipped(msgs: list[can.Message], j: int) -> list[can.Message]:
    m = msgs[j]
    data = bytearray(m.data)
    data[1] ^= 0x5A
    data[2] ^= 0xA5
    return msgs[:j] + [can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id,
                                   is_extended_id=m.is_extended_id, data=data)] + msgs[j + 1:]


def test_the_clean_log_is_the_truth(differential):
    cfg, p, msgs, truth = differential
    res = run(cfg, p, msgs)
    assert res.bad == {} and res.steps == len(msgs) // 2 - 1
    assert math.hypot(truth.x, truth.y) > 2.5  # it went somewhere, and turned
    dist, dth = off(res.pose, truth)
    assert dist < 2e-4 and dth < 5e-4  # ~0.05 mm, 0.2 mrad: the encoders' 4096 ticks per revolution


@pytest.mark.parametrize("fraction", [0.1, 1 / 3, 0.5, 0.8])
def test_one_corrupted_frame_ends_within_2_mm_of_the_truth(differential, fraction):
    cfg, p, msgs, truth = differential
    left = [j for j, m in enumerate(msgs) if m.arbitration_id == 0x201]
    res = run(cfg, p, flipped(msgs, left[int(len(left) * fraction)]))
    assert res.bad == {"crc": 1, "counter": 1}  # the frame, and the next of that id (its counter skipped one)
    clean = run(cfg, p, msgs)
    assert res.steps == clean.steps - 1  # two frames of one wheel lost: one step
    dist, dth = off(res.pose, truth)
    assert dist < 2e-3 and dth < 1e-3
    # and no bias: the same pose as the clean log to well under a micrometre / microradian
    d_clean, th_clean = off(res.pose, clean.pose)
    assert d_clean < 1e-5 and th_clean < 1e-6


def test_after_a_lost_frame_the_steps_are_back_on_time(differential):
    cfg, p, msgs, _ = differential
    clean = run(cfg, p, msgs)
    j = [j for j, m in enumerate(msgs) if m.arbitration_id == 0x201][300]
    lossy = run(cfg, p, msgs[:j] + msgs[j + 1:])  # lost on the wire: the next left frame's counter skips one
    assert lossy.bad == {"counter": 1}
    lost_at = msgs[j].timestamp
    late = clean.t[clean.t > lost_at + 3 / RATE]
    assert np.array_equal(lossy.t[lossy.t > lost_at + 3 / RATE], late)  # the same step times again
    assert np.array_equal(lossy.vx[-len(late):], clean.vx[-len(late):])  # and the same twists


@pytest.mark.parametrize("name", ["differential", "skid_steer", "mecanum", "omni", "vesc_differential"])
def test_dropped_frames_stay_close_to_the_truth(name):
    cfg = load_config(CFG / f"{name}.yaml")
    p = compile_protocol(cfg.protocol)
    msgs, plant = simulated_log(p, cfg.drive.model, holonomic=name in ("mecanum", "omni"))
    rng = random.Random(3)
    lossy = [m for m in msgs if rng.random() > 0.02]  # 2 % lost on the wire
    res, clean = run(cfg, p, lossy), run(cfg, p, msgs)
    assert len(lossy) < len(msgs) - 20
    assert res.steps > clean.steps - 2 * (len(msgs) - len(lossy))  # each lost frame (+ its counter gap) ≤ 1 step
    # lost frames cost time resolution, not accuracy: the clean log's error plus a fraction of a millimetre
    d_res, th_res = off(res.pose, plant.truth_pose)
    d_clean, th_clean = off(clean.pose, plant.truth_pose)
    assert d_res < d_clean + 5e-4 and th_res < th_clean + 3e-4


def test_frames_out_of_order_and_late_pair_by_their_stamps():
    # the wheel order changes every cycle and the right wheel's frames come 4 ms after its sample
    cfg = load_config(CFG / "differential.yaml")
    p = compile_protocol(cfg.protocol)
    model = cfg.drive.model
    twist = np.array([0.5, 0.0, 0.6])
    speeds = np.asarray(model.inverse(twist).wheel_speeds, dtype=float)
    rng = random.Random(5)
    msgs = cycles(p, 301, lambda i, t: float(speeds[i] * t), lambda i, t: float(speeds[i]),
                  order=lambda k: rng.sample(range(2), 2))
    delayed = sorted(msgs, key=lambda m: m.timestamp + (0.004 if m.arbitration_id == 0x202 else 0.0))
    assert [m.arbitration_id for m in delayed[:8]] != [m.arbitration_id for m in msgs[:8]]
    a, b = run(cfg, p, msgs), run(cfg, p, delayed)
    assert a.bad == b.bad == {} and abs(a.steps - b.steps) <= 1
    # arrival order does not matter, the stamps do: the same heading (to round-off), the same path
    assert abs(a.pose.theta - b.pose.theta) < 1e-9
    assert math.hypot(a.pose.x - b.pose.x, a.pose.y - b.pose.y) < 1e-6
    assert a.t[0] > START
