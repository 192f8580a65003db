"""Shared pieces of the benchmarks: machine facts, figures (JSON lines + a table), configs, frames, peers.

Every benchmark prints one JSON line per figure on stdout::

    {"bench": "ingest", "name": "bridge.cpu_per_frame", "value": 2.9, "unit": "us", "runs": [...],
     "min": ..., "max": ..., "spread_pct": ..., "machine": {...}, ...}

``value`` is the median of ``runs`` (several runs side by side in one process: the machine is shared and
noisy, so ratios and medians are what to read). A short human table goes to stderr at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import os
import platform
import socket
import statistics
import sys
import time
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python benchmarks/x.py` from anywhere, installed or not
    sys.path.insert(0, str(ROOT))
OUT = ROOT / "out"
CACHE = OUT / "bench-cache"
CONFIGS = ROOT / "config"
PEER = Path(__file__).with_name("peer.py")
#: A benchmark worker measuring another source tree (see :func:`source_tree`) finds it here.
TREE_ENV = "AMRBRIDGE_BENCH_TREE"
if os.environ.get(TREE_ENV):  # this process measures that tree's amrbridge, with its own configs and DBCs
    sys.path.insert(0, os.environ[TREE_ENV])
    CONFIGS = Path(os.environ[TREE_ENV]) / "config"
#: The commit the no-regression figures are measured against, side by side (issue 9: before the single
#: feedback pipeline).
BASELINE = "bd82035"

# ---------------------------------------------------------------------------------------------- machine


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git_state() -> str | None:
    """HEAD, plus "+dirty(n)" when amrbridge/ has n uncommitted changes (the code measured is the work tree)."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "amrbridge"], cwd=ROOT, capture_output=True,
                               text=True, timeout=5).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{head}+dirty({len(dirty)})" if dirty else head or None


_MACHINE: dict[str, Any] | None = None


def machine() -> dict[str, Any]:
    """What the figures were measured on (same dict in every JSON line)."""
    global _MACHINE
    if _MACHINE is None:
        try:
            usable = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            usable = os.cpu_count()
        _MACHINE = {
            "cpu": _cpu_model(), "cores": os.cpu_count(), "usable_cores": usable,
            "python": platform.python_version(), "numpy": _version("numpy"), "python-can": _version("python-can"),
            "cantools": _version("cantools"), "zenoh": _version("eclipse-zenoh"),
            "kernel": platform.release(),
            "git": _git_state(),
            "openblas_env": {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS")
                             if k in os.environ},
        }
    return _MACHINE


def limit_blas_threads(n: int | None) -> None:
    """Pin BLAS to ``n`` threads (before numpy is imported). Large products (vectorised FK of 1 M samples)
    otherwise spawn one OpenBLAS thread per core, and on a shared 2-core machine they spin against each
    other and everything else (measured 5–15x slower here); the bridge's own 3 × n products never thread."""
    if n is None or "numpy" in sys.modules:
        return
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))


# ---------------------------------------------------------------------------------------------- figures


def summary(values: Sequence[float]) -> dict[str, Any]:
    """median (the figure), min, max, spread = (max − min) / median in %, the runs themselves."""
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return {"value": None, "runs": list(values), "min": None, "max": None, "spread_pct": None}
    med = statistics.median(vals)
    lo, hi = min(vals), max(vals)
    spread = None if med == 0 else round(100.0 * (hi - lo) / abs(med), 1)
    return {"value": _round(med), "runs": [_round(v) for v in vals], "min": _round(lo), "max": _round(hi),
            "spread_pct": spread}


def _round(v: float) -> float:
    if v == 0 or not math.isfinite(v):
        return v
    digits = max(0, 4 - int(math.floor(math.log10(abs(v)))))
    return round(v, digits)


def percentiles(samples: Sequence[float], ps: Iterable[float] = (50, 90, 99)) -> dict[str, float]:
    """Nearest-rank percentiles plus min / max / mean / n."""
    s = sorted(samples)
    out: dict[str, float] = {"n": len(s)}
    if not s:
        return out
    for p in ps:
        k = max(0, min(len(s) - 1, math.ceil(p / 100.0 * len(s)) - 1))
        out[f"p{p:g}"] = s[k]
    out.update(min=s[0], max=s[-1], mean=sum(s) / len(s))
    return out


