"""A separate Zenoh process for the benchmarks: a client on loopback that knows nothing of the bridge.

Talks to the benchmark over stdin / stdout, one JSON line per answer; prints ``{"ready": true}`` once its
subscribers / publishers are declared, and exits on EOF of stdin (or after ``--max-seconds``).

    peer.py count   --connect EP [--connect EP] --key K [--key K]   "r" → {"counts": {key: n}}
    peer.py latency --connect EP --key K     "r" → {"samples": [[stamp, recv_time, seq], ...]} (then cleared)
    peer.py cmd     --connect EP --key K --n N --interval S --jitter S
                    "warm" → one zero cmd_vel put; "go" → N puts, answer {"sent": [[k, t_send, vx], ...]}

Times are ``time.time()`` (one clock for every process on the machine).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh  # noqa: E402

from amrbridge.transport.zenoh_config import loopback_config  # noqa: E402


def say(obj) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def cmd_value(k: int) -> float:
    """The k-th benchmark command's vx [m/s]: consecutive values differ by 0.01 m/s (distinct setpoints)."""
    return round(0.05 + 0.01 * (k % 40), 3)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=("count", "latency", "cmd"))
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--zenoh-mode", default="client", choices=("client", "peer"),
                   help="peer: connect to every --connect endpoint (a client uses one)")
    p.add_argument("--key", action="append", required=True)
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--interval", type=float, default=0.025)
    p.add_argument("--jitter", type=float, default=0.005)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-seconds", type=float, default=1800.0, help="exit by itself after this long")
    a = p.parse_args()
    session = zenoh.open(loopback_config(a.zenoh_mode, connect=a.connect))
    lock = threading.Lock()
    counts: dict[str, int] = {}
    samples: list[tuple[float, bytes]] = []
    entities = []

    def on_count(sample) -> None:
        k = str(sample.key_expr)
        with lock:
            counts[k] = counts.get(k, 0) + 1

    def on_latency(sample) -> None:
        t = time.time()
        payload = sample.payload.to_bytes()
        with lock:
            samples.append((t, payload))

    pub = None
    if a.mode == "count":
        entities = [session.declare_subscriber(k, on_count) for k in a.key]
    elif a.mode == "latency":
        entities = [session.declare_subscriber(k, on_latency) for k in a.key]
    else:
        pub = session.declare_publisher(a.key[0], encoding=zenoh.Encoding.APPLICATION_JSON)
        entities = [pub]
    watchdog = threading.Timer(a.max_seconds, lambda: (session.close(), sys.exit(3)))
    watchdog.daemon = True
    watchdog.start()
    say({"ready": True})
    rng = random.Random(a.seed)
    try:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "r" and a.mode == "count":
                with lock:
                    say({"counts": dict(counts)})
            elif cmd == "r" and a.mode == "latency":
                with lock:
                    got, samples[:] = list(samples), []
                out = []
                for t, payload in got:
                    d = json.loads(payload)
                    out.append([d.get("stamp"), t, d.get("seq")])
                say({"samples": out})
            elif cmd == "warm" and pub is not None:
                pub.put(json.dumps({"vx": 0.0, "vy": 0.0, "wz": 0.0}))
                say({"ok": True})
            elif cmd == "go" and pub is not None:
                sent = []
                for k in range(a.n):
                    vx = cmd_value(k)
                    payload = json.dumps({"vx": vx, "vy": 0.0, "wz": 0.0})
                    t = time.time()
                    pub.put(payload)
                    sent.append([k, t, vx])
                    time.sleep(max(0.0, a.interval + rng.uniform(-a.jitter, a.jitter)))
                say({"sent": sent})
            elif cmd == "q":
                break
            else:
                say({"error": f"unknown command {cmd!r}"})
    finally:
        for e in entities:
            e.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
