"""The benchmarks in their tiny mode (``--quick``), so they cannot rot: each runs, exits 0 and prints figures.

Every figure is one JSON line with the machine it ran on; the numbers themselves are not checked here (a
quick run on a shared machine measures nothing): see benchmarks/README.md for the real runs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"

# benchmark → figures it must print (a prefix of the name is enough)
EXPECTED = {
    "ingest": ["differential.max.direct.cpu_per_frame", "differential.max.naive.cpu_per_frame",
               "differential.max.ratio.naive_over_direct", "differential.paced.e2e.cpu_per_frame",
               "breakdown.differential.step.forward", "breakdown.differential.on_frames_16_after_2ms_sleep",
               "breakdown.differential.on_frames_16_after_2ms_spin", "profile.differential.",
               "core.mecanum.old.cpu_per_frame", "core.mecanum.new.cpu_per_frame",
               "core.mecanum.ratio.new_over_old", "core.mecanum.new.frame_clock_per_frame",
               "differential.paced.e2e_read0ms.cpu_per_frame", "differential.paced.ratio.e2e_read0ms_over_e2e",
               "differential.max.fd.cpu_per_frame", "differential.max.ratio.naive_over_fd"],
    "latency": ["pose.every_2ms.read_0ms.p99", "pose.every_2ms.read_2ms.p99", "pose.every_2ms.read_2ms.machine_jitter",
                "cmd.control_1000hz.p99"],
    "bench_replay": ["replay.file.frames_per_s", "cantools.memory.frames_per_s", "ratio.replay_over_cantools",
                     "check.fast_vs_replay", "profile.", "fast.file.old.frames_per_s", "fast.file.new.frames_per_s",
                     "fast.file.ratio.new_over_old"],
    "kinematics": ["differential.forward.vectorised", "mecanum.inverse.speedup", "steered.forward.scalar"],
    "soak": ["dropped_frames", "rss_slope", "frames_consumed_per_s"],
    "fleet": ["n1.poses_per_s_per_robot.min", "n1.lost", "max_n_sustained"],
    "ros2": ["publish.today.max.cpu_per_pose", "publish.ros2.max.cpu_per_pose", "publish.ros2_extra.paced",
             "ratio.max.ros2_over_today", "encode.odometry.rosbags", "encode.odometry.compiled", "encode.tf.ratio",
             "encode.joint_states.compiled", "check.received"],
    "puts": ["put.bytes.back_to_back", "put.bytearray.1ms_apart.caller", "group.5_puts.1ms_apart.zenoh_threads",
             "check.memoryview_refused"],
    "socketcan_read": ["hot.recv.cpu_per_frame", "hot.old.cpu_per_frame", "hot.new.cpu_per_frame",
                       "hot.ratio.new_over_old", "16@2ms.new.cpu_per_frame", "16@2ms.ratio.recv_over_new"],
    "setpoints": ["differential.encode_setpoint.old", "differential.encode_setpoint.new",
                  "differential.tick_zero.ratio.new_over_old", "differential.idle_pct.new", "mecanum.tick_drive.new",
                  "machine.asyncio_50hz_pct"],
    "saturated": ["sender.cpu_pct", "machine.sleep_2ms_cpu", "bridge.read_0ms.share_pct", "bridge.read_2ms.share_pct",
                  "bridge_fd.read_0ms.share_pct", "bridge_fd.read_2ms.reads_per_s", "bridge_fd_recv.read_2ms.share_pct",
                  "ratio.naive_over_bridge_fd_recv", "naive.share_pct",
                  "ratio.naive_over_bridge"],
}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", list(EXPECTED))
def test_benchmark_quick_mode_runs_and_prints_figures(name, tmp_path):
    out = tmp_path / "results.jsonl"
    proc = subprocess.run([sys.executable, str(BENCH / f"{name}.py"), "--quick", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=55)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert rows, proc.stderr[-3000:]
    assert [json.loads(line) for line in out.read_text().splitlines()] == rows  # the same lines in --out
    for r in rows:
        assert r["bench"] and r["name"] and "value" in r and r["unit"]
        assert {"cpu", "cores", "python", "numpy", "python-can", "zenoh"} <= r["machine"].keys()
    names = [r["name"] for r in rows]
    for want in EXPECTED[name]:
        assert any(n.startswith(want) for n in names), (want, names)
    assert "median" in proc.stderr  # the human table


def test_run_all_knows_every_benchmark():
    sys.path.insert(0, str(BENCH))
    try:
        import run_all
    finally:
        sys.path.remove(str(BENCH))
    assert set(run_all.BENCHES) == set(EXPECTED)
    assert all((BENCH / f"{n}.py").is_file() for n in run_all.BENCHES)
