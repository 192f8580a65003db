"""Soak: N minutes at full 1 Mbit/s bus load on the virtual bus, through FrameReader into a Bridge (simulator off).

A paced sender thread puts ~8000 frames/s on the bridge's channel (what classic CAN at 1 Mbit/s carries with
8-byte frames: 7.4–9.0 k/s): every millisecond one encoder frame per wheel (4 wheels × 1 kHz, valid counters
and CRC from the firmware-side encoder, a back-and-forth motion that repeats every 1.6 s so the frames are
pre-built), a drive heartbeat per wheel every 100 ms, and the rest other nodes' frames (ids the bridge does not
consume: its filters drop them). A separate process counts the poses over Zenoh.

Reported: frames/s sent and consumed, dropped frames (sent vs received counters; rolling-counter errors),
poses published vs received, the bus queue backlog, RSS (VmRSS of this process every few seconds: start,
end, max, slope of a least-squares line after the first 20 %), CPU.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import common
from common import FeedbackSource, Peer, Reporter

CYCLE = 1600  # sets per motion cycle (a multiple of 16: rolling counters repeat too)
HB_EVERY = 100  # sets between heartbeats (100 ms at 1 kHz)


def build_cycle(cfg, per_tick: int):
    """CYCLE ticks of frames: (frames, consumed count) per tick; positions go forward then back."""
    import random

    import can

    src = FeedbackSource(cfg, rate=1000.0)
    proto = src.protocol
    n = cfg.drive.model.n_wheels
    ticks = []
    rng = random.Random(3)
    half = CYCLE // 2
    for k in range(CYCLE):
        pos_k = k if k <= half else CYCLE - k  # triangle: 0 → half → 0
        sign = 1.0 if k < half else -1.0
        frames = []
        for i, w in enumerate(src.speeds):
            frames += proto.encode_feedback(i, w * pos_k / 1000.0, sign * w, counter=k, timestamp=0.0)
        if k % HB_EVERY == 0:
            frames += src.heartbeats(k // HB_EVERY, 0.0)
        consumed = len(frames)
        j = 0
        while len(frames) < per_tick:
            frames.append(can.Message(arbitration_id=0x300 + (j % 64), is_extended_id=False,
                                      data=bytes(rng.getrandbits(8) for _ in range(8))))
            j += 1
        ticks.append((frames, consumed))
    if any(c != len(f) for f, c in ticks) and n == 0:
        raise AssertionError
    return ticks


class Sender:
    def __init__(self, bus, ticks, rate: float) -> None:
        self.bus, self.ticks, self.rate = bus, ticks, rate
        self.stop = threading.Event()
        self.sent = self.consumed = self.late = 0
        self.late_s = 0.0
        self.thread = threading.Thread(target=self.run, name="soak-sender", daemon=True)

    def run(self) -> None:
        send, recv = self.bus.send, self.bus.recv
        ticks, rate = self.ticks, self.rate
        start = time.perf_counter()
        j = 0
        while not self.stop.is_set():
            due = start + j / rate
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:  # more than 50 ms behind: re-phase rather than burst (the frame sequence
                self.late += 1  # stays unbroken, so this costs rate, not rolling-counter errors)
                self.late_s += -delay
                start -= delay
            frames, consumed = ticks[j % len(ticks)]
            for m in frames:
                send(m)
            self.sent += len(frames)
            self.consumed += consumed
            j += 1
            if j % 100 == 0:  # this bus object also receives the bridge's setpoints: do not let them pile up
                while recv(0.0) is not None:
                    pass


def slope_per_min(samples: list[tuple[float, int]]) -> float | None:
    pts = samples[len(samples) // 5:]
    if len(pts) < 3:
        return None
    n = len(pts)
    mx = sum(t for t, _ in pts) / n
    my = sum(v for _, v in pts) / n
    sxx = sum((t - mx) ** 2 for t, _ in pts)
    if sxx == 0:
        return None
    return sum((t - mx) * (v - my) for t, v in pts) / sxx * 60.0


async def amain(args) -> None:
    import can

    from amrbridge import Bridge

    rep = Reporter("soak", args.out)
    cfg = common.bench_config(args.config)
    n_wheels = cfg.drive.model.n_wheels
    per_tick = max(n_wheels + n_wheels, round(args.bus_rate / 1000.0))
    ticks = build_cycle(cfg, per_tick)
    rss: list[tuple[float, int]] = []
    backlog_max = 0
    async with Bridge(cfg) as bridge:
        peer = await Peer.start("count", "--connect", f"tcp/127.0.0.1:{common.listen_port(cfg)}",
                                "--key", f"{cfg.key_prefix}/pose")
        tx = can.Bus(interface="virtual", channel=cfg.can.channel)
        sender = Sender(tx, ticks, 1000.0)
        try:
            await asyncio.sleep(0.3)
            frames0, poses0 = bridge.counters.frames, bridge.counters.poses
            bad0 = dict(bridge.counters.bad_frames)
            t0 = time.monotonic()
            with common.CpuClock() as clk:
                sender.thread.start()
                end = t0 + args.minutes * 60.0
                next_sample = t0
                while time.monotonic() < end:
                    now = time.monotonic()
                    if now >= next_sample:
                        rss.append((now - t0, common.rss_kib()))
                        q = getattr(bridge.bus, "queue", None)
                        if q is not None:
                            backlog_max = max(backlog_max, q.qsize())
                        next_sample += args.rss_interval
                    await asyncio.sleep(min(0.5, max(0.01, next_sample - time.monotonic())))
                sender.stop.set()
                sender.thread.join(5)
                wall_send = time.monotonic() - t0
            # drain: every frame sent should reach the bridge
            await common.wait_until(lambda: bridge.counters.frames - frames0 >= sender.consumed, 10,
                                    "the bridge to read the backlog")
            rss.append((time.monotonic() - t0, common.rss_kib()))
            await asyncio.sleep(0.5)
            received_poses = (await peer.ask("r"))["counts"].get(f"{cfg.key_prefix}/pose", 0)
        except TimeoutError:
            received_poses = None
        finally:
            sender.stop.set()
            tx.shutdown()
            await peer.close()
        c = bridge.counters
        received = c.frames - frames0
        poses = c.poses - poses0
        bad = {k: v - bad0.get(k, 0) for k, v in c.bad_frames.items() if v - bad0.get(k, 0)}
    extra = {"config": args.config, "minutes": args.minutes, "bus_rate": per_tick * 1000, "wheels": n_wheels}
    rep.figure("frames_sent_per_s", sender.sent / wall_send, "frames/s", **extra, sent=sender.sent,
               rephased=sender.late, late_s=round(sender.late_s, 3), note="all ids on the bus")
    rep.figure("frames_consumed_per_s", received / wall_send, "frames/s", **extra, received=received,
               note="the bridge's ids, after its filters")
    dropped = sender.consumed - received
    rep.figure("dropped_frames", dropped, "frames", **extra, sent=sender.consumed, received=received,
               note="sent − received of the bridge's ids")
    rep.figure("dropped_pct", 100.0 * dropped / max(1, sender.consumed), "%", **extra)
    rep.figure("bad_frames", sum(bad.values()), "frames", **extra, reasons=bad,
               note="counter errors = frames lost in between")
    rep.figure("poses_published", poses, "poses", **extra)
    rep.figure("poses_received_pct", None if received_poses is None else 100.0 * received_poses / max(1, poses),
               "%", **extra, received=received_poses, note="by the separate subscriber")
    rep.figure("bus_backlog_max", backlog_max, "frames", **extra, note="bridge's virtual-bus queue, sampled")
    vals = [v for _, v in rss]
    rep.figure("rss_start", vals[0] / 1024, "MiB", **extra)
    rep.figure("rss_end", vals[-1] / 1024, "MiB", **extra)
    rep.figure("rss_max", max(vals) / 1024, "MiB", **extra)
    s = slope_per_min(rss)
    rep.figure("rss_slope", None if s is None else s, "KiB/min", **extra, samples=len(rss),
               note="least squares after the first 20 %")
    rep.figure("cpu_pct", 100.0 * clk.process / clk.wall, "%", **extra, note="of one core, whole process")
    rep.table(f"soak: {args.minutes:g} min at {per_tick * 1000} frames/s")


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=None, help="duration (default 10)")
    p.add_argument("--config", default="skid_steer")
    p.add_argument("--bus-rate", type=float, default=8000.0, help="frames/s on the bus, all ids")
    p.add_argument("--rss-interval", type=float, default=None, help="seconds between RSS samples")
    args = p.parse_args(argv)
    common.limit_blas_threads(args.blas_threads or None)
    if args.quick:
        args.minutes = args.minutes or 0.03
        args.rss_interval = args.rss_interval or 0.5
    args.minutes = args.minutes or 10.0
    args.rss_interval = args.rss_interval or 3.0
    logging.basicConfig(level=logging.CRITICAL)
    asyncio.run(amain(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
