"""The compiled protocol: firmware-encode → bridge-decode round trips, wrap-around, errors, mapping errors,
and the fast decoders against cantools."""

from __future__ import annotations

import dataclasses
import math
import random
import struct
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amrbridge.can import (
    CommandKind,
    FeedbackKind,
    FeedbackStatus,
    FrameError,
    ProtocolSpec,
    WheelLink,
    compile_protocol,
)
from amrbridge.can.fastdecode import compile_decoder, crc8_sae_j1850
from amrbridge.errors import ConfigError, ProtocolError

TAU = 2 * math.pi
DBC_DIR = Path(__file__).resolve().parents[1] / "amrbridge" / "data" / "dbc"
SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def amr():
    return compile_protocol(ProtocolSpec("amr_drive", None, (
        WheelLink("left", 1, gear_ratio=10.0, ticks_per_rev=4096),
        WheelLink("right", 2, gear_ratio=10.0, ticks_per_rev=4096, invert=True),
        WheelLink("steer", 3, gear_ratio=1.0, ticks_per_rev=1000, steering=True),
    )))


@pytest.fixture(scope="module")
def odrive():
    return compile_protocol(ProtocolSpec("odrive", None, (
        WheelLink("left", 0, gear_ratio=10.0), WheelLink("right", 1, gear_ratio=10.0, invert=True))))


@pytest.fixture(scope="module")
def vesc():
    return compile_protocol(ProtocolSpec("vesc", None, (
        WheelLink("left", 23, gear_ratio=5.0, pole_pairs=7),
        WheelLink("right", 24, gear_ratio=5.0, pole_pairs=7, invert=True))))


@pytest.fixture(scope="module")
def protocols(amr, odrive, vesc):
    return {"amr_drive": amr, "odrive": odrive, "vesc": vesc}


def decode_all(p, msgs):
    return [p.decode_message(m) for m in msgs]


def reason(excinfo) -> str:
    return excinfo.value.reason


# ---- round trips ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("wheel", [0, 1])
def test_amr_drive_encoder_round_trip(amr, wheel):
    status = FeedbackStatus.ENABLED | FeedbackStatus.OVERCURRENT
    (msg,) = amr.encode_feedback(wheel, 12.34, -5.6, status=status, counter=7, timestamp=3.5)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (0x201 + wheel, False, 8)
    fb = amr.decode_message(msg)
    assert (fb.wheel, fb.kind, fb.timestamp, fb.counter) == (wheel, FeedbackKind.ENCODER, 3.5, 7)
    assert fb.status == FeedbackStatus.ENABLED | FeedbackStatus.OVERCURRENT
    assert fb.position_rad == pytest.approx(12.34, abs=TAU / 40960)
    assert fb.velocity_rad_s == pytest.approx(-5.6, abs=0.01 / 10)
    spec = fb.counter_spec
    assert spec.ticks_per_wheel_rev == 40960 and spec.bits == 32 and spec.signed
    # gear ratio and invert on the wire: motor side, mirrored for the right wheel
    motor_vel = struct.unpack_from("<h", msg.data, 4)[0] * 0.01
    assert motor_vel == pytest.approx(-5.6 * 10 * (-1 if wheel else 1), abs=0.01)
    assert fb.raw_count == struct.unpack_from("<i", msg.data, 0)[0]
    assert fb.raw_count == round(12.34 / TAU * 40960) * (-1 if wheel else 1)


def test_amr_drive_steering_round_trip(amr):
    (msg,) = amr.encode_steering_feedback(2, -1.2345, 0.75, status=FeedbackStatus.FAULT, counter=18)
    assert msg.arbitration_id == 0x283
    fb = amr.decode_message(msg)
    assert fb.kind is FeedbackKind.STEERING and fb.wheel == 2 and fb.counter == 2
    assert fb.steering_rad == pytest.approx(-1.2345, abs=1e-4)
    assert fb.steering_rate_rad_s == pytest.approx(0.75, abs=1e-3)
    assert fb.status == FeedbackStatus.FAULT and fb.position_rad is None


def test_amr_drive_heartbeat_round_trip(amr):
    (msg,) = amr.encode_drive_heartbeat(1, "ENABLED", counter=3)
    fb = amr.decode_message(msg)
    assert (fb.kind, fb.state, fb.error_code) == (FeedbackKind.HEARTBEAT, 2, 0)
    assert fb.status == FeedbackStatus.ENABLED
    fb = amr.decode_message(amr.encode_drive_heartbeat(1, 3, error_code=0x42)[0])
    assert fb.status == FeedbackStatus.FAULT and fb.error_code == 0x42


