"""The host's frames: CPU of encoding setpoints and heartbeats, of a control tick, and of an idle bridge —
cantools' strict ``Message.encode`` per frame (old) vs the precompiled encoders (new), side by side in one run.

Per robot config, each figure in a worker process of its own (common.run_worker: OLD's tree, then this tree's,
alternating the order per round):

- ``encode_setpoint``: one wheel's setpoint frame, µs of thread CPU back to back;
- ``heartbeat``: the host heartbeat frame(s) of ``BridgeCore.heartbeat`` (none for VESC);
- ``tick_zero`` / ``tick_drive``: ``BridgeCore.tick`` of a bridge not running (zero setpoints, every wheel)
  and ``CommandPath.encode`` of a command for every wheel (what a running tick sends);
- ``idle_pct``: the bridge running on a bus with no drives (it faults and sends zero setpoints at its 50 Hz
  control rate, and its heartbeats), process CPU as % of one core. The loop wakes ~60 times a second whatever
  the encoder costs; on this VM a wake-up alone costs ~100 µs (``machine.asyncio_50hz_pct``: an asyncio task
  that only sleeps 20 ms, in the same run).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
import time
from pathlib import Path

import common
from common import Reporter

#: the last commit whose frames cantools encoded
OLD = "1f2fdbe"
CONFIGS = ("differential", "vesc_differential", "mecanum")
FIGURES = ("encode_setpoint", "heartbeat", "tick_zero", "tick_drive", "idle_pct")


def _per_call(fn, n: int) -> float:
    for _ in range(min(n, 200)):
        fn()
    t = time.thread_time_ns()
    for _ in range(n):
        fn()
    return (time.thread_time_ns() - t) / n / 1e3


async def _measure(config: str, n: int, idle_s: float) -> dict[str, float]:
    import numpy as np

    from amrbridge import Bridge

    logging.disable(logging.WARNING)  # the faults of a bridge without drives
    cfg = common.bench_config(config)
    out: dict[str, float] = {}
    async with Bridge(cfg) as bridge:
        core = bridge.core
        proto, path, k = core.protocol, core.path, [0]
        n_wheels = core.model.n_wheels
        speeds, steering = np.full(n_wheels, 1.5), np.zeros(len(core.model.default_steering()))

        def setpoint() -> None:
            k[0] += 1
            proto.encode_setpoint(0, 1.0 + (k[0] & 7) * 0.01, None, counter=k[0] & 15)

        now = time.monotonic()
        out["encode_setpoint"] = _per_call(setpoint, n)
        out["heartbeat"] = _per_call(core.heartbeat, n)
        out["tick_zero"] = _per_call(lambda: core.tick(now), n // 4)
        out["tick_drive"] = _per_call(lambda: path.encode(speeds, steering), n // 4)
        runner = asyncio.create_task(bridge.run())
        await asyncio.sleep(1.0)  # faulted by now (no drive answers), zero setpoints at the control rate
        with common.CpuClock() as clk:
            await asyncio.sleep(idle_s)
        out["idle_pct"] = 100.0 * clk.process / clk.wall
        bridge.stop()
        await runner
    return out


def worker(config: str, n: int, idle_s: float) -> None:
    print(json.dumps(asyncio.run(_measure(config, n, idle_s))), flush=True)


async def _bare(seconds: float) -> float:
    with common.CpuClock() as clk:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(0.02)
    return 100.0 * clk.process / clk.wall


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--worker", nargs=3, metavar=("CONFIG", "N", "IDLE_S"), default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(args.worker[0], int(args.worker[1]), float(args.worker[2]))
        return 0
    args.runs = args.runs or (1 if args.quick else 5)
    n, idle_s = (400, 0.5) if args.quick else (20_000, 5.0)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    tree = common.source_tree(OLD)
    script = Path(__file__).resolve()
    rep = Reporter("setpoints", args.out)
    bare = []
    for config in configs:
        runs: dict[str, dict[str, list[float]]] = {v: {f: [] for f in FIGURES} for v in ("old", "new")}
        for r in range(args.runs):
            for v in (("old", "new") if r % 2 == 0 else ("new", "old")):
                (row,) = common.run_worker(script, tree if v == "old" else None, "--worker", config, str(n),
                                           str(idle_s))
                for f in FIGURES:
                    runs[v][f].append(row[f])
            bare.append(asyncio.run(_bare(min(idle_s, 2.0))))
        for f in FIGURES:
            unit = "%" if f == "idle_pct" else "us"
            for v in ("old", "new"):
                rep.figure(f"{config}.{f}.{v}", runs[v][f], unit, old=OLD,
                           note="cantools strict encode" if v == "old" else "precompiled encoders")
            rep.figure(f"{config}.{f}.ratio.new_over_old",
                       [a / b for a, b in zip(runs["new"][f], runs["old"][f], strict=True)], "x", note="same round")
    rep.figure("machine.asyncio_50hz_pct", bare, "%", note="an asyncio task sleeping 20 ms at a time, nothing else")
    rep.table("the host's frames: cantools (old) vs precompiled encoders (new)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
