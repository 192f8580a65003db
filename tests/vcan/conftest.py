"""Fixtures for the SocketCAN ``vcan0`` integration tests (``@pytest.mark.vcan``).

Run them with ``make test-vcan`` (tests/vm/run_vcan_tests.py: directly on a host with vcan,
otherwise inside a small qemu VM).  The host suite runs ``-m "not vcan"``, so they are
deselected there.  Nothing here skips: a selected vcan test without ``vcan0`` *fails* with
an explanation, and a test in this folder without the ``vcan`` marker fails too (it would
otherwise run, and break, in the host suite).

Fixtures
--------
``vcan_channel``  -> ``"vcan0"`` (checked: exists and is up).
``vcan_bus``      -> factory ``vcan_bus(**kwargs) -> can.BusABC`` (socketcan on vcan0, shut
                     down at teardown).
``candump``       -> factory ``candump(*filters, channel=None) -> Candump``: a running
                     ``candump -L`` subprocess whose socket is already bound when it returns;
                     ``.wait_for(n, timeout)`` / ``.frames`` / ``.lines``; stopped at teardown.
``can_receivers`` -> ``can_receivers()`` counts CAN receivers registered on vcan0 and
                     ``can_receivers.wait_above(n, timeout)`` waits for a peer process to bind
                     (use it to sync with a subprocess you start yourself).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

VCAN = "vcan0"
_HOW_TO = (
    "run the vcan tests with `make test-vcan` (tests/vm/run_vcan_tests.py boots a qemu VM "
    "that has vcan0 when the host kernel has no CAN), or create it on a CAN-capable host: "
    "`sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`"
)


def vcan_problem(channel: str = VCAN) -> str | None:
    """None if `channel` exists and is up, else a human-readable reason."""
    dev = Path("/sys/class/net") / channel
    if not dev.exists():
        return f"SocketCAN interface {channel} does not exist on this machine"
    try:
        flags = int((dev / "flags").read_text(), 16)
    except (OSError, ValueError):
        return None
    if not flags & 0x1:  # IFF_UP
        return f"{channel} exists but is down (`sudo ip link set up {channel}`)"
    return None


@pytest.fixture(autouse=True)
def _require_vcan(request: pytest.FixtureRequest) -> None:
    if request.node.get_closest_marker("vcan") is None:
        pytest.fail(
            f"{request.node.nodeid}: tests under tests/vcan/ must be marked @pytest.mark.vcan "
            "(add `pytestmark = pytest.mark.vcan` to the module)",
            pytrace=False,
        )
    problem = vcan_problem()
    if problem:
        pytest.fail(f"{problem}: {_HOW_TO}", pytrace=False)


@pytest.fixture
def vcan_channel() -> str:
    return VCAN


# ----------------------------------------------------------------------------- receivers
def count_can_receivers(channel: str = VCAN) -> int:
    """CAN receivers (raw/bcm/... sockets, one per filter) registered on `channel`.

    Read from /proc/net/can/rcvlist_* (can.ko's procfs).  A socket bound to the channel
    shows up here as soon as bind() returned, so a peer that appears here will receive
    every frame sent afterwards.
    """
    total = 0
    for f in Path("/proc/net/can").glob("rcvlist_*"):
        for line in f.read_text().splitlines():
            fields = line.split()
            if fields and fields[0] == channel:
                total += 1
    return total


class _Receivers:
    def __init__(self, channel: str) -> None:
        self.channel = channel

    def __call__(self) -> int:
        return count_can_receivers(self.channel)

    def wait_above(self, n: int, timeout: float = 10.0, proc: subprocess.Popen | None = None) -> int:
        """Wait until more than `n` receivers are registered; return the count.

        `proc`: the peer process; fail early (with its output) if it exits first.
        """
        if not Path("/proc/net/can").is_dir():
            pytest.fail("/proc/net/can is missing (can.ko without procfs?)", pytrace=False)
        deadline = time.monotonic() + timeout
        while True:
            count = self()
            if count > n:
                return count
            if proc is not None and proc.poll() is not None:
                pytest.fail(f"peer process {proc.args!r} exited with {proc.returncode} before binding "
                            f"to {self.channel}", pytrace=False)
            if time.monotonic() > deadline:
                pytest.fail(f"no new CAN receiver on {self.channel} within {timeout}s "
                            f"(still {count}, expected > {n})", pytrace=False)
            time.sleep(0.005)  # polling interval, not a correctness sleep


@pytest.fixture
def can_receivers(vcan_channel: str) -> _Receivers:
    return _Receivers(vcan_channel)


# ----------------------------------------------------------------------------- candump
_LOG_RE = re.compile(
    r"^\((?P<ts>[0-9.]+)\)\s+(?P<chan>\S+)\s+(?P<id>[0-9A-Fa-f]+)#(?P<fd>#[0-9A-Fa-f])?(?P<data>\S*)$"
)


@dataclass(frozen=True)
class CandumpFrame:
    """One ``candump -L`` line, parsed."""

    timestamp: float
    channel: str
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_fd: bool
    data: bytes

    @classmethod
    def parse(cls, line: str) -> CandumpFrame:
        m = _LOG_RE.match(line.strip())
        if not m:
            raise ValueError(f"not a candump -L line: {line!r}")
        ident, payload = m["id"], m["data"]
        remote = payload.startswith("R")
        return cls(
            timestamp=float(m["ts"]), channel=m["chan"], arbitration_id=int(ident, 16),
            is_extended_id=len(ident) == 8, is_remote_frame=remote, is_fd=m["fd"] is not None,
            data=b"" if remote else bytes.fromhex(payload),
        )


class Candump:
    """A ``candump -L <channel>[,filter...]`` subprocess collecting its output lines."""

    def __init__(self, channel: str = VCAN, filters: tuple[str, ...] = (), extra_args: tuple[str, ...] = ()):
        exe = shutil.which("candump")
        if exe is None:
            pytest.fail("candump not found (apt-get install can-utils)", pytrace=False)
        spec = ",".join((channel, *filters))
        self.channel = channel
        self.lines: list[str] = []
        self._cond = threading.Condition()
        before = count_can_receivers(channel)
        self.proc = subprocess.Popen(
            [exe, "-L", *extra_args, spec],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
        )
        self._reader = threading.Thread(target=self._read, name="candump-reader", daemon=True)
        self._reader.start()
        try:
            _Receivers(channel).wait_above(before, timeout=10.0, proc=self.proc)
        except BaseException:
            self.stop()
            raise

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def frames(self) -> list[CandumpFrame]:
        with self._cond:
            return [CandumpFrame.parse(line) for line in self.lines]

    def wait_for(self, count: int = 1, timeout: float = 5.0) -> list[CandumpFrame]:
        """Wait until at least `count` frames were captured; return all captured frames."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.lines) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    pytest.fail(f"candump captured {len(self.lines)} frame(s) within {timeout}s, "
                                f"expected {count}: {self.lines}", pytrace=False)
                if self.proc.poll() is not None and not self._reader.is_alive():
                    err = self.proc.stderr.read() if self.proc.stderr else ""
                    pytest.fail(f"candump exited ({self.proc.returncode}): {err}", pytrace=False)
                self._cond.wait(min(remaining, 0.1))
        return self.frames

    def stop(self) -> list[str]:
        """Terminate candump; return the captured lines."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                stream.close()
        return list(self.lines)


@pytest.fixture
def candump(vcan_channel: str) -> Iterator[Callable[..., Candump]]:
    started: list[Candump] = []

    def start(*filters: str, channel: str | None = None, extra_args: tuple[str, ...] = ()) -> Candump:
        dump = Candump(channel or vcan_channel, filters, extra_args)
        started.append(dump)
        return dump

    yield start
    for dump in started:
        dump.stop()


# ----------------------------------------------------------------------------- python-can
@pytest.fixture
def vcan_bus(vcan_channel: str) -> Iterator[Callable[..., object]]:
    import can

    buses: list[can.BusABC] = []

    def make(**kwargs) -> can.BusABC:
        kwargs.setdefault("channel", vcan_channel)
        bus = can.Bus(interface="socketcan", **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()
