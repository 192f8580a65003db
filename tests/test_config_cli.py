"""Values set on the command line go through the config loader: same types, rules and cross-section checks,
errors naming the flag and the key (``--flag: path: message``), exit code 2 with one line on stderr."""

import json
import math
from pathlib import Path

import pytest

from amrbridge.cli import main as cli_main
from amrbridge.config import load_config
from amrbridge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
DIFF = str(ROOT / "config" / "differential.yaml")


def run(capsys, *argv):
    code = cli_main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_set_overrides_a_key_as_the_file_would():
    cfg = load_config(DIFF, [("--set", "limits.linear.x.max_velocity", "0.5"),
                             ("--set", "limits.steering.max_rate", "90deg/s"),
                             ("--set", "zenoh.listen", "[tcp/127.0.0.1:7500]"),
                             ("--set", "protocol.wheels.left.invert", "true"),
                             ("--set", "sim.seed", "0x10")])
    assert cfg.limits.linear.x.max_velocity == 0.5
    assert cfg.limits.steering.max_rate == pytest.approx(math.pi / 2)
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7500",)
    assert cfg.protocol.wheels[0].invert is True and cfg.sim.seed == 16
    assert cfg.limits.angular.z.max_velocity == 2.0  # the file's other keys stay


def test_set_creates_missing_sections_and_indexes_lists():
    cfg = load_config(str(ROOT / "config" / "generic.yaml"), [("--set", "drive.wheels[1].radius", "0.06"),
                                                             ("--set", "safety.traction.mu", "0.8")])
    assert cfg.drive.model.wheels[1].radius == 0.06 and cfg.safety.traction.mu == 0.8
    with pytest.raises(ConfigError, match=r"^--set: drive.wheels\[3\]: no item \[3\] \(the list has 3\)"):
        load_config(str(ROOT / "config" / "generic.yaml"), [("--set", "drive.wheels[3]", "{}")])


@pytest.mark.parametrize("flag, key, value, message", [
    ("--set", "control.status_rate", "1e-9", "--set: control.status_rate: must be within [0.1, 100] Hz, got 1e-09"),
    ("--set", "limits.linear.x.max_velocity", ".nan", "--set: limits.linear.x.max_velocity: NaN is not a value"),
    ("--set", "control.stauts_rate", "2", "--set: control.stauts_rate: unknown key 'stauts_rate' (did you mean"),
    ("--set", "drive.wheel_radius", "abc", "--set: drive.wheel_radius: expected a number [m], got 'abc'"),
    ("--slip-wheel", "sim.slip_wheel", "middle", "--slip-wheel: sim.slip_wheel: no wheel 'middle' (wheels: left, "
     "right)"),
    ("--set", "limits", "{steering: {min_angle: 1, max_angle: 0}}",
     "--set: limits.steering.min_angle: min_angle 1 rad > max_angle 0 rad"),
    ("--set", "drive.wheels[5].radius", "0.1", "--set: drive.wheels: not a list, so it has no item [5]"),
    ("--set", "drive.wheel_radius[0]", "0.1", "--set: drive.wheel_radius: not a list, so it has no item [0]"),
    ("--set", "limits.linear.x.max_velocity", "[1, {a: &x 1}]", "--set: invalid YAML: anchors are not allowed"),
])
def test_override_errors_name_the_flag_and_key(flag, key, value, message):
    with pytest.raises(ConfigError) as info:
        load_config(DIFF, [(flag, key, value)])
    assert str(info.value).startswith(message), str(info.value)
    assert info.value.source == flag and info.value.line is None


def test_an_error_in_the_file_still_names_the_file_next_to_an_override(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5}\n"
                    "control: {status_rate: 1e-9}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, [("--set", "control.control_rate", "20")])
    assert str(info.value).startswith(f"{path}:2: control.status_rate: must be within")


@pytest.mark.parametrize("argv, message", [
    (["kinematics", "--config", DIFF, "--set", "control.status_rate=1e-9", "analyze"],
     "error: --set: control.status_rate: must be within [0.1, 100] Hz, got 1e-09\n"),
    (["kinematics", "--config", DIFF, "--set", "status_rate", "analyze"],
     "error: --set: expected PATH=VALUE, e.g. control.status_rate=5, got 'status_rate'\n"),
    (["kinematics", "--config", DIFF, "--set", "a..b=1", "analyze"],
     "error: --set: expected a key path like 'limits.linear.x.max_velocity', got 'a..b'\n"),
    (["sim", "--config", DIFF, "--slip-scale", "-1"],
     "error: --slip-scale: sim.slip_scale: must be within [0, 10], got -1.0\n"),
    (["sim", "--config", DIFF, "--watchdog", "0"],
     "error: --watchdog: sim.watchdog: must be within [0.001, 60] s, got 0.0\n"),
    (["sim", "--config", DIFF, "--stuck-encoder", "middle"],
     "error: --stuck-encoder: sim.stuck_encoder: no wheel 'middle' (wheels: left, right)\n"),
])
def test_cli_flags_exit_2_with_one_line(capsys, argv, message):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and err == message


def test_set_changes_what_a_command_computes(capsys):
    base = ["kinematics", "--config", DIFF]
    _, out, _ = run(capsys, *base, "inverse", "--vx", "1", "--vy", "0", "--wz", "0")
    assert json.loads(out)["wheel_speeds"] == pytest.approx([10.0, 10.0])  # v / r = 1 / 0.1
    _, out, _ = run(capsys, *base, "--set", "drive.wheel_radius=0.2", "inverse", "--vx", "1", "--vy", "0", "--wz", "0")
    assert json.loads(out)["wheel_speeds"] == pytest.approx([5.0, 5.0])