def test_amr_drive_setpoint_round_trip(amr):
    (msg,) = amr.encode_setpoint(0, 2.5, counter=21)
    assert (msg.arbitration_id, msg.dlc) == (0x101, 8)
    wheel, speed, steer = amr.decode_setpoint(msg)
    assert (wheel, steer) == (0, None) and speed == pytest.approx(2.5, abs=0.01 / 10)
    cmd = amr.decode_command(msg)
    assert cmd.mode == 1 and cmd.counter == 5 and cmd.enabled is True
    (msg,) = amr.encode_setpoint(2, -3.0, 1.5)
    wheel, speed, steer = amr.decode_setpoint(msg)
    assert wheel == 2 and speed == pytest.approx(-3.0, abs=0.01) and steer == pytest.approx(1.5, abs=1e-4)
    assert amr.decode_command(msg).mode == 2  # VELOCITY_STEER
    # inverted wheel: the motor turns the other way
    (msg,) = amr.encode_setpoint(1, 1.0)
    assert struct.unpack_from("<h", msg.data, 0)[0] == -1000
    assert amr.decode_setpoint(msg)[1] == pytest.approx(1.0)


def test_amr_drive_host_frames(amr):
    (stop,) = amr.encode_estop()
    assert (stop.arbitration_id, stop.dlc) == (0x000, 3)
    cmd = amr.decode_command(stop)
    assert cmd.kind is CommandKind.ESTOP and cmd.wheel is None
    (hb,) = amr.encode_heartbeat("OPERATIONAL", 17)
    cmd = amr.decode_command(hb)
    assert (hb.arbitration_id, cmd.kind, cmd.state, cmd.counter) == (0x700, CommandKind.HOST_HEARTBEAT, 2, 1)
    (off,) = amr.encode_enable(1, False)
    cmd = amr.decode_command(off)
    assert (off.arbitration_id, cmd.kind, cmd.wheel) == (0x102, CommandKind.SETPOINT, 1)
    assert (cmd.enabled, cmd.speed_rad_s, cmd.mode) == (False, 0.0, 0)
    with pytest.raises(FrameError) as e:
        amr.encode_heartbeat("PARTY")
    assert reason(e) == "range"


@pytest.mark.parametrize("wheel", [0, 1])
def test_odrive_round_trip(odrive, wheel):
    (msg,) = odrive.encode_feedback(wheel, 100.0, -7.5)
    assert msg.arbitration_id == wheel << 5 | 0x09
    motor = struct.unpack("<ff", msg.data)
    sign = -1 if wheel else 1
    assert motor[0] == pytest.approx(sign * 100.0 * 10 / TAU, rel=1e-6)
    assert motor[1] == pytest.approx(sign * -7.5 * 10 / TAU, rel=1e-6)
    fb = odrive.decode_message(msg)
    assert fb.position_rad == pytest.approx(100.0, rel=1e-6)
    assert fb.velocity_rad_s == pytest.approx(-7.5, rel=1e-6)
    assert fb.raw_count is None and fb.counter is None
    (sp,) = odrive.encode_setpoint(wheel, 3.0)
    assert sp.arbitration_id == wheel << 5 | 0x0D
    assert struct.unpack_from("<f", sp.data)[0] == pytest.approx(sign * 3.0 * 10 / TAU, rel=1e-6)
    assert odrive.decode_setpoint(sp)[1] == pytest.approx(3.0, rel=1e-6)


def test_odrive_heartbeat_enable_estop(odrive):
    fb = odrive.decode_message(odrive.encode_drive_heartbeat(1, "CLOSED_LOOP_CONTROL")[0])
    assert (fb.kind, fb.state, fb.status) == (FeedbackKind.HEARTBEAT, 8, FeedbackStatus.ENABLED)
    fb = odrive.decode_message(odrive.encode_drive_heartbeat(1, "IDLE", error_code=0x800)[0])
    assert fb.status == FeedbackStatus.FAULT and fb.error_code == 0x800
    (on,) = odrive.encode_enable(0, True)
    assert (on.arbitration_id, bytes(on.data)) == (0x007, bytes([8, 0, 0, 0]))
    assert odrive.decode_command(on).enabled is True
    assert odrive.decode_command(odrive.encode_enable(0, False)[0]).enabled is False
    stops = odrive.encode_estop()
    assert [(m.arbitration_id, m.dlc) for m in stops] == [(0x002, 0), (0x022, 0)]
    assert [odrive.decode_command(m).wheel for m in stops] == [0, 1]
    assert odrive.encode_heartbeat(2) == []


