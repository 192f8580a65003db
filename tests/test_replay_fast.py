"""``amrbridge.replay_fast`` (the candump reader + the batch executor of the feedback plan): the vectorised
replay equals ``replay(can.LogReader(path))`` on logs synthesised with the firmware-side encoders, and steps
aside (None) whenever it could not; ``amrbridge replay`` prints the same either way."""

from __future__ import annotations

import copy
import gzip
import json
import math
import random
from pathlib import Path

import can
import numpy as np
import pytest

from amrbridge.can import candump
from amrbridge.can.fastdecode import crc8_sae_j1850
from amrbridge.can.protocol import EXT_FLAG, compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config
from amrbridge.feedback import batch, compile_plan
from amrbridge.replay import replay
from amrbridge.replay_fast import replay_fast

CFG = Path(__file__).resolve().parents[1] / "config"
START = 1_700_000_000.0
RATE = 100.0
TAU = 2 * math.pi
#: config → (heartbeat state, holonomic)
DRIVES = {"differential": ("ENABLED", False), "skid_steer": ("ENABLED", False),
          "mecanum": ("CLOSED_LOOP_CONTROL", True), "omni": ("ENABLED", True),
          "vesc_differential": (None, False)}


def drive(name: str):
    cfg = load_config(CFG / f"{name}.yaml")
    return cfg, compile_protocol(cfg.protocol)


def synthesise(cfg, p, *, seconds: float = 3.0, heartbeat: str | None = None, foreign: bool = True,
               shuffle: random.Random | None = None, holonomic: bool = False) -> list[can.Message]:
    """Every wheel's feedback at RATE Hz (frames of a cycle 0.1 ms apart, in wheel order or shuffled per
    cycle) for a twist that keeps changing; tick counters start 300 ticks short of their int32 wrap in the
    direction they count, so they wrap within the first second. Drive heartbeats at 10 Hz, and foreign
    traffic: an unknown 11-bit id, a 29-bit id, a consumed id sent as 29-bit, the bridge's own setpoint id."""
    model = cfg.drive.model
    n = model.n_wheels
    angle = np.zeros(n)
    first = np.asarray(model.inverse(twist_at(0.0, holonomic)).wheel_speeds)
    for i, w in enumerate(p.wheels):
        if w.counter is not None:  # raw count ±(2**31 - 300), on the side it counts towards
            towards = math.copysign(1.0, first[i] * w.counter.direction)
            angle[i] = (2**31 - 300) * towards * TAU / w.counter.ticks_per_wheel_rev * w.counter.direction
    sent_setpoint = p.encode_setpoint(0, 0.0)[0]
    out: list[can.Message] = []
    for k in range(int(seconds * RATE)):
        t = k / RATE
        speeds = np.asarray(model.inverse(twist_at(t, holonomic)).wheel_speeds)
        order = list(range(n))
        if shuffle is not None:
            shuffle.shuffle(order)
        cycle = []
        for i in order:
            cycle += p.encode_feedback(i, float(angle[i]), float(speeds[i]), counter=k)
        if heartbeat is not None and k % 10 == 3:
            for i in range(n):
                cycle += p.encode_drive_heartbeat(i, heartbeat, counter=k // 10)
        if foreign and k % 7 == 0:
            cycle += [can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x01\x02"),
                      can.Message(arbitration_id=0x18FF0001, is_extended_id=True, data=bytes(range(8))),
                      can.Message(arbitration_id=0x201, is_extended_id=True, data=bytes(8)),
                      can.Message(arbitration_id=sent_setpoint.arbitration_id,
                                  is_extended_id=sent_setpoint.is_extended_id, data=bytes(sent_setpoint.data))]
        for j, m in enumerate(cycle):
            m.timestamp = START + t + j * 1e-4
        out += cycle
        angle += speeds / RATE
    return out


def twist_at(t: float, holonomic: bool) -> np.ndarray:
    return np.array([0.4 + 0.3 * math.sin(0.7 * t), 0.25 * math.cos(0.9 * t) if holonomic else 0.0,
                     0.8 * math.sin(1.3 * t + 0.5)])


def write_log(path: Path, msgs: list[can.Message], *, writer: str = "python-can") -> Path:
    """python-can's writer (" T" direction suffix, channel vcan0) or candump -L's form (no suffix)."""
    if writer == "python-can":
        with can.Logger(str(path)) as logger:
            for m in msgs:
                logger.on_message_received(m)
    else:
        lines = [f"({m.timestamp:.6f}) can0 {m.arbitration_id:{'08X' if m.is_extended_id else '03X'}}"
                 f"#{bytes(m.data).hex().upper()}\n" for m in msgs]
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "wt") as f:
            f.writelines(lines)
    return path