class Reporter:
    """Collects figures: one JSON line each on stdout (and appended to ``out``), a table on stderr."""

    def __init__(self, bench: str, out: str | Path | None = None) -> None:
        self.bench = bench
        self.out = Path(out) if out else None
        self.rows: list[dict[str, Any]] = []
        if self.out is not None:
            self.out.parent.mkdir(parents=True, exist_ok=True)

    def figure(self, name: str, values: float | Sequence[float] | None, unit: str, **extra: Any) -> dict[str, Any]:
        if values is None or isinstance(values, int | float):
            values = [] if values is None else [values]
        row = {"bench": self.bench, "name": name, "unit": unit, **summary(values), **extra, "machine": machine()}
        self.rows.append(row)
        line = json.dumps(row, default=_json_default)
        print(line, flush=True)
        if self.out is not None:
            with self.out.open("a") as f:
                f.write(line + "\n")
        return row

    def table(self, title: str | None = None) -> None:
        m = machine()
        err = sys.stderr
        print(f"\n== {title or self.bench} — {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy "
              f"{m['numpy']}, python-can {m['python-can']}, zenoh {m['zenoh']}", file=err)
        width = max([len(r["name"]) for r in self.rows] + [10])
        print(f"{'figure':<{width}}  {'median':>12}  {'unit':<10} {'spread':>8}  {'runs':>4}  note", file=err)
        for r in self.rows:
            v = r["value"]
            vs = "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
            sp = "" if r.get("spread_pct") is None else f"{r['spread_pct']:.0f}%"
            print(f"{r['name']:<{width}}  {vs:>12}  {r['unit']:<10} {sp:>8}  {len(r['runs']):>4}  "
                  f"{r.get('note', '')}", file=err)
        err.flush()


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def base_parser(description: str, blas_threads: int = 0) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test: seconds, not minutes)")
    p.add_argument("--runs", type=int, default=None, help="repetitions per figure (median reported)")
    p.add_argument("--out", default=None, help="also append the JSON lines to this file")
    p.add_argument("--blas-threads", type=int, default=blas_threads,
                   help=f"OPENBLAS/OMP/MKL_NUM_THREADS unless set (0 = numpy's default; default {blas_threads})")
    return p


# ---------------------------------------------------------------------------------------------- old vs new


def source_tree(commit: str = BASELINE) -> Path:
    """``amrbridge/``, ``dbc/`` and ``config/`` of ``commit``, extracted once with ``git archive`` into
    out/bench-cache/tree-<commit>/: what a side-by-side figure measures against."""
    import subprocess
    import tarfile
    import tempfile

    dest = CACHE / f"tree-{commit}"
    if (dest / "amrbridge" / "__init__.py").is_file():
        return dest
    CACHE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        archive = Path(tmp) / "tree.tar"
        subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), commit, "amrbridge", "dbc", "config"],
                       cwd=ROOT, check=True, timeout=60)
        with tarfile.open(archive) as tar:
            tar.extractall(Path(tmp) / "tree", filter="data")
        try:
            (Path(tmp) / "tree").rename(dest)
        except OSError:  # another process (a parallel test worker) extracted it meanwhile
            if not (dest / "amrbridge" / "__init__.py").is_file():
                raise
    return dest


def run_worker(script: Path, tree: Path | None, *args: str, timeout: float = 600.0) -> list[dict[str, Any]]:
    """Run benchmark ``script`` with ``args`` in a new process that imports amrbridge from ``tree`` (None: this
    work tree); the JSON lines it printed. Old and new code cannot share one process (one ``amrbridge``)."""
    import subprocess

    env = {**os.environ, "PYTHONHASHSEED": "0"}
    env.pop(TREE_ENV, None)
    if tree is not None:
        env[TREE_ENV] = str(tree)
    proc = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=env,
                          timeout=timeout)
    if proc.returncode:
        raise RuntimeError(f"{script.name} {' '.join(args)} in {tree or ROOT} failed:\n{proc.stderr[-3000:]}")
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


# ---------------------------------------------------------------------------------------------- CPU, memory


class CpuClock:
    """Wall, process CPU (every thread, Zenoh's included) and this thread's CPU, between start() and stop()."""

    def __init__(self) -> None:
        self.wall = self.process = self.thread = 0.0

    def __enter__(self) -> CpuClock:
        self._w, self._p, self._t = time.perf_counter(), time.process_time(), time.thread_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._w
        self.process = time.process_time() - self._p
        self.thread = time.thread_time() - self._t