@pytest.mark.parametrize("wheel", [0, 1])
def test_vesc_round_trip(vesc, wheel):
    status, status5 = vesc.encode_feedback(wheel, 10.0, 3.0)
    assert (status.arbitration_id, status5.arbitration_id) == (9 << 8 | 23 + wheel, 27 << 8 | 23 + wheel)
    assert status.is_extended_id and status5.is_extended_id
    sign = -1 if wheel else 1
    erpm = int.from_bytes(status.data[:4], "big", signed=True)
    assert erpm == round(sign * 3.0 * 5 * 60 / TAU * 7)
    tacho = int.from_bytes(status5.data[:4], "big", signed=True)
    assert tacho == round(sign * 10.0 / TAU * 6 * 7 * 5)
    v, p = decode_all(vesc, [status, status5])
    assert v.position_rad is None and v.velocity_rad_s == pytest.approx(3.0, abs=TAU / 60 / 7 / 5)
    assert p.velocity_rad_s is None and p.position_rad == pytest.approx(10.0, abs=TAU / 210)
    assert p.counter_spec.ticks_per_wheel_rev == 210
    (sp,) = vesc.encode_setpoint(wheel, 3.0)
    assert (sp.arbitration_id, sp.is_extended_id, sp.dlc) == (3 << 8 | 23 + wheel, True, 4)
    assert int.from_bytes(sp.data, "big", signed=True) == erpm
    assert vesc.decode_setpoint(sp)[1] == pytest.approx(3.0, abs=TAU / 60 / 7 / 5)


def test_vesc_has_no_heartbeat_or_enable(vesc):
    assert vesc.encode_heartbeat(1) == [] and vesc.encode_enable(0, True) == []
    assert vesc.encode_drive_heartbeat(0, 1) == []
    assert [bytes(m.data) for m in vesc.encode_estop()] == [bytes(4), bytes(4)]  # SET_CURRENT 0 A


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
@SETTINGS
@given(speed=st.floats(-30.0, 30.0), position=st.floats(-1e4, 1e4))
def test_round_trip_any_value(protocols, profile, speed, position):
    p = protocols[profile]
    for wheel in (0, 1):
        fbs = decode_all(p, p.encode_feedback(wheel, position, speed))
        pos = next(f.position_rad for f in fbs if f.position_rad is not None)
        vel = next(f.velocity_rad_s for f in fbs if f.velocity_rad_s is not None)
        assert pos == pytest.approx(position, abs=0.03, rel=1e-6)
        assert vel == pytest.approx(speed, abs=0.02, rel=1e-6)
        got = p.decode_setpoint(p.encode_setpoint(wheel, speed)[0])[1]
        assert got == pytest.approx(speed, abs=0.02, rel=1e-6)


# ---- wrap-around of encoder counters ---------------------------------------------------------------------


def test_amr_drive_counter_wraps_like_firmware(amr):
    spec = amr.wheels[0].counter
    ticks = spec.ticks_per_wheel_rev
    before = (2**31 - 100) / ticks * TAU  # 100 ticks below the int32 maximum
    after = before + 300 / ticks * TAU  # 300 ticks later: the counter wrapped
    a, b = (amr.decode_message(amr.encode_feedback(0, x, 0.0)[0]) for x in (before, after))
    assert a.raw_count == 2**31 - 100 and b.raw_count == -(2**31) + 200
    assert struct.unpack_from("<i", amr.encode_feedback(0, after, 0.0)[0].data)[0] == -(2**31) + 200
    assert spec.delta(a.raw_count, b.raw_count) == 300
    assert spec.delta_rad(a.raw_count, b.raw_count) == pytest.approx(300 / ticks * TAU)
    assert b.position_rad < 0 < a.position_rad  # position_rad wraps with the counter
    # inverted wheel: counter runs backwards, the wheel angle still increases
    inv = amr.wheels[1].counter
    c, d = (amr.decode_message(amr.encode_feedback(1, x, 0.0)[0]) for x in (before, after))
    assert inv.direction == -1 and inv.delta(c.raw_count, d.raw_count) == -300
    assert inv.delta_rad(c.raw_count, d.raw_count) == pytest.approx(300 / ticks * TAU)


def test_vesc_tachometer_wraps(vesc):
    spec = vesc.wheels[0].counter
    start = (2**31 - 5) / spec.ticks_per_wheel_rev * TAU
    a = vesc.decode_message(vesc.encode_feedback(0, start, 0.0)[1])
    b = vesc.decode_message(vesc.encode_feedback(0, start + 10 / spec.ticks_per_wheel_rev * TAU, 0.0)[1])
    assert b.raw_count == -(2**31) + 5 and spec.delta(a.raw_count, b.raw_count) == 10


