"""The feedback plan compiled from each shipped profile and drive: which id is which wheel's, what it carries,
how it is checked — read against the DBCs' own definitions (dbc/*.dbc, the README's protocol section)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from amrbridge.can.protocol import EXT_FLAG, FeedbackKind, compile_protocol
from amrbridge.config import load_config
from amrbridge.feedback import Carries, FeedbackPipeline, compile_plan

CFG = Path(__file__).resolve().parents[1] / "config"


def plan_of(name: str, **kw):
    cfg = load_config(CFG / f"{name}.yaml")
    p = compile_protocol(cfg.protocol)
    return cfg, p, compile_plan(p, cfg.drive.model, **kw)


def test_amr_drive_differential():
    # ENC_FB_n 0x200+n: int32 tick counter, velocity, status bits, rolling counter, CRC; DRIVE_HB_n 0x700+n
    _, _, plan = plan_of("differential", max_speed=500.0)
    by = {e.key: e for e in plan.entries}
    assert set(by) == {0x201, 0x202, 0x701, 0x702}
    for n, wheel in ((1, "left"), (2, "right")):
        enc, hb = by[0x200 + n], by[0x700 + n]
        assert (enc.name, enc.wheel_name, enc.kind, enc.measured) == (f"ENC_FB_{n}", wheel, FeedbackKind.ENCODER, True)
        assert enc.carries == Carries.COUNTER | Carries.VELOCITY and enc.carries.position and not enc.velocity_only
        assert enc.checks == ("bad_dlc", "crc", "range", "counter", "implausible")
        assert hb.kind is FeedbackKind.HEARTBEAT and hb.carries == Carries.HEARTBEAT
        assert "implausible" not in hb.checks and {"crc", "counter"} <= set(hb.checks)
    assert plan.measured == (0, 1) and plan.heartbeat_expected == (True, True)


def test_odrive_mecanum():
    # Get_Encoder_Estimates (node << 5 | 0x09): float32 position [rev] and velocity: no CRC, no counter
    cfg, p, plan = plan_of("mecanum", max_speed=500.0)
    enc = [e for e in plan.entries if e.kind is FeedbackKind.ENCODER]
    assert [e.key for e in enc] == [(w.node_id << 5) | 0x09 for w in p.wheels]
    assert all(e.carries == Carries.ANGLE | Carries.VELOCITY for e in enc)
    assert all(e.checks == ("bad_dlc", "range", "implausible") for e in enc)  # floats: NaN / inf are out of range
    assert plan.heartbeat_expected == (True,) * 4


def test_vesc_speed_and_tachometer_are_separate_messages():
    # STATUS (cmd 9, 29-bit): ERPM only; STATUS_5 (cmd 27): the tachometer (a tick counter); no CRC, counter
    cfg, p, plan = plan_of("vesc_differential", max_speed=500.0)
    ids = {e.key: e for e in plan.entries}
    for c in (23, 24):
        status, status5 = ids[(9 << 8 | c) | EXT_FLAG], ids[(27 << 8 | c) | EXT_FLAG]
        assert status.carries == Carries.VELOCITY and status.velocity_only
        assert status5.carries == Carries.COUNTER and not status5.velocity_only
        assert status.wheel == status5.wheel and status.checks == status5.checks == ("bad_dlc", "implausible")
    assert plan.heartbeat_expected == (False, False)  # VESC sends no heartbeat: none is expected


def test_steering_and_unbounded_plans():
    _, _, plan = plan_of("steered")  # no max_speed: nothing is refused as implausible
    kinds = [e.kind for e in plan.entries]
    assert kinds.count(FeedbackKind.STEERING) == 3
    assert all("implausible" not in e.checks for e in plan.entries)
    assert math.isinf(plan.max_speed)
    steer = [e for e in plan.entries if e.kind is FeedbackKind.STEERING]
    assert all(e.carries == Carries.STEERING for e in steer)


def test_describe_names_every_id():
    _, _, plan = plan_of("vesc_differential", max_speed=500.0)
    lines = plan.describe()
    assert len(lines) == len(plan.entries) == 4
    assert lines[0].startswith("STATUS_23 (0x917 ext): wheel left velocity; checks bad_dlc, implausible")


def test_wrong_wheel_count_and_bound_are_refused():
    cfg, p, _ = plan_of("differential")
    with pytest.raises(ValueError, match="wheels"):
        compile_plan(p, load_config(CFG / "skid_steer.yaml").drive.model)
    with pytest.raises(ValueError, match="max_speed"):
        compile_plan(p, cfg.drive.model, max_speed=0.0)


def test_pipeline_interface():
    # what the bridge (and its core) read: the seam of issue 9
    cfg, p, _ = plan_of("differential")
    pipe = FeedbackPipeline(p, cfg.drive.model, max_speed=cfg.control.max_feedback_speed)
    assert list(pipe.last_rx) == [-math.inf] * 2 and list(pipe.last_hb) == [-math.inf] * 2
    assert pipe.heartbeat_expected == [True, True]
    pipe.restart_clocks(5.0)
    assert list(pipe.last_rx) == [5.0, 5.0] and list(pipe.last_hb) == [5.0, 5.0]
    (enc,) = p.encode_feedback(1, 0.5, 1.0, counter=3, timestamp=10.0)
    (hb,) = p.encode_drive_heartbeat(0, "ENABLED", counter=1)
    assert pipe.on_frame(0x202, bytes(enc.data), 10.0, 6.0) is None
    assert pipe.on_frame(0x701, bytes(hb.data), 10.0, 7.0) is None
    assert list(pipe.last_rx) == [5.0, 6.0] and list(pipe.last_hb) == [7.0, 5.0]
    with pytest.raises(Exception, match="not a frame this protocol receives") as exc:
        pipe.on_frame(0x555, b"\x00", 10.0, 8.0)
    assert exc.value.reason == "unknown_id"
    with pytest.raises(Exception) as exc:  # the same counter again: a frozen drive
        pipe.on_frame(0x202, bytes(enc.data), 10.01, 8.0)
    assert exc.value.reason == "counter"
    pipe.rebaseline()  # forgets counters: the same frame is fine again
    assert pipe.on_frame(0x202, bytes(enc.data), 10.02, 9.0) is None
