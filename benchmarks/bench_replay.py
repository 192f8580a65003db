"""Replay: a candump log of 1 M frames → trajectory, frames/s (``amrbridge.replay.replay`` vs a cantools loop).

The log (skid-steer, amr_drive profile: ENC_FB_n every 10 ms per wheel, DRIVE_HB_n every 100 ms, valid
counters and CRCs from the firmware-side encoder) is generated once into out/bench-cache/ and reused;
generation time is reported apart and is in no other figure.

Figures (frames/s, median of runs):

- ``parse``: ``can.LogReader`` over the file alone (the floor of any replay through python-can);
- ``replay.file``: ``replay(can.LogReader(path), …)``, what ``amrbridge replay`` does;
- ``replay.memory``: ``replay(messages, …)`` on the frames already in memory (decode + estimator only);
- ``cantools.memory``: the loop a user would write on the same in-memory frames: ``db.decode_message`` per
  frame, tick unwrapping, numpy ``lstsq`` forward kinematics per complete set, Euler integration;
- ``fast.file``: ``amrbridge.replay_fast.replay_fast(path, …)``, what ``amrbridge replay`` runs on a plain candump
  ``.log`` (the candump reader, then the batch executor of the feedback plan: DLC, CRC, range and counter checks
  per id in one batch, wheel samples, the step rule, forward kinematics, integration), checked against
  ``replay()``: ``check.fast_vs_replay`` is the final position difference (steps, stamps and twists must be equal);
- ``fast.file.{old,new}``: the same, old vs new side by side — the baseline commit (``common.BASELINE``, extracted
  with ``git archive``) and this tree, each in its own process, alternating for ``--runs`` rounds in this one
  invocation; ``fast.file.ratio.new_over_old`` per round (no regression: ≥ 0.9).

A cProfile of ``replay.file`` on the first frames names where the time goes (µs per frame, own time).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import pstats
import time
from itertools import islice
from pathlib import Path

import common
from common import FeedbackSource, Reporter

CONFIG = "skid_steer"
RATE = 100.0  # ENC_FB_n cycle: 10 ms
HB_EVERY = 10  # DRIVE_HB_n: 100 ms


def log_path(frames: int) -> Path:
    return common.CACHE / f"replay-{CONFIG}-{frames}.log"


def generate(path: Path, frames: int) -> float:
    """Write the candump log (atomic: .tmp then rename). Returns the seconds it took."""
    cfg = common.bench_config(CONFIG)
    src = FeedbackSource(cfg, rate=RATE)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    t = time.perf_counter()
    n = 0
    k = 0
    t0 = 1_700_000_000.0
    with tmp.open("w") as f:
        while n < frames:
            stamp = t0 + k / RATE
            out = src.set_at(k, stamp)
            if k % HB_EVERY == 5:
                out += src.heartbeats(k // HB_EVERY, stamp + 0.002)
            lines = []
            for j, m in enumerate(out):
                if n >= frames:
                    break
                ts = m.timestamp + j * 1e-4  # frames of one cycle follow each other on the wire
                lines.append(f"({ts:.6f}) can0 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
                n += 1
            f.writelines(lines)
            k += 1
    tmp.replace(path)
    return time.perf_counter() - t


# --------------------------------------------------------------------------------------------------- loops


def cantools_loop(messages, cfg, protocol) -> tuple[float, float, float, int]:
    """What a user would write with cantools and numpy; returns the final pose and the step count."""
    import numpy as np

    db = protocol.database
    model = cfg.drive.model
    n = model.n_wheels
    K = np.column_stack([model.inverse(e).wheel_speeds for e in np.eye(3)])
    wheel_of = {}
    for w in protocol.wheels:
        msg = db.get_message_by_name(w.messages["feedback"])
        wheel_of[msg.name] = (w.index, w.messages["position"], w.counter)
    last_raw: list[int | None] = [None] * n
    pending = np.zeros(n)
    fresh = [False] * n
    last_t = None
    x = y = th = 0.0
    steps = 0
    for msg in messages:
        m = db.get_message_by_frame_id(msg.arbitration_id)
        d = m.decode(msg.data)
        info = wheel_of.get(m.name)
        if info is None:
            continue
        i, sig, spec = info
        raw = int(d[sig])
        if last_raw[i] is not None:
            dticks = (raw - last_raw[i]) & 0xFFFFFFFF
            if dticks >= 1 << 31:
                dticks -= 1 << 32
            pending[i] += spec.direction * dticks * 2 * math.pi / spec.ticks_per_wheel_rev
            fresh[i] = True
        last_raw[i] = raw
        if all(fresh):
            t = msg.timestamp
            if last_t is not None and t > last_t:
                dt = t - last_t
                vx, vy, wz = np.linalg.lstsq(K, pending / dt, rcond=None)[0]
                c, s = math.cos(th), math.sin(th)
                x += (c * vx - s * vy) * dt
                y += (s * vx + c * vy) * dt
                th += wz * dt
                steps += 1
            last_t = t
            pending[:] = 0.0
            fresh = [False] * n
        elif last_t is None and all(r is not None for r in last_raw):
            last_t = msg.timestamp
    return x, y, th, steps


# --------------------------------------------------------------------------------------------------- old vs new


def fast_worker(path: Path, reps: int) -> None:
    """Worker: ``replay_fast`` of the log ``reps`` times after one warm-up, frames/s each (one JSON line); runs
    against whichever amrbridge this process imports (common.run_worker)."""
    import json

    from amrbridge.can.protocol import compile_protocol
    from amrbridge.replay_fast import replay_fast

    cfg = common.bench_config(CONFIG)
    protocol = compile_protocol(cfg.protocol)
    model, integ = cfg.drive.model, cfg.drive.odometry.integration
    rates, steps = [], None
    for r in range(reps + 1):
        t = time.perf_counter()
        res = replay_fast(path, protocol, model, integ)
        if res is None:
            raise RuntimeError("replay_fast stepped aside")
        if r:
            rates.append(res.frames / (time.perf_counter() - t))
        steps = res.steps
    print(json.dumps({"frames_per_s": rates, "steps": steps, "pose": [res.pose.x, res.pose.y, res.pose.theta]}),
          flush=True)


def fast_side_by_side(path: Path, args, rep: Reporter, extra: dict) -> None:
    import statistics

    tree = common.source_tree(common.BASELINE)
    script = Path(__file__).resolve()
    runs: dict[str, list[float]] = {"old": [], "new": []}
    steps: dict[str, int] = {}
    for r in range(args.runs):
        for variant in (("old", "new") if r % 2 == 0 else ("new", "old")):
            (row,) = common.run_worker(script, tree if variant == "old" else None, "--fast-worker", str(path),
                                       "--reps", str(args.reps))
            runs[variant].append(statistics.median(row["frames_per_s"]))
            steps[variant] = row["steps"]
    note = "replay_fast of the log, each in its own process, alternating"
    for variant, vals in runs.items():
        rep.figure(f"fast.file.{variant}.frames_per_s", vals, "frames/s", **extra, baseline=common.BASELINE,
                   steps=steps[variant], note=note)
    rep.figure("fast.file.ratio.new_over_old", [n / o for n, o in zip(runs["new"], runs["old"], strict=True)], "x",
               **extra, baseline=common.BASELINE, note="same round; >= 0.9 is the no-regression bound")


# --------------------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0], blas_threads=1)
    p.add_argument("--frames", type=int, default=None, help="frames in the log (default 1 M)")
    p.add_argument("--profile-frames", type=int, default=200_000)
    p.add_argument("--reps", type=int, default=None, help="replay_fast passes per worker process (median)")
    p.add_argument("--fast-worker", metavar="LOG", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    common.limit_blas_threads(args.blas_threads or None)
    if args.fast_worker:
        fast_worker(Path(args.fast_worker), args.reps or 1)
        return 0
    if args.quick:
        args.frames = args.frames or 5000
        args.runs = args.runs or 1
        args.profile_frames = 2000
    args.frames = args.frames or 1_000_000
    args.runs = args.runs or 3
    args.reps = args.reps or (1 if args.quick else 3)
    import can
    import numpy as np

    from amrbridge.can.protocol import compile_protocol
    from amrbridge.replay import replay
    from amrbridge.replay_fast import replay_fast

    rep = Reporter("replay", args.out)
    path = log_path(args.frames)
    gen_s = None
    if not path.exists():
        gen_s = generate(path, args.frames)
    cfg = common.bench_config(CONFIG)
    protocol = compile_protocol(cfg.protocol)
    model, integ = cfg.drive.model, cfg.drive.odometry.integration
    N = args.frames
    extra = {"config": CONFIG, "frames": N, "log": str(path.relative_to(common.ROOT)),
             "log_mb": round(path.stat().st_size / 1e6, 1)}
    figs: dict[str, list[float]] = {}
    messages = None
    result = None
    cantools_pose = fast = None
    why: list[str] = []
    for _ in range(args.runs):
        t = time.perf_counter()
        messages = list(can.LogReader(path))
        figs.setdefault("parse", []).append(N / (time.perf_counter() - t))
        t = time.perf_counter()
        result = replay(can.LogReader(path), protocol, model, integ)
        figs.setdefault("replay.file", []).append(N / (time.perf_counter() - t))
        t = time.perf_counter()
        replay(messages, protocol, model, integ)
        figs.setdefault("replay.memory", []).append(N / (time.perf_counter() - t))
        t = time.perf_counter()
        cantools_pose = cantools_loop(messages, cfg, protocol)
        figs.setdefault("cantools.memory", []).append(N / (time.perf_counter() - t))
        t = time.perf_counter()
        fast = replay_fast(path, protocol, model, integ, explain=why.append)
        if fast is not None:
            figs.setdefault("fast.file", []).append(N / (time.perf_counter() - t))
    assert result is not None and messages is not None
    pose = result.pose
    notes = {"parse": "can.LogReader alone", "replay.file": "amrbridge replay's path",
             "replay.memory": "decode + estimator, frames in memory",
             "cantools.memory": "db.decode_message + lstsq per set",
             "fast.file": "replay_fast: numpy over the whole file (amrbridge replay on a .log)"}
    for key, vals in figs.items():
        rep.figure(f"{key}.frames_per_s", vals, "frames/s", **extra, note=notes[key])
    for key in ("replay.file", "replay.memory", "cantools.memory", "fast.file", "parse"):
        if key in figs:
            rep.figure(f"{key}.us_per_frame", [1e6 / v for v in figs[key]], "us", **extra)
    ratio = [r / c for r, c in zip(figs["replay.memory"], figs["cantools.memory"], strict=True)]
    rep.figure("ratio.replay_over_cantools", ratio, "x", **extra, note="in memory, same run")
    if "fast.file" in figs:
        ratio = [v / r for v, r in zip(figs["fast.file"], figs["replay.file"], strict=True)]
        rep.figure("ratio.fast_over_replay", ratio, "x", **extra, note="from the file, same run")
    rep.figure("replay.steps", result.steps, "steps", **extra, bad=result.bad, used=result.used,
               final_pose=[pose.x, pose.y, pose.theta])
    if cantools_pose is not None:
        dx = math.hypot(cantools_pose[0] - pose.x, cantools_pose[1] - pose.y)
        rep.figure("check.cantools_vs_replay", dx, "m", **extra, note="final position difference (Euler vs exact)")
    if fast is not None:
        same = (fast.steps == result.steps and fast.used == result.used and fast.bad == result.bad
                and all(np.array_equal(getattr(fast, c), getattr(result, c)) for c in ("t", "vx", "vy", "wz")))
        traj = max(np.max(np.abs(fast.x - result.x), initial=0.0), np.max(np.abs(fast.y - result.y), initial=0.0))
        rep.figure("check.fast_vs_replay", math.hypot(fast.pose.x - pose.x, fast.pose.y - pose.y), "m", **extra,
                   steps=fast.steps, same_counts_stamps_twists=same, max_trajectory_diff=float(traj),
                   dtheta=abs(math.remainder(fast.pose.theta - pose.theta, 2 * math.pi)),
                   note="final position difference")
    else:
        rep.figure("check.fast_vs_replay", None, "m", **extra, note=f"not applicable: {why[-1] if why else '?'}")
    if gen_s is not None:
        rep.figure("log_generation_s", gen_s, "s", **extra, note="once, cached (firmware encoder)")
    fast_side_by_side(path, args, rep, extra)
    # where the time goes
    prof = cProfile.Profile()
    k = min(args.profile_frames, N)
    prof.enable()
    replay(islice(can.LogReader(path), k), protocol, model, integ)
    prof.disable()
    stats = pstats.Stats(prof)
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:10]
    for (file, line, func), (_cc, nc, tt, ct, _callers) in rows:
        where = f"{Path(file).name}:{line}:{func}"
        rep.figure(f"profile.{where}", tt / k * 1e6, "us/frame", **extra, calls_per_frame=round(nc / k, 3),
                   cum_us_per_frame=round(ct / k * 1e6, 3), note="own time under cProfile")
    rep.table("replay: candump log → trajectory")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