def test_counter_spec_unsigned():
    from amrbridge.can import CounterSpec
    spec = CounterSpec(16, False, 1000.0, 1)
    assert spec.from_rad(65537 / 1000 * TAU) == 1
    assert spec.delta(65530, 4) == 10 and spec.delta(4, 65530) == -10


# ---- frame errors ----------------------------------------------------------------------------------------


def test_unknown_id(amr, vesc):
    with pytest.raises(FrameError) as e:
        amr.decode(0x123, False, bytes(8))
    assert reason(e) == "unknown_id" and "0x123" in str(e.value)
    # an extended frame with a standard rx id is another frame
    with pytest.raises(FrameError) as e:
        amr.decode(0x201, True, bytes(8))
    assert reason(e) == "unknown_id"
    status = vesc.encode_feedback(0, 0.0, 0.0)[0]
    with pytest.raises(FrameError) as e:
        vesc.decode(status.arbitration_id, False, status.data)
    assert reason(e) == "unknown_id"


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
def test_bad_dlc(protocols, profile):
    p = protocols[profile]
    msg = p.encode_feedback(0, 1.0, 1.0)[0]
    for data in (bytes(msg.data)[:3], bytes(msg.data) + b"\x00", b""):
        with pytest.raises(FrameError) as e:
            p.decode(msg.arbitration_id, msg.is_extended_id, data)
        assert reason(e) == "bad_dlc" and e.value.frame and f"got {len(data)}" in str(e.value)


def test_crc_error(amr):
    msg = amr.encode_feedback(0, 1.0, 1.0)[0]
    data = bytearray(msg.data)
    data[2] ^= 0x10
    with pytest.raises(FrameError) as e:
        amr.decode(0x201, False, data)
    assert reason(e) == "crc" and "ENC_FB_1" in str(e.value)
    # the CRC covers the id: a valid frame of node 1 replayed on node 2's id is rejected
    with pytest.raises(FrameError) as e:
        amr.decode(0x202, False, msg.data)
    assert reason(e) == "crc"
    data = bytearray(msg.data)
    assert data[-1] == crc8_sae_j1850((0x201).to_bytes(2, "little") + bytes(data[:-1]))


def test_counter_jump(amr):
    checker = amr.new_counter_checker()
    frames = [amr.encode_feedback(0, 0.0, 0.0, counter=c)[0] for c in (14, 15, 16, 17, 19, 20, 20)]
    fbs = [amr.decode_message(m) for m in frames]
    for fb in fbs[:4]:  # 14, 15, 0, 1: the wrap is continuous
        assert checker.check(fb) is fb
    with pytest.raises(FrameError) as e:
        checker.check(fbs[4])  # 1 -> 3: a frame was lost
    assert reason(e) == "counter" and "1 -> 3" in str(e.value)
    checker.check(fbs[5])  # resynchronised on 3
    with pytest.raises(FrameError) as e:
        checker.check(fbs[6])  # 4 -> 4: frozen firmware
    assert reason(e) == "counter"
    # counters are per rx message: the heartbeat does not disturb the encoder's sequence
    checker.check(amr.decode_message(amr.encode_drive_heartbeat(0, 1, counter=9)[0]))
    tolerant = amr.new_counter_checker(allowed_skips=1)
    for fb in fbs[2:6]:
        tolerant.check(fb)
    checker.reset()
    checker.check(fbs[0])


def test_decode_range(amr, odrive):
    data = bytearray(amr.encode_feedback(0, 0.0, 0.0)[0].data)
    data[4:6] = (-32768).to_bytes(2, "little", signed=True)  # NOT_AVAILABLE
    data[7] = crc8_sae_j1850((0x201).to_bytes(2, "little") + bytes(data[:7]))
    with pytest.raises(FrameError) as e:
        amr.decode(0x201, False, bytes(data))
    assert reason(e) == "range" and e.value.signal == "Velocity"
    for bad in (math.nan, math.inf):
        with pytest.raises(FrameError) as e:
            odrive.decode(0x009, False, struct.pack("<ff", 1.0, bad))
        assert reason(e) == "range" and e.value.signal == "Vel_Estimate"


def test_frame_error_is_a_protocol_error():
    assert issubclass(FrameError, ProtocolError) and issubclass(FrameError, ValueError)


# ---- refused setpoints -----------------------------------------------------------------------------------


@pytest.mark.parametrize("profile,speed", [
    ("amr_drive", 327.68 / 10 + 0.01), ("amr_drive", -40.0), ("odrive", 1000.0 * TAU / 10 * 1.01),
    ("vesc", 2**31 / 7 / 5 / 60 * TAU * 1.01)])
