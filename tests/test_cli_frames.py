"""``amrbridge frames``: the command path as a dry run. Lines read back with python-can and decode, as the
drive firmware would, to the inverse kinematics of the twist; bad input exits 2 with one line."""

from __future__ import annotations

import json
import math
import re
import struct
import time
from pathlib import Path

import can
import numpy as np
import pytest

from amrbridge.can.protocol import compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config"
TAU = 2 * math.pi
LINE = re.compile(r"^\((\d+\.\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#((?:[0-9A-F]{2})*)$")


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def frames(capsys, tmp_path, config, *args):
    """Run the command; check every line's format; read the lines back with can.LogReader."""
    code, out, err = run(capsys, "frames", "--config", CFG / config, *args)
    assert code == 0, err
    lines = out.splitlines()
    assert lines and all(LINE.match(line) for line in lines), out
    log = tmp_path / "frames.log"
    log.write_text(out)
    with can.LogReader(log) as reader:
        msgs = list(reader)
    assert len(msgs) == len(lines)
    return lines, msgs, err


def twist_args(vx, vy, wz):
    return [f"--vx={vx}", f"--vy={vy}", f"--wz={wz}"]  # the = form: values may start with "-"


def test_differential_round_trip(capsys, tmp_path):
    cfg = load_config(CFG / "differential.yaml")
    p = compile_protocol(cfg.protocol)
    before = time.time()
    lines, msgs, err = frames(capsys, tmp_path, "differential.yaml", *twist_args(0.5, 0.0, 0.3))
    assert err == ""
    stamp, channel = LINE.match(lines[0]).group(1, 2)
    assert channel == cfg.can.channel == "amr0"
    assert before - 1e-6 <= float(stamp) <= time.time() + 1e-6  # wall clock: it is a log line
    assert [(m.arbitration_id, m.is_extended_id, m.dlc) for m in msgs] == [(0x101, False, 8), (0x102, False, 8)]
    want = cfg.drive.model.inverse(np.array([0.5, 0.0, 0.3])).wheel_speeds
    for m in msgs:
        wheel, speed, steering = p.decode_setpoint(m)  # DLC, CRC and ranges checked as the firmware does
        assert steering is None
        assert speed == pytest.approx(want[wheel], abs=0.005)  # VelocityCmd: 0.01 rad/s per bit, rounded


def test_channel_option(capsys, tmp_path):
    lines, *_ = frames(capsys, tmp_path, "differential.yaml", *twist_args(0.1, 0, 0), "--channel", "vcan0")
    assert {LINE.match(line).group(2) for line in lines} == {"vcan0"}


def test_odrive_mecanum_profile(capsys, tmp_path):
    # ODrive CANSimple: id = node_id << 5 | 0x0D (Set_Input_Vel), Input_Vel and Input_Torque_FF as
    # little-endian float32 [motor rev/s]; gear ratio 10, the right wheels inverted
    cfg = load_config(CFG / "mecanum.yaml")
    p = compile_protocol(cfg.protocol)
    twist = np.array([0.3, -0.2, 0.4])
    _, msgs, _ = frames(capsys, tmp_path, "mecanum.yaml", *twist_args(*twist))
    want = cfg.drive.model.inverse(twist).wheel_speeds
    assert len(msgs) == 4
    for i, (m, link) in enumerate(zip(msgs, cfg.protocol.wheels, strict=True)):
        assert (m.arbitration_id, m.is_extended_id, m.dlc) == (link.node_id << 5 | 0x0D, False, 8)
        vel, torque = struct.unpack("<ff", m.data)
        sign = -1.0 if link.invert else 1.0
        assert vel == pytest.approx(sign * want[i] * link.gear_ratio / TAU, rel=1e-6)
        assert torque == 0.0
        wheel, speed, _ = p.decode_setpoint(m)
        assert (wheel, speed) == (i, pytest.approx(want[i], rel=1e-6))


def test_vesc_profile(capsys, tmp_path):
    # VESC: 29-bit id = SET_RPM (3) << 8 | controller id, ERPM as big-endian int32 = motor rpm × pole pairs
    cfg = load_config(CFG / "vesc_differential.yaml")
    p = compile_protocol(cfg.protocol)
    twist = np.array([0.4, 0.0, -0.5])
    lines, msgs, _ = frames(capsys, tmp_path, "vesc_differential.yaml", *twist_args(*twist))
    assert [LINE.match(line).group(3) for line in lines] == ["00000317", "00000318"]
    want = cfg.drive.model.inverse(twist).wheel_speeds
    for i, (m, link) in enumerate(zip(msgs, cfg.protocol.wheels, strict=True)):
        assert (m.arbitration_id, m.is_extended_id, m.dlc) == (3 << 8 | link.node_id, True, 4)
        (erpm,) = struct.unpack(">i", m.data)
        sign = -1.0 if link.invert else 1.0
        exact = sign * want[i] * link.gear_ratio * 60 / TAU * link.pole_pairs
        assert abs(erpm - exact) <= 0.5
        _, speed, _ = p.decode_setpoint(m)
        assert speed == pytest.approx(want[i], abs=0.5 * TAU / 60 / link.pole_pairs / link.gear_ratio + 1e-12)