def exact(path: Path, cfg, p):
    with can.LogReader(path) as reader:
        return replay(reader, p, cfg.drive.model, cfg.drive.odometry.integration)


def fast(path: Path, cfg, p, reasons: list[str] | None = None):
    return replay_fast(path, p, cfg.drive.model, cfg.drive.odometry.integration,
                       explain=None if reasons is None else reasons.append)


def assert_same(got, want, tol: float = 1e-9) -> None:
    assert got is not None
    assert (got.frames, got.used, got.ignored, got.bad, got.steps) == (want.frames, want.used, want.ignored,
                                                                        want.bad, want.steps)
    assert (got.first_stamp, got.last_stamp) == (want.first_stamp, want.last_stamp)
    for c in ("t", "vx", "vy", "wz"):  # the same arithmetic in the same order: bit for bit
        assert np.array_equal(getattr(got, c), getattr(want, c)), c
    assert np.max(np.abs(got.x - want.x), initial=0.0) <= tol
    assert np.max(np.abs(got.y - want.y), initial=0.0) <= tol
    assert np.max(np.abs(np.remainder(got.theta - want.theta + math.pi, TAU) - math.pi), initial=0.0) <= tol
    assert math.hypot(got.pose.x - want.pose.x, got.pose.y - want.pose.y) <= tol
    assert abs(math.remainder(got.pose.theta - want.pose.theta, TAU)) <= tol


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """config name → (cfg, protocol, messages, path of the python-can log)."""
    root = tmp_path_factory.mktemp("fast")
    out = {}
    for name, (hb, holo) in DRIVES.items():
        cfg, p = drive(name)
        msgs = synthesise(cfg, p, heartbeat=hb, holonomic=holo)
        out[name] = cfg, p, msgs, write_log(root / f"{name}.log", msgs)
    return out


# ---------------------------------------------------------------------------------------------- equality
@pytest.mark.parametrize("name", list(DRIVES))
def test_equal_to_replay(logs, name):
    cfg, p, msgs, path = logs[name]
    want = exact(path, cfg, p)
    got = fast(path, cfg, p)
    assert_same(got, want)
    # the log is what it claims: heartbeats and foreign ids counted, the robot moved and turned
    foreign = 4 * len(range(0, 300, 7))
    assert got.ignored == foreign and got.used == len(msgs) - foreign and got.bad == {}
    assert got.steps >= 290 and math.hypot(got.pose.x, got.pose.y) > 0.5 and np.ptp(got.wz) > 0.5


@pytest.mark.parametrize("name", ["differential", "skid_steer", "omni", "vesc_differential"])
def test_counters_wrap(logs, name):
    cfg, p, msgs, _ = logs[name]
    consumed = {c.key for c in p.rx_ids}
    raws: dict[int, list[int]] = {}
    for m in msgs:
        if m.arbitration_id | (0x80000000 if m.is_extended_id else 0) in consumed:
            fb = p.decode_message(m)
            if fb.raw_count is not None:
                raws.setdefault(fb.wheel, []).append(fb.raw_count)
    # every wheel's counter went past int32's end: 2**31 - 1 → -2**31 (or back)
    assert [min(r) < -2**30 and max(r) > 2**30 for r in raws.values()] == [True] * len(p.wheels)


@pytest.mark.parametrize("name", ["differential", "mecanum", "vesc_differential"])
def test_candump_form_and_gzip(tmp_path, name):
    cfg, p = drive(name)
    msgs = synthesise(cfg, p, heartbeat=DRIVES[name][0], holonomic=DRIVES[name][1])
    for path in (write_log(tmp_path / "drive.log", msgs, writer="candump"),
                 write_log(tmp_path / "drive.log.gz", msgs, writer="candump")):
        assert_same(fast(path, cfg, p), exact(path, cfg, p))


