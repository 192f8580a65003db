"""``amrbridge.replay`` and ``amrbridge replay``: logs synthesised with the firmware-side encoder, written
with python-can's own writers (candump .log, .asc, .blf), replayed back to the integrated pose."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import can
import numpy as np
import pytest

import amrbridge.replay as replay_module
from amrbridge.can.protocol import CounterSpec, Protocol, compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config
from amrbridge.odometry import Integration, Pose2D, Twist2D, integrate
from amrbridge.replay import PROGRESS_EVERY, replay

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config"
TAU = 2 * math.pi
START = 1_700_000_000.0  # absolute log time [s]: a realistic epoch, like candump writes
RATE = 100.0  # feedback frames per wheel per second
LEAD = 0.1  # the robot stands still this long first [s] (the estimator baselines and starts its clock)
MOTION = 5.0  # then moves with a constant twist this long [s]
DIFF_TWIST = (0.5, 0.0, 0.3)


@pytest.fixture(scope="module")
def diff():
    cfg = load_config(CFG / "differential.yaml")
    return cfg, compile_protocol(cfg.protocol)


@pytest.fixture(scope="module")
def diff_log(diff):
    cfg, p = diff
    return synthesise(p, cfg.drive.model, DIFF_TWIST, wrap_wheel=0)


def synthesise(p: Protocol, model, twist, *, wrap_wheel: int | None = None, heartbeat: str | None = "ENABLED",
               rate: float = RATE) -> list[can.Message]:
    """Feedback frames as the drives send them: every wheel at ``rate`` Hz, still for LEAD s, then the
    wheel speeds of ``twist`` (inverse kinematics) for MOTION s; wheel angles integrated exactly. The
    counter of ``wrap_wheel`` starts 1000 ticks below its wrap-around (signed 32 bit: 2**31 - 1000), so it
    wraps a few hundred ms into the motion. Drive heartbeats at 10 Hz (consumed ids, no motion)."""
    speeds = model.inverse(np.array(twist, dtype=float)).wheel_speeds
    offsets = np.zeros(model.n_wheels)
    if wrap_wheel is not None:
        spec = p.wheels[wrap_wheel].counter
        assert spec is not None and spec.bits == 32 and spec.signed
        assert speeds[wrap_wheel] * spec.direction > 0  # counts upwards, towards the wrap
        offsets[wrap_wheel] = (2**31 - 1000) * TAU / spec.ticks_per_wheel_rev * spec.direction
    out: list[can.Message] = []
    n = int(round((LEAD + MOTION) * rate)) + 1
    for k in range(n):
        t = START + k / rate
        moving = max(0.0, k / rate - LEAD)
        for i in range(model.n_wheels):
            speed = float(speeds[i]) if k / rate > LEAD else 0.0
            out += p.encode_feedback(i, offsets[i] + speeds[i] * moving, speed, counter=k, timestamp=t)
            if heartbeat is not None and k % int(rate / 10) == 0:
                out += p.encode_drive_heartbeat(i, heartbeat, counter=k // 10, timestamp=t)
    return out


def truth(twist, integration=Integration.EXACT) -> Pose2D:
    return integrate(Pose2D(), Twist2D(*twist), MOTION, integration)


def quantisation_tolerance(model, spec: CounterSpec, twist) -> tuple[float, float]:
    """(position [m], heading [rad]) bound of the replay error of a differential drive from the counter.

    Every sample rounds the wheel angle to the nearest tick: error ≤ q/2, q = 2π / ticks_per_wheel_rev.
    The estimator sums the per-sample differences, so they telescope: at any step a wheel's total angle is
    off by ≤ q (q/2 at the baseline, q/2 now), and the heading θ = r (φ_r − φ_l) / (2d) by
    δθ ≤ r·2q / (2d) = r q / d. The position is Σ R(θ_k) Δs_k; the heading error rotates the path of
    length L = |v| T by at most δθ: ≤ L r q / d; the rolled distance errors ε_k (≤ r q / 2 each wheel end)
    telescope by parts, Σ R(θ_k)(ε_{k+1} − ε_k) ≤ r q (1 + Θ/2) with Θ the total turn |ω| T.
    (Time stamps cancel out: exact SE(2) integration only sees twist·dt, i.e. the wheel angle deltas.)
    """
    r = model.wheels[0].radius
    d = model.wheels[0].l
    q = TAU / spec.ticks_per_wheel_rev
    v, w = math.hypot(twist[0], twist[1]), abs(twist[2])
    heading = r * q / d
    position = v * MOTION * heading + r * q * (1 + w * MOTION / 2)
    return position, heading


def assert_pose(pose: Pose2D, want: Pose2D, pos_tol: float, theta_tol: float) -> None:
    assert math.hypot(pose.x - want.x, pose.y - want.y) <= pos_tol, (pose, want, pos_tol)
    assert abs(math.remainder(pose.theta - want.theta, TAU)) <= theta_tol, (pose, want, theta_tol)


def write_log(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as logger:  # the writer from the suffix: CanutilsLogWriter, ASCWriter, BLFWriter
        for m in msgs:
            logger.on_message_received(m)
    return path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------------------------------- pure replay
def test_synthetic_log_wraps_the_counter(diff, diff_log):
    _, p = diff
    raws = [fb.raw_count for m in diff_log if (fb := p.decode_message(m)).wheel == 0 and fb.raw_count is not None]
    assert raws[0] == 2**31 - 1000 and min(raws) < 0 < max(raws)  # 2**31 - 1 → -2**31 happened


def test_replay_reproduces_the_integrated_pose(diff, diff_log):
    cfg, p = diff
    model = cfg.drive.model
    res = replay(diff_log, p, model, cfg.drive.odometry.integration)
    pos_tol, th_tol = quantisation_tolerance(model, p.wheels[0].counter, DIFF_TWIST)
    assert_pose(res.pose, truth(DIFF_TWIST), pos_tol, th_tol)
    per_wheel = int(round((LEAD + MOTION) * RATE)) + 1
    assert res.frames == len(diff_log) and res.used == len(diff_log) and res.ignored == 0 and res.bad == {}
    # one step per complete set, less the baseline frames (and the set that starts the clock, today)
    assert per_wheel - 2 <= res.steps <= per_wheel - 1
    assert res.duration == pytest.approx(LEAD + MOTION)
    # the trajectory: stamps increasing, twist constant during the motion, last row = final pose
    assert np.all(np.diff(res.t) > 0)
    # per step each wheel's speed is off by ≤ one tick per sample period (q/dt: both ends round by ≤ q/2),
    # so vx = r(ψ̇_l + ψ̇_r)/2 by ≤ r q/dt and wz = r(ψ̇_r − ψ̇_l)/(2d) by ≤ r q/(d dt); their means telescope
    r, d, q, dt = model.wheels[0].radius, model.wheels[0].l, TAU / p.wheels[0].counter.ticks_per_wheel_rev, 1 / RATE
    moving = res.t > START + LEAD + 0.015
    assert np.all(np.abs(res.vx[moving] - DIFF_TWIST[0]) <= r * q / dt + 1e-9)
    assert np.all(np.abs(res.wz[moving] - DIFF_TWIST[2]) <= r * q / (d * dt) + 1e-9)
    assert res.wz[moving].mean() == pytest.approx(DIFF_TWIST[2], abs=2 * r * q / (d * dt) / moving.sum())
    assert np.allclose(res.vy, 0.0, atol=1e-12)
    assert (res.x[-1], res.y[-1], res.theta[-1]) == (res.pose.x, res.pose.y, res.pose.theta)
    assert res.trajectory().shape == (res.steps, 7)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_every_log_format_replays_alike(tmp_path, diff, diff_log, suffix):
    cfg, p = diff
    model = cfg.drive.model
    path = write_log(tmp_path / f"drive{suffix}", diff_log)
    with can.LogReader(path) as reader:
        res = replay(reader, p, model, cfg.drive.odometry.integration)
    direct = replay(diff_log, p, model, cfg.drive.odometry.integration)
    assert res.frames == len(diff_log) and res.bad == {} and res.steps == direct.steps
    # the formats store time with ≥ 1 µs resolution; the pose only depends on the wheel angle deltas
    assert_pose(res.pose, direct.pose, 1e-9, 1e-9)


def test_corrupted_frames_are_counted_and_do_not_move_the_pose(diff, diff_log):
    cfg, p = diff
    model = cfg.drive.model
    clean = replay(diff_log, p, model)
    noisy: list[can.Message] = []
    inserted = {"crc": 0, "bad_dlc": 0}
    for j, m in enumerate(diff_log):
        noisy.append(m)
        if m.arbitration_id in (0x201, 0x202) and j % 37 == 0:
            # a copy whose position is off by 10**6 ticks, CRC left as it was: would be a huge jump
            data = bytearray(m.data)
            data[2] ^= 0x0F
            noisy.append(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id,
                                     is_extended_id=False, data=data))
            inserted["crc"] += 1
        if m.arbitration_id == 0x202 and j % 53 == 0:
            noisy.append(can.Message(timestamp=m.timestamp, arbitration_id=0x202, is_extended_id=False,
                                     data=bytes(m.data[:6])))
            inserted["bad_dlc"] += 1
        if j % 11 == 0:  # foreign traffic: ids this protocol does not receive, plus our own setpoint id
            noisy.append(can.Message(timestamp=m.timestamp, arbitration_id=0x555, is_extended_id=False,
                                     data=b"\x01\x02"))
            noisy.append(can.Message(timestamp=m.timestamp, arbitration_id=0x201, is_extended_id=True,
                                     data=bytes(m.data)))
            noisy.append(can.Message(timestamp=m.timestamp, arbitration_id=0x101, is_extended_id=False,
                                     data=bytes(8)))
    ignored = 3 * len(range(0, len(diff_log), 11))
    assert inserted["crc"] > 10 and inserted["bad_dlc"] > 3
    res = replay(noisy, p, model)
    assert res.bad == inserted
    assert res.ignored == ignored and res.used == len(diff_log)
    assert res.frames == len(diff_log) + sum(inserted.values()) + ignored
    assert res.pose == clean.pose and res.steps == clean.steps


def test_error_and_remote_frames_are_ignored(diff, diff_log):
    cfg, p = diff
    extra = [can.Message(timestamp=START, is_error_frame=True),
             can.Message(timestamp=START, arbitration_id=0x201, is_extended_id=False, is_remote_frame=True, dlc=8)]
    res = replay(extra + diff_log, p, cfg.drive.model)
    assert res.ignored == 2 and res.bad == {}
    assert res.pose == replay(diff_log, p, cfg.drive.model).pose


def test_mecanum_odrive_log(tmp_path):
    cfg = load_config(CFG / "mecanum.yaml")
    p = compile_protocol(cfg.protocol)
    twist = (0.3, -0.2, 0.4)
    msgs = synthesise(p, cfg.drive.model, twist, heartbeat="CLOSED_LOOP_CONTROL")
    with can.LogReader(write_log(tmp_path / "mecanum.blf", msgs)) as reader:
        res = replay(reader, p, cfg.drive.model, cfg.drive.odometry.integration)
    # Pos_Estimate is a float32 of motor revolutions (≤ ~100 rev here: resolution ≤ 1e-5 rev), no counter
    assert res.bad == {} and res.used == len(msgs)
    assert_pose(res.pose, truth(twist), 1e-4, 1e-4)
    assert np.allclose(res.vy[res.t > START + LEAD + 0.015], twist[1], atol=1e-4)


def test_vesc_log_counts_each_wheel_once():
    # VESC: STATUS carries the speed, STATUS_5 the tachometer; the wheel must be tracked once, by position
    cfg = load_config(CFG / "vesc_differential.yaml")
    p = compile_protocol(cfg.protocol)
    twist = (0.4, 0.0, -0.5)
    msgs = synthesise(p, cfg.drive.model, twist, heartbeat=None, rate=50.0)
    res = replay(msgs, p, cfg.drive.model)
    assert res.bad == {} and res.used == len(msgs)
    # the tachometer is coarse: 6 × 7 pole pairs × gear 5 = 210 ticks per wheel revolution
    pos_tol, th_tol = quantisation_tolerance(cfg.drive.model, p.wheels[0].counter, twist)
    assert_pose(res.pose, truth(twist), pos_tol, th_tol)


def test_replay_of_nothing():
    cfg = load_config(CFG / "differential.yaml")
    res = replay([], compile_protocol(cfg.protocol), cfg.drive.model)
    assert (res.frames, res.steps, res.duration, res.pose) == (0, 0, 0.0, Pose2D())
    assert res.summary()["bad"] == {} and res.trajectory().shape == (0, 7)


def test_progress_hook(diff, diff_log, monkeypatch):
    cfg, p = diff
    assert PROGRESS_EVERY & (PROGRESS_EVERY - 1) == 0  # a power of two (the loop tests one bit mask)
    monkeypatch.setattr(replay_module, "PROGRESS_EVERY", 256)
    calls: list[int] = []
    replay(diff_log, p, cfg.drive.model, progress=calls.append)
    assert calls[:-1] == list(range(256, len(diff_log) + 1, 256)) and calls[-1] == len(diff_log)


# ---------------------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def log_file(tmp_path_factory, diff_log):
    return write_log(tmp_path_factory.mktemp("logs") / "drive.log", diff_log)


def test_cli_prints_the_final_pose(capsys, diff, log_file, diff_log):
    code, out, err = run(capsys, "replay", "--config", CFG / "differential.yaml", log_file, "--quiet")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert list(data)[:7] == ["x", "y", "theta", "frames", "steps", "duration", "used"]
    cfg, p = diff
    want = replay(diff_log, p, cfg.drive.model).summary()
    assert data["frames"] == len(diff_log) and data["bad"] == {} and data["steps"] == want["steps"]
    assert (data["x"], data["y"], data["theta"]) == pytest.approx((want["x"], want["y"], want["theta"]), abs=1e-9)
    assert data["duration"] == pytest.approx(LEAD + MOTION, abs=1e-5)


def test_cli_csv_and_plot(capsys, tmp_path, log_file):
    csv, png = tmp_path / "traj.csv", tmp_path / "path.png"
    code, out, _ = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "--csv", csv, "--plot", png, "-q")
    assert code == 0
    steps = json.loads(out)["steps"]
    lines = csv.read_text().splitlines()
    assert lines[0] == "t[s],x[m],y[m],theta[rad],vx[m/s],vy[m/s],wz[rad/s]" and len(lines) == steps + 1
    last = [float(v) for v in lines[-1].split(",")]
    data = json.loads(out)
    assert last[1:4] == pytest.approx([data["x"], data["y"], data["theta"]], abs=1e-9)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_plot_without_matplotlib(capsys, tmp_path, log_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    code, out, err = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "--plot", tmp_path / "p.png")
    assert code == 2 and out == ""
    assert "install amrbridge[plot]" in err and len(err.strip().splitlines()) == 1


def test_cli_progress_bar(capsys, log_file):
    code, _, err = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "--progress")
    assert code == 0
    assert err.startswith("\r[") and "100.0%" in err and "frames/s" in err and err.endswith("\n")
    code, _, err = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "--progress", "--quiet")
    assert code == 0 and err == ""


@pytest.mark.parametrize("name, content, text", [
    ("missing.log", None, "no such file"),
    ("drive.xyz", "(0.0) vcan0 201#00\n", "unknown log format '.xyz'"),
    ("garbage.log", "this is not a candump log\n", "cannot read the log"),
    ("garbage.blf", "not a BLF file at all", "cannot read the log (struct.error"),
    ("empty.log", "", "no CAN frames"),
    ("garbage.asc", "no ASC here\n", "no CAN frames"),  # python-can's ASC reader skips what it cannot parse
])
def test_cli_bad_logs_exit_2(capsys, tmp_path, name, content, text):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    code, out, err = run(capsys, "replay", "-c", CFG / "differential.yaml", path, "-q")
    assert code == 2 and out == ""
    assert text in err and len(err.strip().splitlines()) == 1, err


def test_cli_directory_and_bad_csv_path(capsys, tmp_path, log_file):
    code, _, err = run(capsys, "replay", "-c", CFG / "differential.yaml", tmp_path, "-q")
    assert code == 2 and "not a file" in err
    code, _, err = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "-q",
                       "--csv", tmp_path / "no" / "such" / "dir.csv")
    assert code == 2 and "--csv" in err and len(err.strip().splitlines()) == 1


def test_cli_warns_when_no_frame_is_for_this_protocol(capsys, log_file):
    code, out, err = run(capsys, "replay", "-c", CFG / "vesc_differential.yaml", log_file, "-q")
    assert code == 1 and json.loads(out)["used"] == 0  # the wrong config for the log: exit 1 (issue 15)
    assert err.startswith("warning: none of the") and "vesc" in err


def test_rolling_counter_gaps_are_counted_as_the_bridge_does(diff, diff_log):
    cfg, p = diff
    model = cfg.drive.model
    clean = replay(diff_log, p, model)
    # whole cycles lost on the wire (both wheels' encoder frames), while the robot moves at a constant twist
    cycle = [round((m.timestamp - START) * RATE) for m in diff_log]
    lost_cycles = {k for k in set(cycle) if k % 50 == 25 and k / RATE > LEAD + 0.1}
    gappy = [m for m, k in zip(diff_log, cycle, strict=True)
             if not (m.arbitration_id in (0x201, 0x202) and k in lost_cycles)]
    assert len(lost_cycles) > 5 and len(diff_log) - len(gappy) == 2 * len(lost_cycles)
    res = replay(gappy, p, model)
    # the frame after each gap reveals it: counted bad and not used, as Bridge._on_frames does
    assert res.bad == {"counter": 2 * len(lost_cycles)}
    assert res.used == len(gappy) - 2 * len(lost_cycles)
    assert res.steps == clean.steps - 2 * len(lost_cycles)  # two sets merge into the step after each gap
    # position counters telescope: the heading does not depend on the lost frames; the position only through
    # how the (tick-quantised, so not quite constant) step twists compose into arcs: ~1e-7 m here
    assert abs(res.pose.theta - clean.pose.theta) < 1e-12
    assert math.hypot(res.pose.x - clean.pose.x, res.pose.y - clean.pose.y) < 1e-6


def test_cli_verbose_prints_the_feedback_plan(capsys, log_file):
    code, _, err = run(capsys, "replay", "-c", CFG / "differential.yaml", log_file, "-q", "-v")
    assert code == 0
    plan = [line for line in err.splitlines() if line.startswith("plan: ")]
    assert plan[0] == ("plan: ENC_FB_1 (0x201): wheel left counter|velocity; "
                       "checks bad_dlc, crc, range, counter, implausible")
    assert len(plan) == 4 and "replay: fast path" in err