def rss_kib() -> int:
    """VmRSS of this process [KiB]."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def system_busy() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs from /proc/stat; differences give the machine's utilisation."""
    parts = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    vals = [float(x) for x in parts]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0.0)
    total = sum(vals[:8])
    return total - idle, total


# ---------------------------------------------------------------------------------------------- configs


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config_path(name: str | Path) -> Path:
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    return CONFIGS / f"{name}.yaml"


def bench_config(name: str | Path = "skid_steer", *, channel: str | None = None, port: int | None = None,
                 client_of: int | None = None, **control: Any):
    """A robot config on its own python-can virtual channel, Zenoh on loopback only.

    ``port``: a peer listening on ``tcp/127.0.0.1:port`` (a free one if None). ``client_of``: instead a client
    of the router on that port, listening nowhere. ``control``: ControlSection overrides.
    """
    from amrbridge.config import load_config
    from amrbridge.transport.zenoh_config import ZenohSettings

    cfg = load_config(config_path(name))
    can = dataclasses.replace(cfg.can, interface="virtual", channel=channel or f"bench-{uuid.uuid4().hex[:10]}")
    if client_of is not None:
        zen = ZenohSettings(mode="client", listen=(), connect=(f"tcp/127.0.0.1:{client_of}",),
                            key_prefix=cfg.zenoh.key_prefix, explicit=frozenset({"mode", "listen", "connect"}))
    else:
        zen = dataclasses.replace(cfg.zenoh, mode="peer", listen=(f"tcp/127.0.0.1:{port or free_port()}",),
                                  connect=())
    ctl = dataclasses.replace(cfg.control, **control) if control else cfg.control
    return dataclasses.replace(cfg, can=can, zenoh=zen, control=ctl)


def with_robot_name(cfg, name: str):
    from amrbridge.config import RobotSection

    zen = dataclasses.replace(cfg.zenoh, key_prefix=None)
    return dataclasses.replace(cfg, robot=RobotSection(name), zenoh=zen)


def listen_port(cfg) -> int:
    return int(cfg.zenoh.listen[0].rsplit(":", 1)[1])


# ---------------------------------------------------------------------------------------------- frames


def motion_twist(model) -> Any:
    """A gentle feasible curve for the drive: what the synthetic encoders report."""
    return model.project_feasible([0.5, 0.2, 0.3])


class FeedbackSource:
    """Valid encoder frames of a config's protocol (the firmware-side encoder: counters, CRC), wheel
    positions advancing at the wheel speeds of a constant twist. ``sets(n, rate, t0)`` → n lists of frames,
    one encoder frame (or more, per profile) per wheel each, stamped ``t0 + k / rate``; ``rate`` is also the
    rate the positions advance at (sets per second of robot time)."""

    def __init__(self, cfg, rate: float = 1000.0, protocol=None) -> None:
        from amrbridge.can.protocol import compile_protocol

        self.cfg = cfg
        self.protocol = protocol or compile_protocol(cfg.protocol)
        self.model = cfg.drive.model
        self.rate = rate
        speeds = [float(s) for s in self.model.inverse(motion_twist(self.model)).wheel_speeds]
        for i, w in enumerate(self.protocol.wheels):
            # tick counters: a whole number of ticks per frame, so the synthetic wheels agree exactly (no
            # quantisation residual to trip the slip check and its slower down-weighted forward kinematics)
            if w.counter is not None and speeds[i]:
                per_rev = w.counter.ticks_per_wheel_rev
                ticks = max(1, round(abs(speeds[i]) * per_rev / (2 * math.pi * rate)))
                speeds[i] = math.copysign(ticks * 2 * math.pi * rate / per_rev, speeds[i])
        self.speeds = speeds
        self.k = 0  # set index: positions and rolling counters continue across calls

    def set_at(self, k: int, stamp: float) -> list:
        out = []
        enc = self.protocol.encode_feedback
        t = k / self.rate
        for i, w in enumerate(self.speeds):
            out += enc(i, w * t, w, counter=k, timestamp=stamp)
        return out

    def sets(self, n: int, t0: float = 0.0) -> list[list]:
        out = [self.set_at(self.k + j, t0 + j / self.rate) for j in range(n)]
        self.k += n
        return out

    def heartbeats(self, counter: int, stamp: float) -> list:
        from amrbridge.can.protocol import FrameError

        out: list = []
        for i in range(self.model.n_wheels):
            with contextlib.suppress(FrameError):
                out += self.protocol.encode_drive_heartbeat(i, 1, counter=counter, timestamp=stamp)
        return out



