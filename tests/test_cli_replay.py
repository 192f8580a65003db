"""``amrbridge replay`` output: CSV to stdout, time from the first frame, units in the header, the plot's
extra panel, and the wrong config for a log (a configured wheel that never reports) as a warning + exit 1."""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest

from amrbridge.can.protocol import compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "differential.yaml"
START = 1_700_000_000.0  # an epoch stamp, as candump writes
RATE, SECONDS, V = 100.0, 2.0, 0.5  # straight ahead at 0.5 m/s: r = 0.1 m → both wheels at 5 rad/s


def frames(wheels=(0, 1)) -> list[can.Message]:
    cfg = load_config(CFG)
    p = compile_protocol(cfg.protocol)
    speed = V / 0.1
    out: list[can.Message] = []
    for k in range(int(RATE * SECONDS) + 1):
        t = k / RATE
        for i in wheels:
            out += p.encode_feedback(i, speed * t, speed, counter=k, timestamp=START + t)
    return out


def write_log(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as logger:
        for m in msgs:
            logger.on_message_received(m)
    return path


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return write_log(tmp_path_factory.mktemp("replay") / "straight.log", frames())


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_csv_to_stdout_relative_time_and_units(capsys, log):
    code, out, err = run(capsys, "replay", "-c", CFG, log, "--csv", "-", "-q")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "t[s],x[m],y[m],theta[rad],vx[m/s],vy[m/s],wz[rad/s]"
    summary = json.loads(err)  # the summary moves to stderr: stdout is the CSV alone
    assert len(lines) == summary["steps"] + 1
    rows = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    assert 0.0 <= rows[0, 0] < 0.05 and rows[-1, 0] == pytest.approx(SECONDS, abs=0.02)  # not epoch seconds
    # straight ahead at 0.5 m/s: x = 0.5·t (the first step baselines), y = θ = 0
    assert rows[-1, 1] == pytest.approx(V * (rows[-1, 0] - rows[0, 0]), abs=0.01)
    assert np.abs(rows[:, 2]).max() < 1e-9 and np.abs(rows[:, 3]).max() < 1e-9
    assert not Path("-").exists()


def test_plot_has_the_wheel_speed_panel(capsys, log, tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "p.png"
    code, _, err = run(capsys, "replay", "-c", CFG, log, "--plot", png, "-q")
    assert code == 0, err
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[1] == 2 * img.shape[0] * 7 // 6  # two 7 × 6 in panels side by side


def test_a_wheel_that_never_reports_is_a_warning_and_exit_1(capsys, tmp_path):
    log = write_log(tmp_path / "left_only.log", frames(wheels=(0,)))
    code, out, err = run(capsys, "replay", "-c", CFG, log, "-q")
    assert code == 1
    assert json.loads(out)["steps"] == 0
    assert err.startswith("warning: no odometry step: configured wheel(s) right never reported")
    assert err.count("\n") == 1