def test_a_log_too_big_to_hold_goes_frame_by_frame(tmp_path, logs, monkeypatch):
    cfg, p, msgs, path = logs["differential"]
    gz = write_log(tmp_path / "drive.log.gz", msgs, writer="candump")
    assert fast(path, cfg, p) is not None and fast(gz, cfg, p) is not None
    assert path.stat().st_size > 10_000 and len(gzip.decompress(gz.read_bytes())) > 10_000
    monkeypatch.setattr(candump, "MAX_BYTES", 10_000)
    for log in (path, gz):
        reasons: list[str] = []
        assert fast(log, cfg, p, reasons) is None
        assert len(reasons) == 1 and "larger than" in reasons[0], reasons


@pytest.mark.parametrize("name", ["skid_steer", "mecanum", "omni"])
def test_wheel_order_changing_every_cycle(tmp_path, name):
    cfg, p = drive(name)
    msgs = synthesise(cfg, p, shuffle=random.Random(7), holonomic=DRIVES[name][1])
    path = write_log(tmp_path / "shuffled.log", msgs)
    assert_same(fast(path, cfg, p), exact(path, cfg, p))


@pytest.mark.parametrize("name", ["skid_steer", "mecanum"])
def test_log_starting_mid_motion(tmp_path, logs, name):
    cfg, p, msgs, _ = logs[name]
    for skip in (1, 2, 5 * cfg.drive.model.n_wheels + 3, 151):  # inside a cycle, while moving
        path = write_log(tmp_path / f"mid{skip}.log", msgs[skip:])
        want = exact(path, cfg, p)
        assert want.steps > 250 and want.first_stamp > START
        assert_same(fast(path, cfg, p), want)


def test_steps_need_every_wheel(tmp_path):
    cfg, p = drive("differential")
    msgs = [m for m in synthesise(cfg, p) if m.arbitration_id != 0x202]  # the right wheel never reports
    path = write_log(tmp_path / "one.log", msgs)
    got = fast(path, cfg, p)
    assert_same(got, exact(path, cfg, p))
    assert got.steps == 0 and got.used > 0


# ---------------------------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("name", list(DRIVES))
def test_batch_decode_equals_cantools(logs, name):
    cfg, p, msgs, path = logs[name]
    frames = candump.parse(path.read_bytes())
    key = frames.arbitration_id | np.where(frames.extended, EXT_FLAG, 0)
    checked = 0
    for e in compile_plan(p, cfg.drive.model).entries:
        message = p.database.get_message_by_name(e.name)
        rows = frames.data[key == e.key]
        for i, signal in enumerate(message.signals):
            values = batch.signal_values(e, rows, i)
            for r in range(0, len(rows), 5):
                want = message.decode(bytes(rows[r, :message.length]), decode_choices=False)[signal.name]
                assert values[r] == want, (e.name, signal.name, r)
                checked += 1
    assert checked > 500


def test_parser_equals_python_can(tmp_path):
    rng = random.Random(3)
    lines = []
    for _ in range(3000):
        seconds = rng.choice([rng.randrange(10), rng.randrange(10**4), rng.randrange(10**9, 2 * 10**9)])
        frac = rng.choice([3, 6])
        stamp = f"{seconds}.{rng.randrange(10**frac):0{frac}d}"
        ext = rng.random() < 0.3
        cid = f"{rng.randrange(1 << 29):08X}" if ext else f"{rng.randrange(1 << 11):03X}"
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9))).hex()
        data = data.upper() if rng.random() < 0.5 else data
        tail = rng.choice(["", " R", " T"])
        lines.append(f"({stamp}) {rng.choice(['can0', 'x'])} {cid}#{data}{tail}")
        if rng.random() < 0.01:
            lines.append("")  # python-can skips empty lines
    path = tmp_path / "mixed.log"
    path.write_text("\n".join(lines))  # no final newline either
    frames = candump.parse(path.read_bytes())
    msgs = list(can.LogReader(path))
    assert len(frames.stamp) == len(msgs) == 3000
    for i, m in enumerate(msgs):
        assert frames.stamp[i] == m.timestamp
        assert (frames.arbitration_id[i], frames.extended[i]) == (m.arbitration_id, m.is_extended_id)
        assert frames.data[i, :frames.dlc[i]].tobytes() == bytes(m.data) and frames.dlc[i] == m.dlc