# ------------------------------------------------------------------------ frames on a SocketCAN-like socket

_SOCKET_SENDER = r"""
import socket, struct, sys, time
fd, path, paced = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "1"
sock = socket.socket(fileno=fd)
data = open(path, "rb").read()
at = struct.Struct("d")  # each record: the send time [s] from the start, then a struct can_frame (16 bytes)
size = at.size + 16
sys.stdin.buffer.read(1)  # go (SocketSender.go): the process start is not in the measurement
start = time.perf_counter()
for k in range(0, len(data), size):
    if paced:
        delay = start + at.unpack_from(data, k)[0] - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    sock.send(data[k + at.size:k + size])
sock.close()
"""


def socket_frames_file(sets: Iterable[list], path: Path) -> Path:
    """The frames as the kernel hands them to a SocketCAN socket (python-can's ``build_can_frame``), each
    after its send time (the set's stamp, relative to the first: a set's frames go together)."""
    import struct

    from can.interfaces.socketcan.socketcan import build_can_frame

    t0 = None
    with path.open("wb") as f:
        for s in sets:
            for m in s:
                t0 = m.timestamp if t0 is None else t0
                f.write(struct.pack("d", m.timestamp - t0) + build_can_frame(m))
    return path


class SocketSender:
    """A sender *process* writing a :func:`socket_frames_file` onto python-can's ``SocketcanBus`` on a
    socketpair (tests/socket_bus.py: the kernel's frame layout and ``SO_TIMESTAMPNS`` receive stamps), paced on
    the frames' stamps or as fast as the reader takes them. ``bus`` is the reading end; :meth:`start` starts
    the process (outside the measurement), :meth:`go` makes it send."""

    def __init__(self, path: Path, *, paced: bool) -> None:
        from tests.socket_bus import SocketPairBus

        self.bus = SocketPairBus()
        self.path, self.paced = path, paced
        self.proc: Any = None

    def start(self) -> None:
        import subprocess

        theirs = self.bus.peer
        self.proc = subprocess.Popen([sys.executable, "-c", _SOCKET_SENDER, str(theirs.fileno()), str(self.path),
                                      "1" if self.paced else "0"], pass_fds=[theirs.fileno()], stdin=subprocess.PIPE)
        theirs.close()  # the sender process has its own copy: its exit ends the stream

    def go(self) -> None:
        self.proc.stdin.write(b"g")
        self.proc.stdin.close()

    def close(self) -> None:
        if self.proc is not None:
            with contextlib.suppress(Exception):
                self.proc.wait(10)
        self.bus.shutdown()

def flatten(sets: Iterable[list]) -> list:
    return [m for s in sets for m in s]


def batches(frames: Sequence, size: int) -> list[list]:
    return [list(frames[i:i + size]) for i in range(0, len(frames), size)]


# ---------------------------------------------------------------------------------------------- peers


class Peer:
    """A separate process running benchmarks/peer.py (a plain Zenoh client on loopback), line protocol on
    stdin / stdout. ``ask(cmd)`` writes a line and returns the next JSON line it prints."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc

    @classmethod
    async def start(cls, *args: str, timeout: float = 20.0) -> Peer:
        proc = await asyncio.create_subprocess_exec(sys.executable, str(PEER), *args, stdin=asyncio.subprocess.PIPE,
                                                    stdout=asyncio.subprocess.PIPE)
        peer = cls(proc)
        line = await peer.read(timeout)
        if line.get("ready") is not True:
            raise RuntimeError(f"peer did not start: {line}")
        return peer

    async def read(self, timeout: float = 30.0) -> dict[str, Any]:
        assert self.proc.stdout is not None
        raw = await asyncio.wait_for(self.proc.stdout.readline(), timeout)
        if not raw:
            raise RuntimeError(f"peer exited (rc={self.proc.returncode})")
        return json.loads(raw)

    async def ask(self, cmd: str, timeout: float = 30.0) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write((cmd + "\n").encode())
        await self.proc.stdin.drain()
        return await self.read(timeout)

    async def close(self, timeout: float = 10.0) -> None:
        if self.proc.returncode is not None:
            return
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            await asyncio.wait_for(self.proc.wait(), timeout)
        except (TimeoutError, BrokenPipeError, ConnectionResetError):
            self.proc.kill()
            await self.proc.wait()


async def wait_until(pred, timeout: float, what: str, poll: float = 0.01) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(poll)
