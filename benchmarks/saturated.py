"""A saturated 1 Mbit/s bus: ~8 k encoder frames/s, paced, every topic on and subscribed; the bridge's share of
one core, side by side with the naive pipeline in one run.

A differential robot (config/differential.yaml) with ROS 2 on (odom, tf, joint_states) next to the amr keys
(pose, odom); a separate process (benchmarks/peer.py) subscribes to all five, so nothing is skipped as
unmatched. A sender thread puts the frames on a python-can virtual bus (``--frames-per-s``, default 8000: a
1 Mbit/s bus full of 8-byte standard frames, ~125 µs each); the bridge's FrameReader thread takes them. Variants:

- ``bridge``: ``control.publish_rate`` unset: the newest pose of a batch, once per loop wake-up;
- ``bridge@100hz``: ``publish_rate: 100``;
- ``bridge_fd``, ``bridge_fd@100hz``: the same, but the frames come from a **sender process** over a socket
  the loop reads with an fd callback (``loop.add_reader``), as on SocketCAN: no sender thread and no reader
  thread in the bridge's process, so no GIL contention; the whole process CPU is the bridge's. The bus is
  python-can's ``SocketcanBus`` on a socketpair (tests/socket_bus.py: the kernel's ``struct can_frame`` and
  ``SO_TIMESTAMPNS`` stamps), drained by ``socketcan_drain`` (new);
- ``bridge_fd_recv``, ``bridge_fd_recv@100hz``: the same bus read with python-can's ``recv`` (old), at the
  default read period only;
- ``naive``: ingest.py's naive pipeline (Notifier, cantools decode, numpy lstsq, one JSON put per frame);
- ``sender``: the sender thread alone on a bus nobody reads (the share every variant above includes).
- ``machine.sleep_2ms_cpu``: the CPU one ``time.sleep`` of the read period costs this thread, before any work: the
  floor every loop wake-up pays (tens of µs on a VM, a few on bare metal).

The frames carry the drives' heartbeats (10 Hz) and the bridge holds a command equal to the encoders' motion,
so it measures a ``running`` bridge (setpoints at the control rate), not one in fault; it warns if not.

``share_pct`` = process CPU % of one core minus the sender's of the same run (target ≤ 3 %), and
``idle_pct`` the bridge running with no frames. CPU is process time (all threads: loop, reader, Zenoh).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import common
import ingest
from common import CpuClock, FeedbackSource, Peer, Reporter

#: [s] the drives' heartbeat period in the frame stream (amr_drive's 10 Hz): the bridge is running, not in fault
HEARTBEAT_PERIOD = 0.1


def frame_sets(cfg, frames_per_s: float, seconds: float) -> tuple[list[list], float]:
    src = FeedbackSource(cfg, rate=1000.0)
    per_set = len(src.sets(1)[0])
    rate = frames_per_s / per_set  # sets per second
    src = FeedbackSource(cfg, rate=rate)
    sets = src.sets(max(1, int(rate * seconds)))
    every = max(1, round(rate * HEARTBEAT_PERIOD))
    for n, j in enumerate(range(0, len(sets), every)):  # the drives' heartbeats among the encoder frames
        sets[j] = sets[j] + src.heartbeats(n, sets[j][0].timestamp)
    return sets, rate


def paced(bus, sets, rate) -> CpuClock:
    stop = threading.Event()
    with CpuClock() as clk:
        ingest.send_frames(bus, sets, rate, stop)
    return clk


async def run_sender(cfg, sets, rate) -> float:
    import can

    ch = f"sender-{cfg.can.channel}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        clk = await asyncio.to_thread(paced, tx, sets, rate)
    finally:
        tx.shutdown()
        rx.shutdown()
    return 100.0 * clk.process / clk.wall



async def run_bridge(cfg, sets, rate, idle_s: float, *, fd: bool = False, raw: bool = True,
                     path: Path | None = None) -> dict[str, float]:
    import can

    from amrbridge import Bridge
    from amrbridge.can.bus import FrameReader

    n = sum(len(s) for s in sets)
    async with Bridge(cfg) as bridge:
        pub = bridge.publisher
        keys = [f"{cfg.key_prefix}/pose", f"{cfg.key_prefix}/odom",
                *(p.key for p in pub.ros2.publishers.values())]
        peer = await Peer.start("count", "--zenoh-mode", "peer", "--connect",
                                f"tcp/127.0.0.1:{common.listen_port(cfg)}", *(a for k in keys for a in ("--key", k)))
        tx = can.Bus(interface="virtual", channel=cfg.can.channel, preserve_timestamps=True)
        try:
            zio = pub.zio
            await common.wait_until(lambda: zio.pose_matched and zio.odom_matched
                                    and all(p.matched for p in pub.ros2.publishers.values()), 20, "every key matched")
            await asyncio.sleep(0.2)
            with CpuClock() as idle:
                await asyncio.sleep(idle_s)
            # the twist the synthetic encoders report, commanded (cmd_vel_timeout 0: held): the tracking check
            # sees the wheels follow it, so the bridge runs (setpoints at the control rate) instead of latching
            tw = common.motion_twist(cfg.drive.model)
            cmd = json.dumps({"vx": float(tw[0]), "vy": float(tw[1]), "wz": float(tw[2])}).encode()
            verdict = bridge.core.on_cmd_vel(cmd, "application/json", time.monotonic())
            if verdict.command is None:
                raise RuntimeError(f"the benchmark's command was not admitted: {verdict}")
            frames0, poses0 = bridge.counters.frames, pub.poses
            reader = bridge._reader  # noqa: SLF001 - its batch count: the loop's wake-ups for the bus
            reads0 = reader.reads
            stop = threading.Event()
            if fd:  # frames from another process, read by an fd callback on the loop
                sender = common.SocketSender(path, paced=True)
                bus = sender.bus
                reader = FrameReader(bus, bridge._on_frames,  # noqa: SLF001 - the reader callback, as ingest.py
                                     period=cfg.can.read_period, raw=raw)
                assert reader.raw is raw
                reader.start()
                reads0 = 0
                sender.start()
                await asyncio.sleep(0.2)  # the sender process up before the measurement
            else:
                sender = threading.Thread(target=ingest.send_frames, args=(tx, sets, rate, stop), daemon=True)
            with CpuClock() as clk:
                (sender.go if fd else sender.start)()
                end = time.monotonic() + 60 + len(sets) / rate
                while bridge.counters.frames - frames0 < n and time.monotonic() < end:
                    await asyncio.sleep(0.01)
            stop.set()
            if fd:
                reader.stop()
                sender.close()
            else:
                sender.join(10)
            frames, poses, reads = bridge.counters.frames - frames0, pub.poses - poses0, reader.reads - reads0
            if bridge.state.value != "running":  # then it measured a faulted bridge: say so
                print(f"warning: the bridge ended {bridge.state.value}: {bridge.core.fault_reasons}", file=sys.stderr)
            await asyncio.sleep(0.5)
            counts = (await peer.ask("r"))["counts"]
        finally:
            tx.shutdown()
            await peer.close()
    if frames < n:
        raise RuntimeError(f"the bridge saw {frames} of {n} frames")
    return {"cpu_pct": 100.0 * clk.process / clk.wall, "idle_pct": 100.0 * idle.process / idle.wall,
            "poses_per_s": poses / clk.wall, "frames_per_s": frames / clk.wall, "reads_per_s": reads / clk.wall,
            "received_pct": 100.0 * min(counts.get(k, 0) for k in keys) / max(1, poses)}


async def run_naive(cfg, sets, rate) -> dict[str, float]:
    import can
    import zenoh

    from amrbridge.can.protocol import compile_protocol
    from amrbridge.transport.zenoh_config import loopback_config

    n = sum(len(s) for s in sets)
    port = common.free_port()
    session = await asyncio.to_thread(zenoh.open, loopback_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    peer = await Peer.start("count", "--zenoh-mode", "peer", "--connect", f"tcp/127.0.0.1:{port}",
                            "--key", "naive/pose")
    ch = f"naive-{cfg.can.channel}"
    tx = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=ch)
    naive = ingest.NaivePipeline(cfg, compile_protocol(cfg.protocol), session, "naive/pose", sets[:4])
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(rx, [reader], loop=asyncio.get_running_loop())
    try:
        await common.wait_until(lambda: naive.pub.matching_status.matching, 20, "the naive pose matched")
        stop = threading.Event()
        sender = threading.Thread(target=ingest.send_frames, args=(tx, sets, rate, stop), daemon=True)
        with CpuClock() as clk:
            sender.start()
            for _ in range(n):
                naive.on_message(await asyncio.wait_for(reader.get_message(), 30))
        sender.join(10)
    finally:
        notifier.stop()
        tx.shutdown()
        rx.shutdown()
        await peer.close()
        with contextlib.suppress(Exception):
            naive.pub.undeclare()
        await asyncio.to_thread(session.close)
    return {"cpu_pct": 100.0 * clk.process / clk.wall, "poses_per_s": naive.puts / clk.wall,
            "frames_per_s": n / clk.wall}


def sleep_cpu(period: float, seconds: float) -> float:
    """µs of this thread's CPU per ``time.sleep(period)``: what idling and waking costs here, before any work (on
    a VM, the hypervisor's exits for the timer and the wake-up are charged to the sleeping thread)."""
    n = max(5, int(seconds / period))
    t = time.thread_time_ns()
    for _ in range(n):
        time.sleep(period)
    return (time.thread_time_ns() - t) / n / 1e3


