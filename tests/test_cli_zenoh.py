"""``amrbridge pose`` and ``amrbridge cmd`` against a stand-in bridge: a plain zenoh peer in the test.

The stand-in listens on a free 127.0.0.1 port with multicast and gossip off (``loopback_config``); the CLIs
connect to it in client mode. Nothing here leaves loopback.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from amrbridge.cli import main, pose_cmd
from amrbridge.errors import LinkError
from amrbridge.messages import Command, EstopAction, decode_cmd_vel, decode_estop, decode_twist_cdr
from amrbridge.transport import loopback_config, open_session
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "amr/t1"
POSE = {"stamp": 12.5, "seq": 7, "x": 1.25, "y": -0.5, "theta": 0.75, "vx": 0.2, "vy": 0.0, "wz": 0.1}
WHEELS = [{"name": "left", "speed": 1.5, "position": 12.25, "steering": None, "age": 0.01, "status": 0},
          {"name": "right", "speed": 1.75, "position": 12.5, "steering": None, "age": 0.02, "status": 0}]
STATUS = {"state": "running", "robot": "t1", "last_error": "feedback lost on left", "faults": {},
          "checks": {"estop": False, "feedback_ok": True, "bus_ok": True}}
ZERO = Command(0.0, 0.0, 0.0)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class StandIn:
    """The bridge's side of the key space: records everything under ``amr/**``, can publish and answer."""

    def __init__(self, session: zenoh.Session, endpoint: str) -> None:
        self.session = session
        self.endpoint = endpoint
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes, str]] = []
        self.entities = [session.declare_subscriber("amr/**", self._record)]

    def _record(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

    def on(self, key: str) -> list[tuple[bytes, str]]:
        with self.lock:
            return [(p, e) for k, p, e in self.samples if k == key]

    def commands(self, prefix: str = PREFIX) -> list[tuple[Command, str]]:
        return [(decode_cmd_vel(p, e), e) for p, e in self.on(f"{prefix}/cmd_vel")]

    def answer_status(self, status: dict) -> None:
        def reply(query: zenoh.Query) -> None:
            query.reply(query.key_expr, json.dumps(status), encoding=zenoh.Encoding.APPLICATION_JSON)
        self.entities.append(self.session.declare_queryable(f"{PREFIX}/status", reply))

    def publish_while(self, stop: threading.Event, items: list[tuple[str, object]], period: float = 0.02):
        pubs = [(self.session.declare_publisher(f"{PREFIX}/{name}", encoding=zenoh.Encoding.APPLICATION_JSON),
                 json.dumps(value)) for name, value in items]

        def loop() -> None:
            while not stop.is_set():
                for pub, text in pubs:
                    pub.put(text)
                stop.wait(period)
            for pub, _ in pubs:
                pub.undeclare()

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        return thread

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.undeclare()
        self.session.close()


@pytest.fixture
def bridge():
    for _ in range(5):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        try:
            session = open_session(loopback_config("peer", listen=[endpoint]))
            break
        except LinkError:  # the port was taken between free_port() and open
            continue
    else:  # pragma: no cover
        pytest.fail("no free port for the stand-in bridge")
    stand_in = StandIn(session, endpoint)
    yield stand_in
    stand_in.close()


@pytest.fixture
def publishing(bridge):
    """Start publishing pose (+ wheels) at 50 Hz; stopped at teardown."""
    stop = threading.Event()
    threads = []

    def start(*items):
        threads.append(bridge.publish_while(stop, list(items)))

    yield start
    stop.set()
    for t in threads:
        t.join(2)


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> bool:
    return err.count("\n") == 1 and err.endswith("\n") and err.startswith("error: ")


# --------------------------------------------------------------------------- cmd


def test_cmd_json_stream_then_zero(bridge, capsys):
    t0 = time.monotonic()
    code, out, err = run(capsys, "cmd", "--connect", bridge.endpoint, "--prefix", PREFIX,
                         "--vx", "0.25", "--vy", "-0.1", "--wz", "0.5", "--for", "0.5", "--rate", "40")
    elapsed = time.monotonic() - t0
    assert code == 0, err
    assert err == "warning: no verdict: nothing answered …/status\n"  # the stand-in answers no …/status
    summary = json.loads(out)
    assert summary["verdict"]["outcome"] == "unknown"
    assert summary["key"] == f"{PREFIX}/cmd_vel" and summary["encoding"] == "application/json"
    assert summary["zero"] is True and summary["interrupted"] is False and summary["matched"] is True
    assert wait_until(lambda: len(bridge.commands()) >= summary["sent"] + 1)
    cmds = bridge.commands()
    assert cmds[-1] == (ZERO, "application/json")
    moving = cmds[:-1]
    # 40 Hz × 0.5 s = 20, never more; a loaded machine may skip late samples (no bursts), so fewer
    assert 5 <= len(moving) <= 20
    assert len(moving) == summary["sent"]
    assert all(c == Command(0.25, -0.1, 0.5) and e == "application/json" for c, e in moving)
    assert 0.45 <= elapsed < 10.0  # upper bound: it ends, even on a loaded machine


def test_cmd_cdr_robot_flag(bridge, capsys):
    code, out, err = run(capsys, "cmd", "--connect", bridge.endpoint, "--robot", "t2", "--cdr",
                         "--vx", "-0.3", "--wz", "1.25", "--for", "0.3", "--rate", "20")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["encoding"] == "application/cdr"
    assert wait_until(lambda: len(bridge.on("amr/t2/cmd_vel")) >= summary["sent"] + 1)
    raw = bridge.on("amr/t2/cmd_vel")
    assert len(raw) - 1 == summary["sent"]
    assert 2 <= summary["sent"] <= 6  # 20 Hz × 0.3 s = 6, fewer if a loaded machine skipped late ones
    assert all(e == "application/cdr" for _, e in raw)
    assert decode_twist_cdr(raw[0][0]) == (-0.3, 0.0, 1.25)
    assert all(decode_cmd_vel(p, e) == Command(-0.3, 0.0, 1.25) for p, e in raw[:-1])
    assert decode_cmd_vel(*raw[-1]) == ZERO
    assert bridge.on(f"{PREFIX}/cmd_vel") == []


@pytest.mark.parametrize("flag, action, payload", [
    ("--estop", EstopAction.ENGAGE, {"estop": True}),
    ("--clear-estop", EstopAction.CLEAR, {"clear": True}),
])
def test_estop_flags(bridge, capsys, flag, action, payload):
    code, out, err = run(capsys, "cmd", "--connect", bridge.endpoint, "--prefix", PREFIX, flag)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["verdict"]["outcome"] == "unknown"  # the stand-in answers no …/status
    del summary["verdict"]
    assert summary == {"key": f"{PREFIX}/estop", "encoding": "application/json", "payload": payload,
                       "matched": True}
    assert wait_until(lambda: bridge.on(f"{PREFIX}/estop"))
    time.sleep(0.05)
    samples = bridge.on(f"{PREFIX}/estop")
    assert len(samples) == 1
    data, encoding = samples[0]
    assert encoding == "application/json" and json.loads(data) == payload
    assert decode_estop(data, encoding) is action
    assert bridge.on(f"{PREFIX}/cmd_vel") == []


@pytest.mark.parametrize("extra, code_expected", [
    (["--for", "0.1"], 1), (["--estop"], 1),
    (["--for", "0.1", "--allow-unmatched"], 0), (["--estop", "--allow-unmatched"], 0)])
def test_cmd_warns_when_nothing_subscribes(bridge, capsys, extra, code_expected):
    code, out, err = run(capsys, "cmd", "--connect", bridge.endpoint, "--prefix", "zz/nobody", *extra)
    assert code == code_expected
    assert json.loads(out)["matched"] is False
    assert json.loads(out)["verdict"]["outcome"] == "unmatched"
    assert err.startswith("warning: nothing subscribes to zz/nobody/") and err.count("\n") == 1


def test_cmd_sigint_sends_zero_and_exits_0(bridge):
    proc = subprocess.Popen([sys.executable, "-m", "amrbridge", "cmd", "--connect", bridge.endpoint,
                             "--prefix", PREFIX, "--vx", "0.3", "--for", "30"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: len(bridge.commands()) >= 3), "no commands arrived"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:  # pragma: no cover
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["interrupted"] is True and summary["sent"] < 100
    assert wait_until(lambda: bridge.commands() and bridge.commands()[-1][0] == ZERO)
    assert all(c == Command(0.3, 0.0, 0.0) for c, _ in bridge.commands()[:-1])


def test_cmd_through_user_zenoh_config(bridge, capsys, tmp_path):
    from amrbridge.cli import build_parser
    from amrbridge.cli.zenoh_client import client_config

    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(f'{{ connect: {{ endpoints: ["{bridge.endpoint}"] }} }}\n')
    code, _, err = run(capsys, "cmd", "--zenoh-config", str(cfg), "--prefix", PREFIX, "--clear-estop")
    assert code == 0, err
    assert wait_until(lambda: bridge.on(f"{PREFIX}/estop"))

    config = client_config(build_parser().parse_args(["cmd", "--zenoh-config", str(cfg)]))
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    bare = tmp_path / "bare.json5"
    bare.write_text("{}\n")
    config = client_config(build_parser().parse_args(["pose", "--zenoh-config", str(bare)]))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


# --------------------------------------------------------------------------- pose


def test_pose_once_prints_first_pose(bridge, publishing, capsys):
    publishing(("pose", POSE))
    code, out, err = run(capsys, "pose", "--once", "--connect", bridge.endpoint, "--prefix", PREFIX)
    assert code == 0, err
    assert err == ""
    assert out.count("\n") == 1
    assert json.loads(out) == POSE


def test_pose_once_timeout(bridge, capsys):
    t0 = time.monotonic()
    code, out, err = run(capsys, "pose", "--once", "--timeout", "0.5", "--connect", bridge.endpoint,
                         "--prefix", PREFIX)
    assert code == 1
    assert out == ""
    assert one_line(err) and f"{PREFIX}/pose" in err
    assert 0.45 <= time.monotonic() - t0 < 10.0


def test_pose_live_plain_lines(bridge, publishing, capsys):
    bridge.entities.append(bridge.session.liveliness().declare_token(f"{PREFIX}/alive"))
    bridge.answer_status(STATUS)  # the state comes from the start-up query: status is never published here
    publishing(("pose", POSE), ("wheels", WHEELS))
    code, out, err = run(capsys, "pose", "--timeout", "2.0", "--connect", bridge.endpoint, "--prefix", PREFIX)
    assert code == 0, err
    lines = out.splitlines()
    assert 2 <= len(lines) <= 14  # ~5 lines a second although the pose comes at 50 Hz (100 in 2 s)
    assert "\x1b" not in out  # not a terminal: no ANSI
    assert lines[-1] == ("link=live seq=7 x=+1.250 y=-0.500 theta=+0.750rad/+43.0deg vx=+0.200 vy=+0.000 wz=+0.100 "
                         'state=running last_error="feedback lost on left" '
                         "wheels=left:+1.500/+12.250,right:+1.750/+12.500")


def test_pose_sigint_exits_0(bridge, publishing):
    publishing(("pose", POSE))
    proc = subprocess.Popen([sys.executable, "-m", "amrbridge", "pose", "--connect", bridge.endpoint,
                             "--prefix", PREFIX], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "TERM": "dumb"})
    try:
        first = proc.stdout.readline()  # blocks until the first plain line
        assert "seq=7 " in first
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:  # pragma: no cover
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_table_and_frame():
    t = [100.0]
    view = pose_cmd.PoseView(clock=lambda: t[0])
    lines = pose_cmd.table_lines(view, PREFIX, "tcp/127.0.0.1:7447")
    assert any("waiting for amr/t1/pose" in line for line in lines)
    view.on_pose(json.dumps(POSE).encode(), "application/json", False)
    t[0] = 100.25
    view.on_wheels(json.dumps(WHEELS).encode(), "application/json", False)
    view.on_status_reply(json.dumps(STATUS).encode(), "application/json", False)
    view.on_status_reply(json.dumps({"state": "fault"}).encode(), "application/json", False)  # older: ignored
    view.on_pose(b"\x00\x01\x00\x00", "application/cdr", False)  # not JSON: counted, ignored
    view.on_pose(b'{"x": NaN}', "application/json", False)
    t[0] = 100.5
    text = "\n".join(pose_cmd.table_lines(view, PREFIX, "tcp/127.0.0.1:7447"))
    assert "running" in text and "feedback lost on left" in text and "e-stop no" in text
    assert "+1.250 m" in text and "+0.750 rad" in text and f"{math.degrees(0.75):+.1f}°" in text
    assert "0.5 s ago" in text and "vx  +0.200 m/s" in text
    assert "link        live" in text
    assert "wheels      received 0.2 s ago" in text  # their own age (0.25 s), not the pose's (0.5 s)
    t[0] = 102.0
    text = "\n".join(pose_cmd.table_lines(view, PREFIX, "tcp/127.0.0.1:7447"))
    assert "link        STALE   (no pose for 2.0 s" in text
    view.on_alive(True)
    t[0] = 103.0
    view.on_alive(False)
    t[0] = 104.5
    text = "\n".join(pose_cmd.table_lines(view, PREFIX, "tcp/127.0.0.1:7447"))
    assert "link        OFFLINE   (the bridge's amr/t1/alive token is gone since 1.5 s)" in text
    assert "left" in text and "+12.250" in text and "(2 samples ignored" in text
    # a bridge that stamps last_error ({"text", "age"}) reads the same, with its age
    view.on_status(json.dumps({**STATUS, "last_error": {"text": "cmd_vel refused", "age": 2.5}}).encode(),
                   "application/json", False)
    assert "last error  cmd_vel refused (2.5 s ago)" in pose_cmd.table_lines(view, PREFIX, "x")
    frame = pose_cmd.tty_frame(["a", "b"])
    assert frame == "\x1b[Ha\x1b[K\nb\x1b[K\n\x1b[J"
    assert pose_cmd.num(None) == "-" and pose_cmd.num(True) == "-" and pose_cmd.num(float("nan")) == "-"


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("argv", [
    ["cmd", "--vx", "nan"],
    ["cmd", "--wz", "inf"],
    ["cmd", "--for", "0"],
    ["cmd", "--for", "-1"],
    ["cmd", "--for", "nan"],
    ["cmd", "--rate", "0"],
    ["cmd", "--rate", "1e6"],
    ["cmd", "--prefix", "amr/*"],
    ["cmd", "--prefix", "amr/r1#x"],
    ["cmd", "--prefix", "/amr/r1"],
    ["cmd", "--prefix", "amr//r1"],
    ["cmd", "--robot", "r/1"],
    ["cmd", "--robot", "r1", "--prefix", "amr/r1"],
    ["cmd", "--connect", "tcp/10.1.2.3"],
    ["cmd", "--connect", "bogus/10.1.2.3:7447"],
    ["cmd", "--connect", "tcp/127.0.0.1:0"],
    ["cmd", "--estop", "--clear-estop"],
    ["cmd", "--estop", "--vx", "0.1"],
    ["cmd", "--clear-estop", "--for", "2"],
    ["cmd", "--zenoh-config", "/nonexistent/zenoh.json5"],
    ["pose", "--timeout", "0"],
    ["pose", "--timeout", "nan"],
    ["pose", "--prefix", "amr/$r1"],
    ["pose", "--bogus"],
])
def test_bad_flags_exit_2(capsys, argv):
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert out == ""
    assert one_line(err), err


def test_nothing_to_connect_to_exits_1(capsys):
    code, out, err = run(capsys, "cmd", "--connect", f"tcp/127.0.0.1:{free_port()}", "--for", "0.1")
    assert code == 1
    assert out == ""
    assert one_line(err) and "cannot open zenoh session" in err
