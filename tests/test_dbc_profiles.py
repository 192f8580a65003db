"""The DBC profiles shipped in amrbridge/data/dbc/: strict loading, published vectors, id plan, units, cycle times."""

from __future__ import annotations

import importlib.util
import math
import re
import sys
from pathlib import Path

import cantools
import pytest

from amrbridge.can import ProtocolSpec, WheelLink, compile_protocol
from amrbridge.can.fastdecode import crc8_sae_j1850, make_crc8_sae_j1850

DBC_DIR = Path(__file__).resolve().parents[1] / "amrbridge" / "data" / "dbc"
FILES = ("amr_drive.dbc", "odrive_cansimple.dbc", "vesc.dbc")


@pytest.fixture(scope="module")
def dbs() -> dict[str, cantools.database.can.Database]:
    return {f: cantools.database.load_file(str(DBC_DIR / f), database_format="dbc", strict=True)
            for f in FILES}


def _key(m) -> int:
    return m.frame_id | (0x80000000 if m.is_extended_frame else 0)


# ---- loading -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", FILES)
def test_loads_strictly(dbs, name):
    db = dbs[name]
    assert db.messages
    for m in db.messages:
        m.refresh(strict=True)  # no overlapping signals, every signal fits


def test_committed_files_match_the_generator(monkeypatch):
    spec = importlib.util.spec_from_file_location("gen_dbc", DBC_DIR.parents[2] / "dbc" / "gen_dbc.py")
    gen = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "gen_dbc", gen)  # dataclasses look their module up
    spec.loader.exec_module(gen)
    for name, make in gen.GENERATORS.items():
        assert (DBC_DIR / name).read_text(encoding="ascii") == make(), f"{name}: run python dbc/gen_dbc.py"


# ---- published vectors ---------------------------------------------------------------------------------


def test_odrive_set_input_vel_vector(dbs):
    m = dbs["odrive_cansimple.dbc"].get_message_by_name("Axis1_Set_Input_Vel")
    assert (m.frame_id, m.is_extended_frame) == (0x02D, False)
    data = m.encode({"Input_Vel": -2.5, "Input_Torque_FF": 0.25}, strict=True)
    assert data == bytes.fromhex("00 00 20 C0 00 00 80 3E")
    assert m.decode(data) == {"Input_Vel": -2.5, "Input_Torque_FF": 0.25}


def test_odrive_vector_through_the_protocol():
    """Wheel speed -2.5 rev/s (gear 1) → the same Input_Vel bytes (torque feed-forward 0)."""
    p = compile_protocol(ProtocolSpec("odrive", None, (WheelLink("w", 1),)))
    (msg,) = p.encode_setpoint(0, -2.5 * 2 * math.pi)
    assert (msg.arbitration_id, msg.is_extended_id) == (0x02D, False)
    assert bytes(msg.data) == bytes.fromhex("00 00 20 C0 00 00 00 00")


def test_odrive_id_is_node_shl5_or_cmd(dbs):
    cmds = {"Heartbeat": 0x01, "Estop": 0x02, "Set_Axis_State": 0x07, "Get_Encoder_Estimates": 0x09,
            "Set_Input_Vel": 0x0D}
    for m in dbs["odrive_cansimple.dbc"].messages:
        node, cmd = re.fullmatch(r"Axis(\d+)_(\w+)", m.name).groups()
        assert m.frame_id == int(node) << 5 | cmds[cmd] and not m.is_extended_frame


def test_odrive_little_endian_floats(dbs):
    m = dbs["odrive_cansimple.dbc"].get_message_by_name("Axis3_Get_Encoder_Estimates")
    assert [(s.name, s.is_float, s.byte_order, s.unit) for s in m.signals] == [
        ("Pos_Estimate", True, "little_endian", "rev"), ("Vel_Estimate", True, "little_endian", "rev/s")]


def test_vesc_set_current_vector(dbs):
    db = dbs["vesc.dbc"]
    m = db.get_message_by_name("SET_CURRENT_23")
    assert (m.frame_id, m.is_extended_frame) == (0x0117, True)
    data = m.encode({"Current": 51.0}, strict=True)
    assert data == bytes.fromhex("00 00 C7 38")
    assert m.decode(data) == {"Current": 51.0}


def test_vesc_extended_ids_below_0x800(dbs):
    """cantools trap: an extended id <= 0x7FF is looked up as a STANDARD id unless forced."""
    db = dbs["vesc.dbc"]
    with pytest.raises(KeyError):
        db.get_message_by_frame_id(0x0117)
    assert db.get_message_by_frame_id(0x0117, force_extended_id=True).name == "SET_CURRENT_23"
    low = [m for m in db.messages if m.frame_id <= 0x7FF]
    assert low and all(m.is_extended_frame for m in low)
    # round trip through the firmware side of the protocol: extended 0x117 decodes, standard 0x117 does not
    p = compile_protocol(ProtocolSpec("vesc", None, (WheelLink("w", 23),)))
    (stop,) = p.encode_estop()
    assert (stop.arbitration_id, stop.is_extended_id, bytes(stop.data)) == (0x117, True, bytes(4))
    assert p.decode_command(stop).kind.name == "ESTOP"
    stop.is_extended_id = False
    with pytest.raises(Exception, match="0x117") as e:
        p.decode_command(stop)
    assert e.value.reason == "unknown_id"


