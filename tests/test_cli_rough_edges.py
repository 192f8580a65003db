"""The CLI as a new user meets it: version, the overview, options after the subcommand, numbers out of range,
long integrations, castor wheels, an infeasible inverse."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from amrbridge.cli import main

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config"

#: a differential drive (r = 0.1, d = 0.25) with a trailing castor behind the axle: α = π, l = 0.3, offset 0.05
CASTOR_YAML = """\
robot: {name: c1}
drive:
  type: generic
  wheels:
    - {name: left, type: fixed, alpha: 1.5707963267948966, l: 0.25, radius: 0.1, beta: 0.0}
    - {name: right, type: fixed, alpha: -1.5707963267948966, l: 0.25, radius: 0.1, beta: 3.141592653589793}
    - {name: rear, type: castor, alpha: 3.141592653589793, l: 0.3, radius: 0.04, offset: 0.05, measured: false}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
"""


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def castor(tmp_path) -> str:
    p = tmp_path / "castor.yaml"
    p.write_text(CASTOR_YAML)
    return str(p)


def test_version(capsys):
    from amrbridge import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"amrbridge {__version__}\n"


def test_bare_amrbridge_prints_the_overview_exit_0():
    proc = subprocess.run([sys.executable, "-m", "amrbridge"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    for name in ("run", "cmd", "pose", "kinematics", "replay", "demo", "sim", "frames", "--version"):
        assert name in proc.stdout
    assert proc.stderr == ""


@pytest.mark.parametrize("argv", [
    ["kinematics", "analyze", "-c", str(CFG / "ackermann.yaml")],
    ["kinematics", "analyze", "--config", str(CFG / "ackermann.yaml")],
    ["kinematics", "-c", str(CFG / "ackermann.yaml"), "analyze"],
])
def test_config_option_before_or_after_the_action(capsys, argv):
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    assert json.loads(out)["drive"] == "ackermann"


def test_set_after_the_action(capsys):
    code, out, err = run(capsys, "kinematics", "-c", str(CFG / "differential.yaml"), "forward", "--wheel-speeds",
                         "2,4", "--set", "drive.wheel_radius=0.2")
    assert code == 0, err
    assert json.loads(out)["vx"] == pytest.approx(0.6)  # r · (2 + 4) / 2 with r = 0.2


@pytest.mark.parametrize("argv", [
    ["kinematics", "forward", "--wheel-speeds", "1e308,1e308"],
    ["kinematics", "forward", "--wheel-speeds=-1e308,1e308"],
    ["kinematics", "inverse", "--vx", "1e308", "--wz", "1e308"],
    ["kinematics", "integrate", "--vx", "1e308", "--dt", "1e10", "--steps", "3"],
    ["kinematics", "integrate", "--dt", "0.1", "--steps", "100000000"],
])
def test_out_of_range_is_one_line_exit_2(capsys, argv):
    code, out, err = run(capsys, *argv)
    assert code == 2, (out, err)
    assert out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err


def test_inverse_infeasible_exits_3_with_the_result(capsys):
    code, out, err = run(capsys, "kinematics", "inverse", "--vy", "0.3")  # sideways on a differential drive
    assert code == 3
    data = json.loads(out)
    # each fixed wheel's sliding row reads 0.3 m/s: ‖(0.3, 0.3)‖ = 0.3·√2
    assert data["infeasibility"] == pytest.approx(0.3 * math.sqrt(2))
    assert err.startswith("warning: infeasible") and "left" in err
    code, out, err = run(capsys, "kinematics", "inverse", "--vx", "0.3")
    assert code == 0 and err == ""


def test_castor_inverse_prints_its_rate(castor, capsys):
    vx, wz = 0.3, 0.4
    code, out, err = run(capsys, "kinematics", "-c", castor, "inverse", "--vx", str(vx), "--wz", str(wz))
    assert code == 0, err
    data = json.loads(out)
    # the seed's castor sliding constraint, in the robot frame (θ = 0), solved for β̇ at β = 0:
    #   cos(α+β)·ẋ + sin(α+β)·ẏ + (d + l·sin β)·θ̇ + d·β̇ = 0,  α = π, l = 0.3, d = 0.05
    alpha, d, ell, beta = math.pi, 0.05, 0.3, 0.0
    rate = -(math.cos(alpha + beta) * vx + (d + ell * math.sin(beta)) * wz) / d
    assert data["castor_rates"] == {"rear": pytest.approx(rate)}
    # the driven wheels: (v ∓ ω·0.25) / 0.1
    assert data["wheel_speeds"][:2] == pytest.approx([(vx - wz * 0.25) / 0.1, (vx + wz * 0.25) / 0.1])


def test_castor_forward_takes_the_measured_wheels_only(castor, capsys):
    code, out, err = run(capsys, "kinematics", "-c", castor, "forward", "--wheel-speeds", "2,4")
    assert code == 0, err
    data = json.loads(out)
    assert data["vx"] == pytest.approx(0.3) and data["wz"] == pytest.approx(0.4)  # the seed's example
    code, out3, err = run(capsys, "kinematics", "-c", castor, "forward", "--wheel-speeds", "2,4,123")
    assert code == 0, err
    assert json.loads(out3)["vx"] == pytest.approx(0.3)  # the castor has no encoder: its value is ignored
    code, out, err = run(capsys, "kinematics", "-c", castor, "forward", "--wheel-speeds", "2")
    assert code == 2 and "or 2 for the measured ones (left, right)" in err


def test_analyze_names_castors_and_rank(castor, capsys):
    code, out, err = run(capsys, "kinematics", "-c", castor, "analyze")
    assert code == 0, err
    data = json.loads(out)
    assert data["castors"] == ["rear"] and data["measured"] == ["left", "right"]
    assert data["forward_rank"] == 3 and data["underdetermined"] is False


def test_sim_on_the_in_process_bus_warns_loudly(capsys):
    import uuid

    code, out, err = run(capsys, "sim", "--channel", f"t-{uuid.uuid4().hex[:8]}", "--duration", "0.2")
    assert code == 0
    assert err.startswith("warning: can.interface is 'virtual'") and "NO OTHER PROCESS" in err
    assert "vcan0" in err.splitlines()[0]  # says what to do instead


def test_sim_channel_vcan0_means_socketcan(capsys):
    from amrbridge.cli import sim_cmd
    from amrbridge.cli.common import config_of

    args = __import__("amrbridge.cli", fromlist=["build_parser"]).build_parser().parse_args(
        ["sim", "--channel", "vcan0"])
    given = sim_cmd.overrides(args)
    assert ("--channel", "can.channel", "vcan0") in given
    if Path("/sys/class/net/vcan0").exists():
        pytest.skip("vcan0 exists here: the simulator would run on it")
    code, out, err = run(capsys, "sim", "--channel", "vcan0", "--duration", "0.2")
    assert "SocketCAN" in err and "socketcan:vcan0" in err  # it tried SocketCAN, not the virtual bus
    assert "NO OTHER PROCESS" not in err
    assert code == 2
    assert config_of(args).can.interface == "virtual"  # the config itself is unchanged


def test_frames_sends_nothing_to_the_passive_castors_node(capsys, castor):
    # amr_drive ids: SETPOINT_n = 0x100 + node (nodes 1, 2, 3 in wheel order); the castor (node 3) has no drive
    code, out, err = run(capsys, "frames", "--config", castor, "--vx=0.3", "--vy=0", "--wz=0", "--no-limits")
    assert code == 0, err
    ids = {line.split()[2].split("#")[0] for line in out.splitlines()}
    assert ids == {"101", "102"}, out
