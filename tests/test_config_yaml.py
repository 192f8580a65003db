"""The YAML dialect of robot files: duplicate keys, anchors and aliases, numbers, degrees, size limits.

Every refusal is one ConfigError whose text names the file, the line and (where there is one) the key.
"""

import math
import resource
import subprocess
import sys

import pytest

from amrbridge.config import load_config, load_config_text
from amrbridge.errors import ConfigError
from amrbridge.yamldoc import MAX_BYTES, parse_yaml

BASE = """\
robot: {name: t1}
drive:
  type: differential
  wheel_radius: 0.1
  wheel_separation: 0.5
"""

GENERIC = """\
drive:
  type: generic
  wheels:
    - {name: steer, type: steerable, alpha: ALPHA, l: 0.3, radius: 0.1, heading: HEADING}
    - {name: s1, type: swedish, alpha: 120deg, l: 0.3, radius: 0.05, beta: 180deg, gamma: GAMMA}
    - {name: s2, type: swedish, alpha: -120deg, l: 0.3, radius: 0.05, beta: 3.14159265358979, gamma: 0}
"""


def error_of(text: str, source: str = "robot.yaml") -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config_text(text, source=source)
    return info.value


# ---------------------------------------------------------------------------------------------- duplicates
@pytest.mark.parametrize("text, path, first, again", [
    (BASE + "  wheel_radius: 0.2\n", "drive.wheel_radius", 4, 6),
    (BASE + "control:\n  status_rate: 2\n  cmd_vel_timeout: 0.5\n  status_rate: 3\n", "control.status_rate", 7, 9),
    (BASE + "robot: {name: t2}\n", "robot", 1, 6),
    (BASE + "protocol: {wheels: {left: {node_id: 1, node_id: 2}, right: {node_id: 3}}}\n",
     "protocol.wheels.left.node_id", 6, 6),
])
def test_duplicate_keys_are_errors_naming_both_lines(text, path, first, again):
    err = error_of(text)
    assert (err.path, err.line) == (path, again)
    assert str(err) == (f"robot.yaml:{again}: {path}: duplicate key '{path.rpartition('.')[2]}' "
                        f"(first at line {first}, again at line {again})")


# ---------------------------------------------------------------------------------------------- aliases
@pytest.mark.parametrize("text, line, what", [
    (BASE + "limits:\n  linear: {x: &lim {max_velocity: 1.0}}\n  angular: {z: *lim}\n", 7,
     "anchors are not allowed (&lim)"),
    ("drive: *nothing\n", 1, "aliases are not allowed (*nothing)"),
    (BASE + "sim: {<<: {seed: 3}}\n", 6, "merge keys (<<) are not allowed"),
])
def test_anchors_aliases_and_merge_keys_are_refused(text, line, what):
    err = error_of(text)
    assert err.line == line and str(err) == f"robot.yaml:{line}: invalid YAML: {what}"


BOMB = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(9))


def test_alias_bomb_is_one_error_line_not_a_memory_error(tmp_path):
    """9 levels of 9 aliases expand to 9^10 ≈ 3.5e9 strings; refused at the first anchor without expanding."""
    path = tmp_path / "bomb.yaml"
    path.write_text(BOMB)
    err_text = ""
    try:
        load_config(path)
    except ConfigError as exc:
        err_text = str(exc)
    assert err_text == f"{path}:1: invalid YAML: anchors are not allowed (&a)"
    # through the command line: exit 2, exactly one line on stderr, within a small address space
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30)); "
            "from amrbridge.cli import main; sys.exit(main(sys.argv[1:]))")
    limit = resource.getrlimit(resource.RLIMIT_AS)
    assert limit[0] == resource.RLIM_INFINITY or limit[0] >= 1 << 30
    proc = subprocess.run([sys.executable, "-c", code, "kinematics", "--config", str(path), "analyze"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr == f"error: {path}:1: invalid YAML: anchors are not allowed (&a)\n"


def test_deep_nesting_and_huge_files_are_refused(tmp_path):
    err = error_of("drive: " + "[" * 50_000 + "]" * 50_000 + "\n")
    assert "nested too deeply" in str(err)
    big = tmp_path / "big.yaml"
    big.write_text(BASE + "#" * MAX_BYTES + "\n")
    with pytest.raises(ConfigError, match=r"big\.yaml: larger than 1024 KiB"):
        load_config(big)


def test_python_tags_still_refused():
    err = error_of("drive: !!python/object/apply:os.system ['true']\n")
    assert err.line == 1 and "invalid YAML" in str(err)


# ---------------------------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("text, value", [
    ("1e9", 1e9), ("1.0e9", 1e9), ("1E9", 1e9), ("-2.5E-3", -2.5e-3), (".5", 0.5), ("+.5", 0.5), ("5.", 5.0),
    ("1_000.5", 1000.5), ("1.0e+9", 1e9), ("1.5e6", 1.5e6), ("12", 12), ("017", 17), ("0x1F", 31), ("0o17", 15),
    ("-3", -3),
])
def test_numbers_read_as_yaml_1_2_does(text, value):
    data = parse_yaml(f"v: {text}\n").data["v"]
    assert data == value and type(data) is type(value)


