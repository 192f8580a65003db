"""Robot YAML loading: every shipped example loads; errors name the file, line and YAML path."""

import math
from pathlib import Path

import pytest

from amrbridge.config import load_config, load_config_text
from amrbridge.errors import ConfigError
from amrbridge.kinematics.drives import DriveType
from amrbridge.kinematics.wheels import WheelType
from amrbridge.odometry import Integration

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "config").glob("*.yaml"))

BASE = """\
robot: {name: t1}
drive:
  type: differential
  wheel_radius: 0.1
  wheel_separation: 0.5
"""


def test_every_drive_type_has_an_example():
    kinds = {load_config(p).drive.type for p in EXAMPLES}
    assert kinds == set(DriveType)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_examples_load(path):
    cfg = load_config(path)
    assert cfg.drive.model.n_wheels >= 2
    assert len(cfg.protocol.wheels) == cfg.drive.model.n_wheels
    assert cfg.key_prefix == f"amr/{cfg.robot.name}"
    assert cfg.as_dict()["drive"]["type"] == cfg.drive.type.value


def test_readme_configuration_example_loads():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Configuration"):]
    example = section[section.index("```yaml\n") + 8:section.index("```\n", section.index("```yaml"))]
    cfg = load_config_text(example, source="README.md")
    assert cfg.limits.steering.max_angle == pytest.approx(math.radians(35))
    assert cfg.drive.model.wheels[1].radius == 0.101 and cfg.protocol.wheels[1].invert


def test_embedded_default():
    cfg = load_config(None)
    assert cfg.drive.type is DriveType.DIFFERENTIAL
    assert cfg.can.interface == "virtual"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.drive.odometry.integration is Integration.EXACT


def test_defaults_and_ros_names():
    cfg = load_config_text(BASE + "control: {cmd_vel_timeout: 0.0}\n")
    assert cfg.control.cmd_vel_timeout == 0.0  # 0 disables, as in ros2_controllers
    assert cfg.control.frame_id == "odom" and cfg.control.child_frame_id == "base_link"
    assert cfg.drive.params == {"wheel_radius": 0.1, "wheel_separation": 0.5}


def test_generic_wheels_with_heading_or_beta():
    cfg = load_config(ROOT / "config" / "generic.yaml")
    steer, s1, _ = cfg.drive.model.wheels
    assert steer.type is WheelType.STEERABLE and steer.heading == pytest.approx(0.0)
    assert s1.type is WheelType.SWEDISH and s1.measured
    d = cfg.drive.model.degrees()
    assert (d.mobility, d.steerability, d.maneuverability) == (2, 1, 3)


def test_preset_geometry_override_by_wheel_name():
    text = BASE + "  wheels:\n    - {name: right, radius: 0.11}\n"
    left, right = load_config_text(text).drive.model.wheels
    assert left.radius == 0.1 and right.radius == 0.11
    assert right.alpha == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("text, path, line, words", [
    ("robot: {name: t1}\n", "drive", None, "required"),
    (BASE.replace("differential", "hovercraft"), "drive.type", 3, "differential | skid_steer"),
    (BASE.replace("  wheel_separation: 0.5\n", ""), "drive.wheel_separation", None, "required"),
    (BASE.replace("0.5", "-0.5"), "drive.wheel_separation", 5, "must be within [0.01, 50] m, got -0.5"),
    (BASE.replace("0.5", "abc"), "drive.wheel_separation", 5, "expected a number [m], got 'abc'"),
    (BASE + "  wheel_seperation: 0.5\n", "drive.wheel_seperation", 6, "unknown key"),
    (BASE + "control: {control_rate: 0}\n", "control.control_rate", 6, "must be within [0.1, 2000] Hz, got 0"),
    (BASE + "control: {cmd_vel_timout: 1}\n", "control.cmd_vel_timout", 6, "unknown key"),
    (BASE + "can: {bitrate: fast}\n", "can.bitrate", 6, "whole number"),
    (BASE + "odom: {}\n", "odom", 6, "unknown section"),
    (BASE + "  odometry: {integration: magic}\n", "drive.odometry.integration", 6, "exact | rk2 | euler"),
    (BASE + "sim: {slip_wheel: middle}\n", "sim.slip_wheel", 6, "no wheel 'middle'"),
    (BASE + "protocol: {wheels: {left: {node_id: 1}}}\n", "protocol.wheels", 6, "missing: right"),
    (BASE + "protocol: {wheels: {left: {node_id: 1}, right: {node_id: 1}}}\n",
     "protocol.wheels.right.node_id", 6, "already used"),
    (BASE + "protocol: {profile: canopen}\n", "protocol.profile", 6, "amr_drive | odrive"),
])
def test_errors_name_path_and_line(text, path, line, words):
    with pytest.raises(ConfigError) as info:
        load_config_text(text, source="robot.yaml")
    err = info.value
    assert err.path == path
    assert words in str(err)
    assert str(err).startswith("robot.yaml")
    if line is not None:
        assert err.line == line
        assert f"robot.yaml:{line}: {path}:" in str(err)


def test_generic_wheel_error_names_the_index():
    text = """\
drive:
  type: generic
  wheels:
    - {name: a, type: swedish, alpha: 0.0, l: 0.3, radius: 0.05, gamma: 0.0}
    - {name: b, type: swedish, alpha: 2.0, l: 0.3, radius: 0.05, gamma: 0.0}
    - {name: c, type: swedish, alpha: -2.0, l: 0.3, radius: 0.05, gamma: abc}
"""
    with pytest.raises(ConfigError) as info:
        load_config_text(text, source="g.yaml")
    assert info.value.path == "drive.wheels[2].gamma"
    assert info.value.line == 6


def test_broken_yaml_names_the_line():
    with pytest.raises(ConfigError, match=r"b\.yaml:3: invalid YAML"):
        load_config_text("drive:\n  type: differential\n  wheel_radius: 0.1: 2\n", source="b.yaml")


def test_yaml_python_tags_are_refused():
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config_text("drive: !!python/object/apply:os.system ['true']\n")


def test_missing_file():
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config("/nonexistent/robot.yaml")


def test_top_level_must_be_a_mapping():
    with pytest.raises(ConfigError, match="mapping at the top level"):
        load_config_text("- 1\n- 2\n")