def test_out_of_range_setpoint_refused(protocols, profile, speed):
    with pytest.raises(FrameError) as e:
        protocols[profile].encode_setpoint(0, speed)
    assert reason(e) == "range"


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoint_refused(protocols, profile, bad):
    with pytest.raises(FrameError) as e:
        protocols[profile].encode_setpoint(0, bad)
    assert reason(e) == "range"


def test_steering_setpoints_refused(amr):
    for bad in (math.nan, 3.2, -4.0):
        with pytest.raises(FrameError) as e:
            amr.encode_setpoint(2, 0.0, bad)
        assert reason(e) == "range"
    with pytest.raises(FrameError) as e:
        amr.encode_setpoint(0, 0.0, 0.5)  # wheel 0 has no steering
    assert reason(e) == "unsupported"


def test_float32_overflow_refused():
    """cantools itself would pack 1e39 into a float32 as +inf."""
    p = compile_protocol(ProtocolSpec("odrive", None, (WheelLink("w", 0),)))
    with pytest.raises(FrameError) as e:
        p.encode_feedback(0, 1e39 * TAU, 0.0)  # Pos_Estimate has no DBC range
    assert reason(e) == "range" and "float32" in str(e.value)


# ---- ids and filters -------------------------------------------------------------------------------------


def test_rx_ids_and_filters(amr, vesc):
    assert {(c.arbitration_id, c.is_extended_id) for c in amr.rx_ids} == {
        (0x201, False), (0x202, False), (0x203, False), (0x283, False),
        (0x701, False), (0x702, False), (0x703, False)}
    assert {c.arbitration_id for c in amr.firmware_rx_ids} == {0x000, 0x101, 0x102, 0x103, 0x700}
    assert [(c.arbitration_id, c.is_extended_id) for c in amr.estop_ids] == [(0x000, False)]
    assert [(c.arbitration_id, c.is_extended_id) for c in vesc.estop_ids] == [(0x117, True), (0x118, True)]
    assert all(f == {"can_id": c.arbitration_id, "can_mask": 0x7FF, "extended": False}
               for f, c in zip(amr.can_filters(), amr.rx_ids, strict=True))
    assert {(c.arbitration_id, c.is_extended_id) for c in vesc.rx_ids} == {
        (0x917, True), (0x918, True), (0x1B17, True), (0x1B18, True)}
    assert all(f["can_mask"] == 0x1FFFFFFF and f["extended"] for f in vesc.can_filters())


def test_filters_on_a_python_can_bus(vesc):
    """The filters let exactly the rx frames through (python-can's software filtering, same semantics as
    the SocketCAN kernel filters)."""
    channel = f"amrbridge-test-{random.randrange(1 << 30)}"
    with can.Bus(interface="virtual", channel=channel, can_filters=vesc.can_filters()) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        wanted = vesc.encode_feedback(0, 1.0, 1.0) + vesc.encode_feedback(1, 1.0, 1.0)
        unwanted = [can.Message(arbitration_id=0x917, is_extended_id=False, data=bytes(8)),  # standard 0x917
                    *vesc.encode_setpoint(0, 1.0), *vesc.encode_estop()]
        for m in unwanted + wanted:
            tx.send(m)
        got = []
        while (m := rx.recv(timeout=0.2)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert got == [(m.arbitration_id, m.is_extended_id) for m in wanted]


def test_protocol_is_frozen(amr):
    with pytest.raises(dataclasses.FrozenInstanceError):
        amr.profile = "odrive"
    assert amr.rx_messages[0].cycle_time_s == 0.01 and amr.rx_messages[0].fast


# ---- never anything but ProtocolError ------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
@SETTINGS
@given(data=st.data())
def test_random_frames_raise_only_protocol_errors(protocols, profile, data):
    p = protocols[profile]
    rx = data.draw(st.sampled_from(p.rx_messages))
    payload = data.draw(st.one_of(st.binary(max_size=8), st.binary(min_size=rx.length, max_size=rx.length)))
    if p.profile == "amr_drive" and len(payload) == rx.length and data.draw(st.booleans()):
        # a valid CRC, so the payload reaches the decoder and the range checks
        prefix = rx.can_id.arbitration_id.to_bytes(2, "little")
        payload = payload[:-1] + bytes([crc8_sae_j1850(prefix + payload[:-1])])
    try:
        fb = p.decode(rx.can_id.arbitration_id, rx.can_id.is_extended_id, payload, 1.0)
    except ProtocolError as e:
        assert e.reason in ("bad_dlc", "crc", "range")
        return
    assert fb.kind is rx.kind and fb.wheel == rx.wheel
    for value in (fb.position_rad, fb.velocity_rad_s, fb.steering_rad, fb.steering_rate_rad_s):
        assert value is None or math.isfinite(value)


@pytest.mark.parametrize("profile", ["amr_drive", "odrive", "vesc"])
@SETTINGS
@given(data=st.data())
def test_random_commands_raise_only_protocol_errors(protocols, profile, data):
    p = protocols[profile]
    cid = data.draw(st.sampled_from(p.firmware_rx_ids))
    msg = can.Message(arbitration_id=cid.arbitration_id, is_extended_id=cid.is_extended_id,
                      data=data.draw(st.binary(max_size=8)))
    try:
        p.decode_command(msg)
    except ProtocolError as e:
        assert e.reason in ("bad_dlc", "crc", "range")


# ---- fast decode == cantools decode ----------------------------------------------------------------------


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        (x == y and type(x) is type(y)) or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
        for x, y in zip(a, b, strict=True))