@pytest.mark.parametrize("text", ["1e", ".e3", ".", "-.", "1:30", "0x", "1e9deg"])
def test_non_numbers_stay_strings(text):
    assert isinstance(parse_yaml(f"v: {text}\n").data["v"], str)


def test_exponent_numbers_in_a_config():
    cfg = load_config_text(BASE + "can: {bitrate: 1e6}\ncontrol: {max_feedback_speed: 1.0e3, feedback_timeout: .5}\n")
    assert cfg.can.bitrate == 1_000_000 and isinstance(cfg.can.bitrate, int)
    assert cfg.control.max_feedback_speed == 1000.0 and cfg.control.feedback_timeout == 0.5


def test_an_integer_key_takes_only_whole_numbers():
    err = error_of(BASE + "can: {bitrate: 1.0000005e6}\n")
    assert str(err) == "robot.yaml:6: can.bitrate: expected a whole number, got 1000000.5"


# ---------------------------------------------------------------------------------------------- degrees
def test_degrees_anywhere_an_angle_is_read():
    text = GENERIC.replace("ALPHA", "-45deg").replace("HEADING", "90 deg").replace("GAMMA", "0deg")
    steer, s1, s2 = load_config_text(text).drive.model.wheels
    assert steer.alpha == pytest.approx(-math.pi / 4) and steer.heading == pytest.approx(math.pi / 2)
    assert s1.alpha == pytest.approx(2 * math.pi / 3) and s1.beta == pytest.approx(math.pi)
    assert s1.gamma == 0.0 and s2.beta == pytest.approx(math.pi)
    cfg = load_config_text(BASE + "limits: {steering: {min_angle: -35deg, max_angle: 0.61rad, max_rate: 90deg/s, "
                                  "align_tolerance: 3deg}}\n")
    st = cfg.limits.steering
    assert st.min_angle == pytest.approx(-35 * math.pi / 180) and st.max_angle == 0.61
    assert st.max_rate == pytest.approx(math.pi / 2) and st.align_tolerance == pytest.approx(math.pi / 60)


@pytest.mark.parametrize("value, words", [
    ("90", "must be within [-6.283, 6.283] rad, got 90 (degrees? write 90deg)"),
    ("90grad", "expected a number in rad or in 'deg' (e.g. 90deg), got '90grad'"),
    ("90deg/s", "expected a number in rad or in 'deg' (e.g. 90deg), got '90deg/s'"),
    ("400deg", "must be within [-6.283, 6.283] rad, got 6.98132"),
])
def test_bad_angles_name_the_key_and_line(value, words):
    text = GENERIC.replace("ALPHA", value).replace("HEADING", "0").replace("GAMMA", "0")
    err = error_of(text)
    assert (err.path, err.line) == ("drive.wheels[0].alpha", 4)
    assert words in str(err)


def test_degrees_only_where_the_unit_is_an_angle():
    err = error_of(BASE + "control: {status_rate: 2deg}\n")
    assert str(err) == "robot.yaml:6: control.status_rate: expected a number [Hz], got '2deg'"
    err = error_of(BASE + "limits: {steering: {max_rate: 90deg}}\n")
    assert "expected a number in rad/s or in 'deg/s' (e.g. 90deg/s), got '90deg'" in str(err)


def test_the_degrees_hint_only_for_round_numbers():
    text = GENERIC.replace("HEADING", "0").replace("GAMMA", "0")
    assert "degrees? write 90deg" in str(error_of(text.replace("ALPHA", "90")))
    assert "degrees?" not in str(error_of(text.replace("ALPHA", "400deg")))