# ---------------------------------------------------------------------------------------------- fallbacks
def _reframe(p, m: can.Message, data: bytes) -> can.Message:
    """``m`` with new data and a valid amr_drive CRC."""
    body = bytes(data[:7])
    crc = crc8_sae_j1850(m.arbitration_id.to_bytes(2, "little") + body)
    return can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=False,
                       data=body + bytes([crc]))


def _corrupt(kind: str, cfg, p, msgs: list[can.Message]) -> list[can.Message]:
    msgs = [copy.copy(m) for m in msgs]  # the fixture's messages stay as they are
    j = next(j for j, m in enumerate(msgs) if m.arbitration_id == 0x201 and m.timestamp > START + 1)
    m = msgs[j]
    if kind == "crc":
        data = bytearray(m.data)
        data[1] ^= 0x10
        msgs[j] = can.Message(timestamp=m.timestamp, arbitration_id=0x201, is_extended_id=False, data=data)
    elif kind == "counter":  # a lost drive heartbeat: its rolling counter skips one
        msgs.remove(next(x for x in msgs if x.arbitration_id == 0x701 and x.timestamp > START + 1))
    elif kind == "bad_dlc":
        msgs[j] = can.Message(timestamp=m.timestamp, arbitration_id=0x201, is_extended_id=False, data=m.data[:6])
    elif kind in ("range", "range_first"):  # DriveState 7 (VAL_ 0…4), with a valid CRC; mid-log or the first
        hb = next(i for i, x in enumerate(msgs) if x.arbitration_id == 0x701
                  and (kind == "range_first" or x.timestamp > START + 1))
        msgs[hb] = _reframe(p, msgs[hb], b"\x07" + bytes(msgs[hb].data[1:]))
    elif kind == "irregular":  # the left wheel reports twice in one cycle (counters and CRCs fixed up)
        msgs.insert(j + 1, copy.copy(m))
        return _renumber(p, msgs, 0x201)
    elif kind == "same_stamp":  # cycle 100 stamped like cycle 99 (both bare): the estimator merges the two sets
        for x in msgs:
            if START + 1.0 <= x.timestamp < START + 1.0 + 5e-4:
                x.timestamp = START + 0.99 + 1e-4
    return msgs


def _renumber(p, msgs: list[can.Message], can_id: int) -> list[can.Message]:
    """Rolling counters of ``can_id`` renumbered 0, 1, 2, … (CRC recomputed): only the order is irregular."""
    out, k = [], 0
    for m in msgs:
        if m.arbitration_id == can_id and not m.is_extended_id:
            data = bytearray(m.data)
            data[6] = (data[6] & 0x0F) | ((k % 16) << 4)
            m = _reframe(p, m, bytes(data))
            k += 1
        out.append(m)
    return out


@pytest.mark.parametrize("kind, reason, bad", [
    # a frame refused for its CRC, DLC or range is missing from the rolling-counter sequence: the next one of
    # that id counts as a counter error too, as in the bridge (not after the very first frame of the id)
    ("crc", "crc", {"crc": 1, "counter": 1}),
    ("counter", "counter", {"counter": 1}),
    ("bad_dlc", "bad_dlc", {"bad_dlc": 1, "counter": 1}),
    ("range", "range", {"range": 1, "counter": 1}),
    ("range_first", "range", {"range": 1}),
    ("irregular", "stamps do not increase", {}),
    ("same_stamp", "stamps do not increase", {}),
])
def test_what_replay_would_flag_falls_back(tmp_path, capsys, logs, kind, reason, bad):
    cfg, p, msgs, _ = logs["differential"]
    path = write_log(tmp_path / f"{kind}.log", _corrupt(kind, cfg, p, msgs))
    reasons: list[str] = []
    assert fast(path, cfg, p, reasons) is None
    assert len(reasons) == 1 and reason in reasons[0], reasons
    assert exact(path, cfg, p).bad == bad
    assert_cli_same(capsys, CFG / "differential.yaml", path, fast_path=False)