def test_vesc_layout(dbs):
    db = dbs["vesc.dbc"]
    cmds = {"SET_CURRENT": 1, "SET_RPM": 3, "STATUS": 9, "STATUS_5": 27}
    for m in db.messages:
        cmd, cid = re.fullmatch(r"(\w+?)_(\d+)", m.name).groups()
        assert m.is_extended_frame and m.frame_id == cmds[cmd] << 8 | int(cid)
        assert all(s.byte_order == "big_endian" for s in m.signals)
    data = db.get_message_by_name("STATUS_7").encode({"ERPM": -1234, "Current": -12.3, "Duty": 55.5})
    assert data == b"".join(v.to_bytes(n, "big", signed=True) for v, n in ((-1234, 4), (-123, 2), (555, 2)))


# ---- id plan, units, cycle times ------------------------------------------------------------------------


@pytest.mark.parametrize("name", FILES)
def test_no_duplicate_ids_and_ids_fit(dbs, name):
    msgs = dbs[name].messages
    assert len({_key(m) for m in msgs}) == len(msgs)
    assert len({m.name for m in msgs}) == len(msgs)
    for m in msgs:
        assert m.frame_id <= (0x1FFFFFFF if m.is_extended_frame else 0x7FF), m.name  # cantools does not check


def test_amr_drive_id_plan(dbs):
    db = dbs["amr_drive.dbc"]
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids["ESTOP"] == 0 == min(ids.values())

    def group(prefix: str) -> list[int]:
        return [v for k, v in ids.items() if k.startswith(prefix)]

    estop, setpoints = group("ESTOP"), group("SETPOINT_")
    feedback, heartbeats = group("ENC_FB_") + group("STEER_FB_"), group("HOST_HB") + group("DRIVE_HB_")
    assert max(estop) < min(setpoints) and max(setpoints) < min(feedback) and max(feedback) < min(heartbeats)
    for n in range(1, 9):
        assert (ids[f"SETPOINT_{n}"], ids[f"ENC_FB_{n}"], ids[f"STEER_FB_{n}"], ids[f"DRIVE_HB_{n}"]) == (
            0x100 + n, 0x200 + n, 0x280 + n, 0x700 + n)
    assert ids["HOST_HB"] == 0x700
    assert not any(m.is_extended_frame for m in db.messages)
    assert "Id plan" in (DBC_DIR / "amr_drive.dbc").read_text().split("VERSION", 1)[0]


@pytest.mark.parametrize("name", FILES)
def test_every_signal_has_a_unit_and_messages_have_comments(dbs, name):
    for m in dbs[name].messages:
        assert m.comment, m.name
        for s in m.signals:
            assert s.unit, f"{m.name}.{s.name}"


@pytest.mark.parametrize("name", FILES)
def test_cycle_times(dbs, name):
    for m in dbs[name].messages:
        assert m.send_type in ("Cyclic", "Event", "IfActive"), m.name
        if m.send_type == "Event":
            assert m.cycle_time is None, m.name
        else:
            assert m.cycle_time and m.cycle_time > 0, m.name


def test_amr_drive_cycle_times_and_value_tables(dbs):
    db = dbs["amr_drive.dbc"]
    cycle = {m.name: m.cycle_time for m in db.messages}
    assert cycle["ENC_FB_1"] == cycle["STEER_FB_8"] == cycle["SETPOINT_4"] == cycle["ESTOP"] == 10
    assert cycle["HOST_HB"] == cycle["DRIVE_HB_3"] == 100
    enc = db.get_message_by_name("ENC_FB_1")
    for flag in ("Enabled", "Fault", "Overcurrent", "EncoderError"):
        s = enc.get_signal_by_name(flag)
        assert s.length == 1 and set(s.choices) == {0, 1}
    counter = enc.get_signal_by_name("RollingCounter")
    assert counter.length == 4
    mode = db.get_message_by_name("SETPOINT_1").get_signal_by_name("ControlMode")
    assert {str(v) for v in mode.choices.values()} == {"DISABLED", "VELOCITY", "VELOCITY_STEER", "BRAKE"}
    pos = enc.get_signal_by_name("Position")
    assert (pos.length, pos.is_signed, pos.unit) == (32, True, "ticks")
    vel = enc.get_signal_by_name("Velocity")
    assert (vel.scale, vel.minimum, vel.maximum, vel.unit) == (0.01, -327.67, 327.67, "rad/s")


def test_every_amr_drive_frame_ends_with_counter_and_crc(dbs):
    for m in dbs["amr_drive.dbc"].messages:
        crc = m.get_signal_by_name("Crc")
        counter = m.get_signal_by_name("RollingCounter")
        assert crc.start == 8 * (m.length - 1) and crc.length == 8
        assert counter.start == 8 * (m.length - 2) + 4 and counter.length == 4


# ---- CRC-8 of the amr_drive profile ----------------------------------------------------------------------


def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue's check value
    crccheck = pytest.importorskip("crccheck.crc")
    for data in (b"", b"\x00", b"\xff" * 8, bytes(range(7))):
        assert crc8_sae_j1850(data) == crccheck.Crc8SaeJ1850.calc(data)


def test_unrolled_crc_equals_reference():
    prefix = (0x201).to_bytes(2, "little")
    f = make_crc8_sae_j1850(prefix, 7)
    for data in (bytes(8), bytes(range(8)), b"\xff" * 8, b"\x12\x34\x56\x78\x9a\xbc\xde\xf0"):
        assert f(data) == crc8_sae_j1850(prefix + data[:7])