def _reference(message, data):
    ref = message.decode(data, decode_choices=False)
    return tuple(ref[s.name] for s in message.signals)


@pytest.fixture(scope="module")
def all_messages():
    out = []
    for name in ("amr_drive.dbc", "odrive_cansimple.dbc", "vesc.dbc"):
        out += cantools.database.load_file(str(DBC_DIR / name), strict=True).messages
    return out


def test_fast_decode_equals_cantools_for_every_message(all_messages):
    rng = random.Random(20260101)
    for message in all_messages:
        dec = compile_decoder(message)
        assert dec.fast, message.name
        n = message.length
        frames = [bytes(n), b"\xff" * n, b"\x80" * n, b"\x7f" * n]
        frames += [rng.randbytes(n) for _ in range(12)]
        for data in frames:
            assert _same(dec.unpack(data), _reference(message, data)), (message.name, data.hex())


@settings(max_examples=2000, deadline=None)
@given(data=st.data())
def test_fast_decode_equals_cantools_hypothesis(all_messages, data):
    message = data.draw(st.sampled_from(all_messages))
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    assert _same(compile_decoder(message).unpack(payload), _reference(message, payload))


# ---- a custom DBC: explicit mapping, other units, fallbacks, mapping errors ------------------------------

CUSTOM_DBC = """VERSION ""
NS_ :
BS_:
BU_: HOST DRV

BO_ 784 MY_ENC: 8 DRV
 SG_ Pos : 0|32@1- (0.01,0) [-21474836.48|21474836.47] "deg" HOST
 SG_ Vel : 39|16@0- (0.1,0) [-3276.7|3276.7] "rpm" HOST
 SG_ Flt : 48|1@1+ (1,0) [0|1] "bool" HOST
 SG_ Cnt : 52|4@1+ (1,0) [0|15] "count" HOST

BO_ 800 MY_STEER: 4 DRV
 SG_ Angle : 0|16@1- (0.01,0) [-180|180] "deg" HOST
 SG_ Rate : 16|16@1- (0.1,0) [-3276.7|3276.7] "deg/s" HOST

BO_ 528 MY_CMD: 6 HOST
 SG_ VelCmd : 0|16@1- (0.1,0) [-3000|3000] "rpm" DRV
 SG_ SteerCmd : 16|16@1- (0.01,0) [-180|180] "deg" DRV
 SG_ Mode : 32|2@1+ (1,0) [0|2] "enum" DRV

BO_ 2147483904 ODD: 8 DRV
 SG_ Straddle : 4|12@1+ (1,0) [0|4095] "ticks" HOST
 SG_ Mixed : 23|16@0+ (0.5,1) [0|0] "V" HOST
 SG_ Le : 32|16@1- (1,0) [0|0] "A" HOST

BO_ 900 MUXED: 8 DRV
 SG_ Sel M : 0|8@1+ (1,0) [0|1] "enum" HOST
 SG_ A m0 : 8|16@1+ (1,0) [0|0] "A" HOST
 SG_ B m1 : 8|16@1- (0.5,0) [0|0] "V" HOST

VAL_ 528 Mode 0 "OFF" 1 "VEL" 2 "VEL_STEER" ;
"""

CUSTOM_MAP = {"feedback": "MY_ENC", "position": "Pos", "velocity": "Vel", "flag_fault": "Flt",
              "counter": "Cnt",
              "steering_feedback": "MY_STEER", "steering_angle": "Angle", "steering_rate": "Rate",
              "setpoint": "MY_CMD", "setpoint_velocity": "VelCmd", "setpoint_steering": "SteerCmd",
              "setpoint_mode": "Mode", "setpoint_mode_velocity": "VEL", "setpoint_mode_steer": "VEL_STEER"}


@pytest.fixture
def custom_dbc(tmp_path) -> str:
    path = tmp_path / "x.dbc"
    path.write_text(CUSTOM_DBC)
    return str(path)


