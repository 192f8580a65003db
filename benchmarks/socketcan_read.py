"""Reading a SocketCAN socket: CPU per frame of python-can's ``recv``, the drain before the slot-by-slot
``can.Message`` (old) and now (new), side by side in one run.

The bus is python-can's own ``SocketcanBus`` on a socketpair (tests/socket_bus.py: the kernel's
``struct can_frame`` and ``SO_TIMESTAMPNS`` stamps). This process writes frames into the other end and times
only the read, as thread CPU. Two patterns:

- ``hot``: 150 frames back to back, then one read of them all (the read as a tight loop);
- ``16@2ms``: 16 frames, a 2 ms sleep, then the read: the saturated bus at the default ``can.read_period``
  (~16 frames a wake-up), where the read starts from caches the sleep let go cold.

``recv`` is ``bus.recv(0)`` until empty (FrameReader with ``raw=False``), ``old`` the drain of commit OLD
(python-can's keyword ``Message(...)`` per frame), ``new`` this tree's. ``old`` and ``new`` each run in their
own process (common.run_worker: one ``amrbridge`` per process), alternating.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import common
from common import Reporter

#: the drain before it built its messages slot by slot
OLD = "2f23b4d"
PATTERNS = {"hot": (150, 0.0), "16@2ms": (16, 0.002)}


def worker(variant: str, pattern: str, rounds: int) -> None:
    """Worker: µs of thread CPU per frame read, one JSON line (``variant`` recv or drain)."""
    import can
    from can.interfaces.socketcan.socketcan import build_can_frame

    from amrbridge.can.socketcan_drain import drain
    from tests.socket_bus import SocketPairBus

    n, gap = PATTERNS[pattern]
    bus = SocketPairBus()
    frame = build_can_frame(can.Message(arbitration_id=0x201, data=bytes(range(8)), is_extended_id=False))
    sock, send = bus.socket, bus.peer.send

    def read() -> int:
        batch: list[can.Message] = []
        if variant == "drain":
            drain(sock, "pair0", batch, 10_000)
        else:
            while (msg := bus.recv(0.0)) is not None:
                batch.append(msg)
        return len(batch)

    try:
        cpu = got = 0
        for r in range(rounds + 5):  # 5 rounds of warm-up
            for _ in range(n):
                send(frame)
            if gap:
                time.sleep(gap)
            t = time.thread_time_ns()
            k = read()
            if r >= 5:
                cpu += time.thread_time_ns() - t
                got += k
            if k != n:
                raise RuntimeError(f"{variant}: read {k} of {n} frames")
    finally:
        bus.shutdown()
    print(json.dumps({"us_per_frame": cpu / got / 1e3}), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=None, help="reads per worker")
    p.add_argument("--worker", nargs=2, metavar=("VARIANT", "PATTERN"), default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.rounds = args.rounds or (20 if args.quick else 400)
    if args.worker:
        worker(*args.worker, args.rounds)
        return 0
    args.runs = args.runs or (1 if args.quick else 5)
    tree = common.source_tree(OLD)
    script = Path(__file__).resolve()
    rep = Reporter("socketcan_read", args.out)
    for pattern in PATTERNS:
        runs: dict[str, list[float]] = {"recv": [], "old": [], "new": []}
        for r in range(args.runs):
            order = ("recv", "old", "new") if r % 2 == 0 else ("new", "old", "recv")
            for v in order:
                (row,) = common.run_worker(script, tree if v == "old" else None, "--worker",
                                           "recv" if v == "recv" else "drain", pattern, "--rounds", str(args.rounds))
                runs[v].append(row["us_per_frame"])
        for v, vals in runs.items():
            rep.figure(f"{pattern}.{v}.cpu_per_frame", vals, "us", old=OLD,
                       note={"recv": "python-can's recv(0)", "old": f"drain of {OLD}", "new": "drain, this tree"}[v])
        rep.figure(f"{pattern}.ratio.new_over_old", [n / o for n, o in zip(runs["new"], runs["old"], strict=True)],
                   "x", note="same round")
        rep.figure(f"{pattern}.ratio.recv_over_new", [o / n for n, o in zip(runs["new"], runs["recv"], strict=True)],
                   "x", note="same round")
    rep.table("reading a SocketCAN socket, CPU per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