def test_a_lost_frame_falls_back(tmp_path, capsys, logs):
    # ODrive frames carry no rolling counter: a lost encoder frame only shows in the sets (the per-frame rule
    # pairs the samples by time again at the next set; the batch leaves that to it)
    cfg, p, msgs, _ = logs["mecanum"]
    enc = p.database.get_message_by_name(p.wheels[0].messages["feedback"]).frame_id
    j = next(j for j, m in enumerate(msgs) if m.arbitration_id == enc and m.timestamp > START + 1)
    path = write_log(tmp_path / "lost.log", msgs[:j] + msgs[j + 1:])
    reasons: list[str] = []
    assert fast(path, cfg, p, reasons) is None
    assert len(reasons) == 1 and ("one sample of every wheel" in reasons[0] or "carried" in reasons[0]), reasons
    lossy, clean = exact(path, cfg, p), replay(msgs, p, cfg.drive.model, cfg.drive.odometry.integration)
    assert lossy.bad == {} and lossy.steps >= clean.steps - 1
    assert math.hypot(lossy.pose.x - clean.pose.x, lossy.pose.y - clean.pose.y) < 1e-5
    assert_cli_same(capsys, CFG / "mecanum.yaml", path, fast_path=False)


@pytest.mark.parametrize("line, reason", [
    ("(1700000001.500000) vcan0 201##10011223344556677 T", "CAN FD"),
    ("(1700000001.500000) vcan0 201#R T", "remote"),
    ("(1700000001.500000) vcan0 20000080#0000000000000000", "error frame"),
    ("(1700000001.500000)  vcan0 555#00 T", "irregular line"),
    ("(1700000001.500000) vcan0 555#00\r", "irregular line"),
    ("(9999999999.999999) vcan0 555#00 T", "2**53"),  # float64 cannot hold every such stamp exactly
])
def test_frames_it_does_not_parse_fall_back(tmp_path, capsys, logs, line, reason):
    cfg, p, _, path = logs["differential"]
    text = path.read_text().splitlines(keepends=True)
    text.insert(len(text) // 2, line + "\n")
    odd = tmp_path / "odd.log"
    odd.write_text("".join(text), newline="")
    reasons: list[str] = []
    assert fast(odd, cfg, p, reasons) is None and reason in reasons[0], reasons
    assert_cli_same(capsys, CFG / "differential.yaml", odd, fast_path=False)


def test_steered_drive_and_other_formats_fall_back(tmp_path, capsys):
    cfg, p = drive("steered")
    msgs = []
    for k in range(100):
        for i in range(3):
            msgs += p.encode_steering_feedback(i, 0.1 * math.sin(k / 20), counter=k, timestamp=START + k / RATE)
            msgs += p.encode_feedback(i, 0.05 * k, 5.0, counter=k, timestamp=START + k / RATE)
    path = write_log(tmp_path / "steered.log", msgs)
    reasons: list[str] = []
    assert fast(path, cfg, p, reasons) is None and "steered" in reasons[0]
    assert exact(path, cfg, p).steps > 90
    assert_cli_same(capsys, CFG / "steered.yaml", path, fast_path=False)
    cfg, p = drive("differential")
    asc = write_log(tmp_path / "drive.asc", synthesise(cfg, p))
    reasons.clear()
    assert fast(asc, cfg, p, reasons) is None and ".asc" in reasons[0]


def test_plans_it_does_not_run_are_refused_before_reading():
    cfg, p = drive("steered")
    with pytest.raises(batch.NotApplicable, match="steered"):
        batch.check_plan(compile_plan(p, cfg.drive.model))
    cfg, p = drive("differential")
    batch.check_plan(compile_plan(p, cfg.drive.model))  # runs


# ---------------------------------------------------------------------------------------------- CLI
def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_cli_same(capsys, config: Path, path: Path, *, fast_path: bool) -> None:
    """Default and --exact print the same JSON (the pose to 1e-9: summation order), --verbose the path."""
    code, out, err = run(capsys, "replay", "-c", config, path, "-q", "-v")
    assert code == 0 and ("fast path (" in err) == fast_path and ("per-frame path" in err) != fast_path, err
    code2, out2, _ = run(capsys, "replay", "-c", config, path, "-q", "--exact")
    assert code2 == 0
    a, b = json.loads(out), json.loads(out2)
    assert list(a) == list(b)
    for k in ("x", "y", "theta"):
        assert abs(a.pop(k) - b.pop(k)) <= 1e-9
    assert a == b


@pytest.mark.parametrize("name", list(DRIVES))
def test_cli_fast_and_exact_print_the_same(capsys, logs, name):
    _, _, _, path = logs[name]
    assert_cli_same(capsys, CFG / f"{name}.yaml", path, fast_path=True)


def test_cli_fast_path_output_files(capsys, tmp_path, logs):
    _, _, _, path = logs["skid_steer"]
    csv = {}
    for flag in ("--quiet", "--exact"):
        csv[flag] = tmp_path / f"{flag[2:]}.csv"
        code, _, err = run(capsys, "replay", "-c", CFG / "skid_steer.yaml", path, flag, "--csv", csv[flag],
                           "--progress")
        assert code == 0
    a = np.loadtxt(csv["--quiet"], delimiter=",", skiprows=1)
    b = np.loadtxt(csv["--exact"], delimiter=",", skiprows=1)
    assert a.shape == b.shape and a.shape[0] > 290 and np.allclose(a, b, rtol=0, atol=1e-9)
    code, _, err = run(capsys, "replay", "-c", CFG / "skid_steer.yaml", path, "--progress")
    assert code == 0 and err.startswith("\r[") and "100.0%" in err and err.endswith("\n")


@pytest.mark.parametrize("signal, change, implausible", [
    # motor rev/s: inside the DBC range (±1000), beyond max_feedback_speed at the wheel (900 / 10 · 2π = 565 rad/s)
    ("Vel_Estimate", lambda v: 900.0, 1),
    ("Pos_Estimate", lambda v: v + 1000.0, 2),  # a jump there and one back: each re-baselines the wheel
])
def test_implausible_feedback_is_counted_and_left_to_the_exact_path(tmp_path, capsys, logs, signal, change,
                                                                     implausible):
    cfg, p, msgs, _ = logs["mecanum"]  # ODrive: float payloads, no CRC — what the plausibility check is for
    db, model, max_speed = p.database, cfg.drive.model, cfg.control.max_feedback_speed
    enc = db.get_message_by_name(p.wheels[0].messages["feedback"])
    j = next(j for j, m in enumerate(msgs) if m.arbitration_id == enc.frame_id and m.timestamp > START + 1)
    values = db.decode_message(enc.frame_id, bytes(msgs[j].data))
    values[signal] = change(values[signal])
    msgs = list(msgs)
    msgs[j] = can.Message(timestamp=msgs[j].timestamp, arbitration_id=enc.frame_id, is_extended_id=False,
                          data=enc.encode(values))
    clean = replay(logs["mecanum"][2], p, model, max_speed=max_speed)
    want = replay(msgs, p, model, max_speed=max_speed)
    assert want.bad == {"implausible": implausible} and want.used == clean.used - implausible
    assert math.hypot(want.pose.x - clean.pose.x, want.pose.y - clean.pose.y) < 0.05  # no 1000-rev jump
    path = write_log(tmp_path / "implausible.log", msgs)
    reasons: list[str] = []
    assert replay_fast(path, p, model, max_speed=max_speed, explain=reasons.append) is None
    assert len(reasons) == 1 and "implausible" in reasons[0], reasons
    assert replay_fast(path, p, model) is not None  # without a bound there is nothing to refuse
    code, out, _ = run(capsys, "replay", "-c", CFG / "mecanum.yaml", path, "-q")
    assert code == 0 and json.loads(out)["bad"] == {"implausible": implausible}
    assert_cli_same(capsys, CFG / "mecanum.yaml", path, fast_path=False)