def test_steered_setpoints_carry_the_headings(capsys, tmp_path):
    cfg = load_config(CFG / "steered.yaml")
    p = compile_protocol(cfg.protocol)
    model = cfg.drive.model
    twist = np.array([0.2, -0.3, 0.5])
    _, msgs, _ = frames(capsys, tmp_path, "steered.yaml", *twist_args(*twist))
    inv = model.inverse(twist, np.zeros(3))
    assert len(msgs) == 3
    for m in msgs:
        wheel, speed, heading = p.decode_setpoint(m)
        assert speed == pytest.approx(inv.wheel_speeds[wheel], abs=0.005)
        assert heading == pytest.approx(inv.steering[wheel], abs=0.5e-4)  # SteerAngleCmd: 1e-4 rad per bit


def test_steering_option_is_the_current_heading(capsys, tmp_path):
    # pure sideways motion: fresh (headings 0), every wheel turns to +π/2 and rolls forwards; from headings
    # near −π/2 the flip rule turns them to −π/2 instead (nearer) and reverses the wheel speed
    cfg = load_config(CFG / "steered.yaml")
    p = compile_protocol(cfg.protocol)
    current = [-1.4, -1.6, -1.5]
    _, fresh, _ = frames(capsys, tmp_path, "steered.yaml", *twist_args(0, 0.4, 0))
    _, held, _ = frames(capsys, tmp_path, "steered.yaml", *twist_args(0, 0.4, 0),
                        "--steering=" + ",".join(map(str, current)))
    inv = cfg.drive.model.inverse(np.array([0.0, 0.4, 0.0]), np.array(current))
    for a, b in zip(fresh, held, strict=True):
        _, s_fresh, h_fresh = p.decode_setpoint(a)
        wheel, s_held, h_held = p.decode_setpoint(b)
        assert h_fresh == pytest.approx(math.pi / 2, abs=1e-4)
        assert h_held == pytest.approx(inv.steering[wheel], abs=1e-4)
        assert abs(math.remainder(h_held - h_fresh, TAU)) == pytest.approx(math.pi, abs=2e-4)
        assert s_held == pytest.approx(-s_fresh, abs=0.011)  # the flip reverses the wheel


def test_infeasible_twist_is_refused(capsys):
    code, out, err = run(capsys, "frames", "--config", CFG / "differential.yaml", *twist_args(0.5, 0.2, 0.3))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1
    assert "infeasible" in err and "'left'" in err and "slide sideways" in err and "--project" in err
    code, out, err = run(capsys, "frames", "--config", CFG / "synchro.yaml", *twist_args(0.5, 0.0, 0.3))
    assert code == 2 and "parallel steering group" in err and "rotate" in err


def test_project_uses_the_nearest_feasible_twist(capsys, tmp_path):
    cfg = load_config(CFG / "differential.yaml")
    p = compile_protocol(cfg.protocol)
    _, msgs, err = frames(capsys, tmp_path, "differential.yaml", *twist_args(0.5, 0.2, 0.3), "--project")
    assert err.startswith("projected twist: ")
    projected = json.loads(err.split(":", 1)[1])
    assert projected == {"vx": pytest.approx(0.5), "vy": 0.0, "wz": pytest.approx(0.3)}
    want = cfg.drive.model.inverse(np.array([0.5, 0.0, 0.3])).wheel_speeds
    for m in msgs:
        wheel, speed, _ = p.decode_setpoint(m)
        assert speed == pytest.approx(want[wheel], abs=0.005)


def test_out_of_range_speed_names_the_wheel(capsys):
    # r = 0.1 m: 50 m/s is 500 rad/s, VelocityCmd goes to ±327.67
    code, out, err = run(capsys, "frames", "--config", CFG / "differential.yaml", *twist_args(50, 0, 0))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "'left'" in err and "500 rad/s" in err


@pytest.mark.parametrize("args, text", [
    (["--vx", "nan", "--vy", "0", "--wz", "0"], "not a finite number"),
    (["--vx", "inf", "--vy", "0", "--wz", "0"], "not a finite number"),
    (["--vx", "1", "--vy", "0"], "--wz"),
    (["--vx", "one", "--vy", "0", "--wz", "0"], "not a number"),
    (["--vx", "1", "--vy", "0", "--wz", "0", "--steering", "0.1"], "--steering: expected 0 values"),
    (["--vx", "1", "--vy", "0", "--wz", "0", "--bogus"], "unrecognized arguments"),
])
def test_bad_arguments_exit_2(capsys, args, text):
    code, out, err = run(capsys, "frames", "--config", CFG / "differential.yaml", *args)
    assert code == 2 and out == ""
    assert text in err and len(err.strip().splitlines()) == 1, err


def test_wrong_number_of_headings(capsys):
    code, _, err = run(capsys, "frames", "--config", CFG / "steered.yaml", *twist_args(1, 0, 0), "--steering", "1,2")
    assert code == 2 and "expected 3 values (steerable wheels: w1, w2, w3), got 2" in err


def test_bad_config_exits_2(capsys, tmp_path):
    code, _, err = run(capsys, "frames", "--config", tmp_path / "nope.yaml", *twist_args(1, 0, 0))
    assert code == 2 and err.startswith("error: ")
