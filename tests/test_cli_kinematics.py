"""``amrbridge kinematics``: JSON on stdout, exit 2 and one line on stderr for bad input."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from amrbridge.cli import main

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config"


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_analyze(capsys):
    code, out, _ = run(capsys, "kinematics", "--config", str(CFG / "ackermann.yaml"), "analyze")
    assert code == 0
    data = json.loads(out)
    assert (data["mobility"], data["steerability"], data["maneuverability"]) == (1, 1, 2)
    assert data["wheels"] == ["rear_left", "rear_right", "front_left", "front_right"]


def test_forward_seed_example(capsys):
    # r = 0.1, wheel_separation = 0.5 (d = 0.25): ψ̇_l = 2, ψ̇_r = 4 → vx = 0.1·3 = 0.3, wz = 0.1·2/0.5 = 0.4
    code, out, _ = run(capsys, "kinematics", "--config", str(CFG / "differential.yaml"), "forward",
                       "--wheel-speeds", "2,4")
    assert code == 0
    data = json.loads(out)
    assert data["vx"] == pytest.approx(0.3) and data["wz"] == pytest.approx(0.4)
    assert data["vy"] == pytest.approx(0.0, abs=1e-12) and data["residual"] < 1e-12


def test_inverse_then_forward_roundtrip_on_a_swerve(capsys):
    cfg = str(CFG / "steered.yaml")
    code, out, _ = run(capsys, "kinematics", "--config", cfg, "inverse", "--vx", "0.2", "--vy", "-0.3",
                       "--wz", "0.5")
    assert code == 0
    inv = json.loads(out)
    assert all(abs(h) <= math.pi / 2 + 1e-12 for h in inv["steering"])  # fresh inverse: headings in ±π/2
    # a list starting with "-" needs the --opt=value form (argparse would take it for an option)
    code, out, _ = run(capsys, "kinematics", "--config", cfg, "forward",
                       "--wheel-speeds=" + ",".join(map(str, inv["wheel_speeds"])),
                       "--steering=" + ",".join(map(str, inv["steering"])))
    fk = json.loads(out)
    assert (fk["vx"], fk["vy"], fk["wz"]) == pytest.approx((0.2, -0.3, 0.5), abs=1e-9)


def test_integrate_quarter_circle(capsys):
    # vx = 1 m/s, wz = π/2 rad/s for 1 s: a quarter circle of radius 2/π → (2/π, 2/π, π/2)
    code, out, _ = run(capsys, "kinematics", "integrate", "--vx", "1", "--wz", str(math.pi / 2),
                       "--dt", "0.1", "--steps", "10")
    assert code == 0
    pose = json.loads(out)
    assert (pose["x"], pose["y"], pose["theta"]) == pytest.approx((2 / math.pi, 2 / math.pi, math.pi / 2))


@pytest.mark.parametrize("argv, words", [
    (["kinematics", "forward", "--wheel-speeds", "1,2,3"], "expected 2 values"),
    (["kinematics", "forward", "--wheel-speeds", "1,nan"], "not a finite number"),
    (["kinematics", "inverse", "--vx", "fast"], "not a number"),
    (["kinematics", "integrate", "--dt", "0"], "--dt: must be > 0"),
    (["kinematics", "--config", "/nonexistent.yaml", "analyze"], "cannot read config file"),
    (["kinematics", "teleport"], "invalid choice"),
])
def test_bad_input_exits_2_with_one_line(capsys, argv, words):
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert out == ""
    assert words in err
    assert len(err.strip().splitlines()) == 1


def test_console_script_and_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "amrbridge", "kinematics", "analyze"], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    assert json.loads(out)["wheels"] == ["left", "right"]
