"""Push N random CAN frames (default 1 M) through the bridge's real frame handler and print the counts.

    .venv/bin/python benchmarks/fuzz_frames.py [--frames N] [--config config/mecanum.yaml] [--seed S]

Half the frames are on ids the profile consumes (random payloads, lengths, RTR/error/FD flags), so they reach
the decoders; the rest are random 11/29-bit ids. Prints one JSON line: received, decoded, rejected by reason,
error frames, setpoints caused (must be 0), crashes (must be 0), frames/s. Exit 1 if either must-be-0 is not.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from amrbridge import Bridge  # noqa: E402
from amrbridge.config import load_config  # noqa: E402


def random_frames(rng: random.Random, ids: list[tuple[int, bool]], n: int, t0: float):
    sizes_fd = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]
    for k in range(n):
        fd = rng.random() < 0.1
        if rng.random() < 0.5:
            arb, ext = rng.choice(ids)
        else:
            ext = rng.random() < 0.5
            arb = rng.getrandbits(29 if ext else 11)
        size = rng.choice(sizes_fd) if fd else rng.randint(0, 8)
        yield can.Message(arbitration_id=arb, is_extended_id=ext, data=rng.randbytes(size),
                          is_remote_frame=(not fd) and rng.random() < 0.05, is_error_frame=rng.random() < 0.02,
                          is_fd=fd, timestamp=t0 + k * 1e-4)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--config", default=str(ROOT / "config" / "mecanum.yaml"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()
    cfg = load_config(args.config)
    bridge = Bridge(cfg)  # not entered: no bus, no Zenoh; the frame handler is the real one
    ids = [(c.arbitration_id, c.is_extended_id) for c in bridge.protocol.rx_ids]
    rng = random.Random(args.seed)
    crashes = 0
    batch: list[can.Message] = []
    t_handle = 0.0
    for msg in random_frames(rng, ids, args.frames, 1.0e9):
        batch.append(msg)
        if len(batch) == args.batch:
            t = time.perf_counter()
            try:
                bridge.core.on_frames(batch, 0.0)
            except Exception as exc:  # the point of the exercise: count anything that escapes
                crashes += 1
                print(f"crash: {type(exc).__name__}: {exc}", file=sys.stderr)
            t_handle += time.perf_counter() - t
            batch = []
    if batch:
        bridge.core.on_frames(batch, 0.0)
    c = bridge.counters
    out = {"benchmark": "fuzz_frames", "config": Path(args.config).name, "frames": args.frames,
           "received": c.frames, "decoded": c.feedback, "rejected": dict(sorted(c.bad_frames.items())),
           "error_frames": c.error_frames, "setpoints_caused": c.setpoint_frames + int(any(bridge.core.commanded)),
           "crashes": crashes, "handler_frames_per_s": round(c.frames / t_handle) if t_handle else None}
    print(json.dumps(out))
    return 1 if out["crashes"] or out["setpoints_caused"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