async def amain(args) -> int:
    from amrbridge.config import CanSection

    rep = Reporter("saturated", args.out)
    base = common.bench_config("differential", cmd_vel_timeout=0.0)  # one command, held (run_bridge)
    base = dataclasses.replace(base, ros2=dataclasses.replace(base.ros2, enabled=True, enable_odom_tf=True,
                                                              publish_joint_states=True))
    sets, rate = frame_sets(base, args.frames_per_s, args.seconds)
    at100 = dataclasses.replace(base, control=dataclasses.replace(base.control, publish_rate=100.0))
    variants = {}
    for rp in args.read_periods:  # old = read whenever a frame is ready (0), new = the default cadence
        tag = f".read_{rp * 1e3:g}ms"
        names = [("bridge", base), ("bridge@100hz", at100), ("bridge_fd", base), ("bridge_fd@100hz", at100)]
        if rp == CanSection().read_period:  # old (python-can's recv) vs new (the drain) at the default cadence
            names += [("bridge_fd_recv", base), ("bridge_fd_recv@100hz", at100)]
        for name, cfg in names:
            if args.quick and "@" in name:
                continue
            variants[name + tag] = dataclasses.replace(cfg, can=dataclasses.replace(cfg.can, read_period=rp))
    tmp = tempfile.TemporaryDirectory()
    path = Path(tmp.name) / "frames.bin"
    common.socket_frames_file(sets, path)
    out: dict[str, dict[str, list[float]]] = {}
    for r in range(args.runs):
        order = ["sender", "sleep", *variants, "naive"]
        order = order[r % len(order):] + order[:r % len(order)]
        for v in order:
            if v == "sender":
                res = {"cpu_pct": await run_sender(base, sets, rate)}
            elif v == "sleep":
                res = {"cpu_us": sleep_cpu(CanSection().read_period, min(1.0, args.seconds))}
            elif v == "naive":
                res = await run_naive(base, sets, rate)
            else:
                cfg = common.bench_config("differential", port=common.free_port())
                cfg = dataclasses.replace(variants[v], zenoh=cfg.zenoh,
                                          can=dataclasses.replace(variants[v].can, channel=cfg.can.channel))
                res = await run_bridge(cfg, sets, rate, idle_s=min(1.0, args.seconds), fd=v.startswith("bridge_fd"),
                                       raw="_recv" not in v, path=path)
            for k, val in res.items():
                out.setdefault(v, {}).setdefault(k, []).append(val)
    snd = out["sender"]["cpu_pct"]
    load = f"{args.frames_per_s:g} frames/s paced, differential, 5 topics subscribed"
    rep.figure("sender.cpu_pct", snd, "%", load=load, note="the sender thread alone (in every variant)")
    period_ms = CanSection().read_period * 1e3
    rep.figure(f"machine.sleep_{period_ms:g}ms_cpu", out["sleep"]["cpu_us"], "us",
               note=f"CPU of one time.sleep({period_ms:g} ms) on this machine: every loop wake-up pays it")
    tmp.cleanup()
    for v in (*variants, "naive"):
        r = out[v]
        # the fd variants' sender is another process: their whole process CPU is the bridge's
        share = r["cpu_pct"] if v.startswith("bridge_fd") else [c - s for c, s in zip(r["cpu_pct"], snd, strict=True)]
        rep.figure(f"{v}.share_pct", share, "%", load=load, note="of one core, minus the sender; target <= 3")
        rep.figure(f"{v}.cpu_pct", r["cpu_pct"], "%", load=load, note="process CPU incl. the sender")
        rep.figure(f"{v}.poses_per_s", r["poses_per_s"], "1/s", load=load)
        if "reads_per_s" in r:
            rep.figure(f"{v}.reads_per_s", r["reads_per_s"], "1/s", load=load, note="batches read (loop wake-ups)")
        if "idle_pct" in r:
            rep.figure(f"{v}.idle_pct", r["idle_pct"], "%", note="the bridge running, no frames")
            rep.figure(f"{v}.frames_pct", [b - i for b, i in zip(share, r["idle_pct"], strict=True)], "%", load=load,
                       note="share minus idle, same run: what the frames and their poses add")
            rep.figure(f"{v}.received_pct", r["received_pct"], "%", note="poses the subscriber got on every key")
        if v != "naive":
            rep.figure(f"ratio.naive_over_{v}", [(n - s) / max(1e-9, b) for n, b, s in
                                                 zip(out["naive"]["cpu_pct"], share, snd, strict=True)],
                       "x", note="share of a core, same run")
    rep.table("saturated bus: the bridge's share of one core, every topic subscribed")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--frames-per-s", type=float, default=8000.0)
    p.add_argument("--seconds", type=float, default=None, help="per variant and run")
    p.add_argument("--read-periods", default=None,
                   help="can.read_period values [s] to compare, comma-separated (default: 0 and the default)")
    args = p.parse_args(argv)
    args.runs = args.runs or (1 if args.quick else 3)
    args.seconds = args.seconds or (0.5 if args.quick else 5.0)
    from amrbridge.config import CanSection

    args.read_periods = [float(x) for x in (args.read_periods or f"0,{CanSection().read_period}").split(",")]
    return asyncio.run(amain(args))


if __name__ == "__main__":
    raise SystemExit(main())