def custom(dbc: str, **changes) -> ProtocolSpec:
    messages = {k: v for k, v in {**CUSTOM_MAP, **changes}.items() if v is not None}
    link = WheelLink("w", None, gear_ratio=2.0, steering=True, messages=messages)
    return ProtocolSpec("custom", dbc, (link,))


def test_custom_profile_round_trip(custom_dbc):
    p = compile_protocol(custom(custom_dbc))
    (msg,) = p.encode_feedback(0, 1.0, -2.0, status=FeedbackStatus.FAULT, counter=4)
    fb = p.decode_message(msg)
    assert fb.position_rad == pytest.approx(1.0, abs=1e-3)
    assert fb.velocity_rad_s == pytest.approx(-2.0, abs=0.01)
    assert fb.status == FeedbackStatus.FAULT and fb.counter == 4 and fb.raw_count is None
    assert int.from_bytes(msg.data[4:6], "big", signed=True) == round(-2.0 * 2 * 60 / TAU * 10)  # big endian
    fb = p.decode_message(p.encode_steering_feedback(0, math.radians(30), math.radians(-5))[0])
    assert fb.steering_rad == pytest.approx(math.radians(30)) and fb.steering_rate_rad_s == pytest.approx(
        math.radians(-5), abs=1e-3)
    (cmd,) = p.encode_setpoint(0, 10.0, math.radians(-45))
    assert p.decode_setpoint(cmd) == (0, pytest.approx(10.0, abs=0.01), pytest.approx(math.radians(-45)))
    assert p.encode_estop() == [] and p.encode_enable(0, True) == []


def test_custom_without_mode_refuses_to_drop_the_steering_angle(custom_dbc):
    p = compile_protocol(custom(custom_dbc, setpoint_mode=None, setpoint_mode_velocity=None,
                                setpoint_mode_steer=None))
    with pytest.raises(FrameError) as e:
        p.encode_setpoint(0, 1.0)
    assert reason(e) == "unsupported"


def test_fallback_decoder_equals_cantools(custom_dbc):
    db = cantools.database.load_file(custom_dbc, strict=True)
    rng = random.Random(7)
    for name, fast in (("ODD", False), ("MUXED", False), ("MY_ENC", True), ("MY_CMD", True)):
        message = db.get_message_by_name(name)
        dec = compile_decoder(message)
        assert dec.fast is fast, name
        for _ in range(200):
            data = rng.randbytes(message.length)
            if name == "MUXED":
                data = bytes([rng.randrange(2)]) + data[1:]
                ref = message.decode(data, decode_choices=False)
                assert dec.unpack(data) == tuple(ref.get(s.name) for s in message.signals)
            else:
                assert _same(dec.unpack(data), _reference(message, data)), name


@pytest.mark.parametrize("changes,path,text", [
    ({"velocity": "Vel2"}, "protocol.wheels[0].messages.velocity", "signal 'Vel2' not in message 'MY_ENC' ("),
    ({"feedback": "NOPE"}, "protocol.wheels[0].messages.feedback", "message 'NOPE' not in "),
    ({"setpoint_steering": "Steer"}, "protocol.wheels[0].messages.setpoint_steering",
     "signal 'Steer' not in message 'MY_CMD'"),
    ({"counter": "RC"}, "protocol.wheels[0].messages.counter", "signal 'RC' not in any mapped message"),
    ({"setpoint_mode_velocity": "FAST"}, "protocol.wheels[0].messages.setpoint_mode_velocity",
     "'FAST' is not a value of signal 'Mode'"),
    ({"setpoint": None}, "protocol.wheels[0].messages.setpoint_velocity", "needs messages.setpoint"),
    ({"setpoint_velocity": None}, "protocol.wheels[0].messages.setpoint_velocity", "missing"),
    ({"steering_feedback": None}, "protocol.wheels[0].messages.steering_angle",
     "needs messages.steering_feedback"),
    ({"position": "Flt"}, "protocol.wheels[0].messages.position", "unit 'bool'"),
    ({"crc": "Cnt"}, "protocol.wheels[0].messages.crc", "last byte"),
])
def test_mapping_errors_name_the_path(custom_dbc, changes, path, text):
    with pytest.raises(ConfigError) as e:
        compile_protocol(custom(custom_dbc, **changes))
    assert e.value.path == path
    assert text in str(e.value) and str(e.value).startswith(path + ": ")
    if "not in" in text:
        assert custom_dbc in str(e.value)


def test_mapping_error_source_prefix(custom_dbc):
    with pytest.raises(ConfigError) as e:
        compile_protocol(custom(custom_dbc, velocity="Vel2"), source="robot.protocol")
    assert e.value.path == "robot.protocol.wheels[0].messages.velocity"


