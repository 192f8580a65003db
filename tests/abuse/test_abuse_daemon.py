"""``amrbridge run`` as a process against abuse (issue 11): a SIGKILL while the e-stop is engaged, a
SIGSTOP/SIGCONT with a command published while it was frozen. Loopback Zenoh, the built-in simulator."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import uuid

import pytest

from tests.abuse.harness import Peer
from tests.helpers import free_port, wait_until

PREFIX = "amr/r1"  # the embedded default's key prefix


def start(port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "amrbridge", "run", "--sim", "-q", "--set", f"zenoh.listen=[tcp/127.0.0.1:{port}]",
         "--set", f"can.channel=abuse-{uuid.uuid4().hex[:8]}", *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def status(peer: Peer) -> dict | None:
    try:
        return peer.status()
    except AssertionError:
        return None


class Poses:
    def __init__(self, peer: Peer) -> None:
        self.xs: list[tuple[float, float]] = []
        self._lock = threading.Lock()
        self.sub = peer.session.declare_subscriber(f"{PREFIX}/pose", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.xs.append((time.monotonic(), json.loads(sample.payload.to_bytes())["x"]))

    def since(self, t: float) -> list[float]:
        with self._lock:
            return [x for s, x in self.xs if s >= t]


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    proc.stderr.close()


@pytest.fixture
def port() -> int:
    return free_port()


def test_an_estop_survives_a_sigkill_of_the_daemon(tmp_path, port):
    state = tmp_path / "state.json"
    proc = start(port, "--set", f"control.state_file={state}")
    peer = None
    try:
        peer = Peer(port, PREFIX)  # a client keeps retrying its connect until the daemon listens
        assert wait_until(lambda: (status(peer) or {}).get("state") == "running", 60), "the daemon did not run"
        peer.estop.put(b"{}")
        assert wait_until(lambda: (status(peer) or {}).get("state") == "estop", 10)
        assert json.loads(state.read_text())["estop"] is True  # on disk before the ack
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stop(proc)
        proc = start(port, "--set", f"control.state_file={state}")
        assert wait_until(lambda: status(peer) is not None, 60), "the restarted daemon did not answer"
        poses = Poses(peer)
        first = status(peer)
        assert (first["state"], first["state_reason"]) == ("estop", "estop_restored")
        t0 = time.monotonic()
        for _ in range(30):  # the operator's stream: 1.5 s at 20 Hz
            peer.move(0.3)
            time.sleep(0.05)
        xs = poses.since(t0)
        assert status(peer)["state"] == "estop" and len(xs) > 10 and max(xs) - min(xs) < 1e-3
        poses.sub.undeclare()
    finally:
        if peer is not None:
            peer.close()
        stop(proc)


def test_a_command_published_while_the_daemon_was_stopped_moves_nothing_after_sigcont(port):
    proc = start(port)
    peer = None
    try:
        peer = Peer(port, PREFIX)  # stamped, as the CLI's sessions
        assert wait_until(lambda: (status(peer) or {}).get("state") == "running", 60), "the daemon did not run"
        poses = Poses(peer)
        assert wait_until(lambda: len(poses.since(0)) > 5, 10)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.2)
        peer.move(0.3)  # the operator's last command, then it lets go
        time.sleep(3.0)
        t_cont = time.monotonic()
        proc.send_signal(signal.SIGCONT)
        assert wait_until(lambda: len(poses.since(t_cont + 1.0)) > 5, 15), "no poses after SIGCONT"
        xs = poses.since(t_cont)
        print(f"after SIGCONT: {len(xs)} poses, x moved {max(xs) - min(xs):.4f} m")
        assert max(xs) - min(xs) < 1e-3  # the old bug drove 0.21 m here
        poses.sub.undeclare()
    finally:
        if peer is not None:
            peer.close()
        stop(proc)
