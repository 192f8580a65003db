"""Run every benchmark in sequence (``make bench``), each in its own process, and collect the JSON lines.

    .venv/bin/python benchmarks/run_all.py                   # defaults: ~10 min, soak 2 min
    .venv/bin/python benchmarks/run_all.py --soak-minutes 10 # the full soak
    .venv/bin/python benchmarks/run_all.py --quick           # seconds: every benchmark in its tiny mode
    .venv/bin/python benchmarks/run_all.py --only ingest,latency

All figures go to stdout (one JSON line each) and to out/bench/results.jsonl (replaced on each run; out/ is
gitignored); each benchmark's table goes to stderr. Exit status: the number of benchmarks that failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BENCHES = ("ingest", "saturated", "socketcan_read", "setpoints", "latency", "puts", "bench_replay", "kinematics",
           "soak", "fleet", "ros2")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (the smoke test's mode)")
    p.add_argument("--soak-minutes", type=float, default=2.0)
    p.add_argument("--only", default="", help="comma-separated subset of " + ",".join(BENCHES))
    p.add_argument("--out", default=str(ROOT / "out" / "bench" / "results.jsonl"))
    p.add_argument("--timeout", type=float, default=1800.0, help="per benchmark [s]")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; known: {', '.join(BENCHES)}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("")
    failed = []
    t_all = time.monotonic()
    for name in names:
        cmd = [sys.executable, str(HERE / f"{name}.py"), "--out", str(out)]
        if args.quick:
            cmd.append("--quick")
        if name == "soak" and not args.quick:
            cmd += ["--minutes", str(args.soak_minutes)]
        print(f"# {name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        t = time.monotonic()
        try:
            rc = subprocess.run(cmd, cwd=ROOT, timeout=args.timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        print(f"# {name}: {'ok' if rc == 0 else f'FAILED ({rc})'} in {time.monotonic() - t:.0f} s", file=sys.stderr,
              flush=True)
        if rc != 0:
            failed.append(name)
    lines = sum(1 for _ in out.open())
    print(f"# {len(names) - len(failed)}/{len(names)} benchmarks ok, {lines} figures in {out} "
          f"({time.monotonic() - t_all:.0f} s){'; failed: ' + ', '.join(failed) if failed else ''}",
          file=sys.stderr)
    return len(failed)


if __name__ == "__main__":
    raise SystemExit(main())