def test_tick_counter_needs_ticks_per_rev():
    with pytest.raises(ConfigError) as e:
        compile_protocol(ProtocolSpec("amr_drive", None, (WheelLink("w", 1),)))
    assert e.value.path == "protocol.wheels[0].ticks_per_rev" and "ENC_FB_1.Position" in str(e.value)


def test_named_profile_with_a_dbc_missing_a_message(tmp_path):
    text = (DBC_DIR / "amr_drive.dbc").read_text()
    path = tmp_path / "amr.dbc"
    path.write_text(text.replace("DRIVE_HB_1", "DRIVE_HEARTBEAT_1"))
    with pytest.raises(ConfigError) as e:
        compile_protocol(ProtocolSpec("amr_drive", str(path), (WheelLink("w", 1, ticks_per_rev=100),)))
    assert e.value.path == "protocol.wheels[0].messages.heartbeat"
    assert "'DRIVE_HB_1' not in" in str(e.value) and "default of profile 'amr_drive'" in str(e.value)


def test_steering_wheel_on_a_profile_without_steering():
    with pytest.raises(ConfigError) as e:
        compile_protocol(ProtocolSpec("odrive", None, (WheelLink("w", 1, steering=True),)))
    assert e.value.path == "protocol.wheels[0].messages.steering_feedback"


def test_two_wheels_one_message():
    spec = ProtocolSpec("amr_drive", None, (
        WheelLink("a", 1, ticks_per_rev=1),
        WheelLink("b", 2, ticks_per_rev=1, messages={"feedback": "ENC_FB_1"})))
    with pytest.raises(ConfigError) as e:
        compile_protocol(spec)
    assert e.value.path == "protocol.wheels[1].messages.feedback" and "wheels[0]" in str(e.value)


def test_a_database_in_memory_compiles_like_its_file(custom_dbc, vesc):
    # e.g. generated from a CANopen object dictionary: the compiler reads no file
    db = cantools.database.load_file(custom_dbc, database_format="dbc", strict=True)
    spec = ProtocolSpec("custom", "/nowhere/not-read.dbc", custom(custom_dbc).wheels)
    mem, from_file = compile_protocol(spec, db), compile_protocol(custom(custom_dbc))
    assert mem.dbc_path == "<in-memory>" and from_file.dbc_path == custom_dbc
    (msg,) = from_file.encode_feedback(0, 1.0, -2.0, counter=4)
    assert mem.decode_message(msg) == from_file.decode_message(msg)
    assert mem.rx_ids == from_file.rx_ids and mem.tx_ids == from_file.tx_ids
    # a path overrides the spec's
    links = (WheelLink("left", 23, gear_ratio=5.0, pole_pairs=7), WheelLink("right", 24, gear_ratio=5.0, pole_pairs=7))
    other = compile_protocol(ProtocolSpec("vesc", None, links), DBC_DIR / "vesc.dbc")
    assert other.dbc_path == str(DBC_DIR / "vesc.dbc") and other.rx_ids == vesc.rx_ids
    with pytest.raises(ConfigError, match="cannot load DBC") as e:
        compile_protocol(spec, "/nowhere/missing.dbc")
    assert e.value.path == "protocol.dbc"


def test_the_records_load_neither_cantools_nor_python_can():
    # the core (records, layouts, the feedback plan, the estimator, the batch executor) imports no codec library
    import subprocess
    import sys

    code = ("import sys; import amrbridge.can.protocol, amrbridge.feedback, amrbridge.feedback.batch, "
            "amrbridge.sim.plant; print(sorted(m for m in ('can', 'cantools', 'zenoh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_unloadable_dbc(tmp_path):
    with pytest.raises(ConfigError) as e:
        spec = ProtocolSpec("custom", str(tmp_path / "nope.dbc"), (WheelLink("w", messages=CUSTOM_MAP),))
        compile_protocol(spec)
    assert e.value.path == "protocol.dbc"


@pytest.mark.parametrize("kwargs,path", [
    ({"gear_ratio": 0.0}, "gear_ratio"), ({"gear_ratio": math.nan}, "gear_ratio"),
    ({"gear_ratio": True}, "gear_ratio"), ({"pole_pairs": 0}, "pole_pairs"),
    ({"ticks_per_rev": -1}, "ticks_per_rev"), ({"node_id": -3}, "node_id"), ({"steering": 1}, "steering"),
    ({"messages": {"speed": "X"}}, "messages.speed"), ({"messages": {"feedback": ""}}, "messages.feedback"),
])
def test_wheel_link_validation(kwargs, path):
    with pytest.raises(ConfigError) as e:
        WheelLink("w", **kwargs)
    assert e.value.path == path
