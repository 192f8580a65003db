"""Ingest: encoder frames → decode → checks → forward kinematics → odometry → pose put, bridge vs naive.

Variants, run side by side in one process, order rotated every run, on the same frames:

- ``direct``: pre-built ``can.Message`` batches handed to the running Bridge's real ``_on_frames`` on the loop
  (what FrameReader does, minus the reader); a real Zenoh session, a separate process subscribed to the poses.
- ``e2e``: a sender thread on a second python-can virtual bus object on the bridge's channel → the bridge's
  FrameReader thread → ``_on_frames`` (includes the virtual bus and reader costs), at the configured
  ``can.read_period`` (new); ``e2e_read0ms`` the same with the reader at period 0 (old: read whenever frames
  are ready, main's path), alternating with it in every run.
- ``fd``: SocketCAN's read path: a sender *process* writes the frames (the kernel's ``struct can_frame``) onto
  python-can's ``SocketcanBus`` on a socketpair (tests/socket_bus.py), the loop's fd callback drains it
  (``socketcan_drain``) at the configured ``can.read_period``: no sender or reader thread in the bridge's
  process, so its process CPU is the bridge's alone. The frames carry the kernel's receive stamps, not the
  1 kHz ones: at full speed a set is microseconds after the last, so the wheel speeds the estimator derives
  are not the source's, and with more wheels than the chassis has degrees of freedom the slip check's
  residual fires on nearly every step (and logs): at full speed ``fd`` runs for two-wheel drives only.
- ``naive``: what a user would write: python-can ``Notifier`` + ``AsyncBufferedReader`` on a virtual bus (same
  sender thread), ``cantools`` ``db.decode_message`` per frame, numpy ``lstsq`` forward kinematics per frame,
  Euler integration, one Zenoh put (JSON pose) per frame. No CRC or rolling-counter checks.

Each at the maximum rate (frames as fast as they go) and at a realistic load (every wheel at 1 kHz, paced).
CPU is process time (every thread: the loop, the reader / Notifier / sender threads, Zenoh's threads);
``loop_cpu`` is the loop thread alone. ``ratio.*`` = naive CPU / bridge CPU of the same run.

Then a breakdown of the bridge's per-frame path (each stage timed alone, µs per call and per frame) and a
cProfile of ``_on_frames`` (top functions by own time, µs per frame; cProfile inflates small calls).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import json
import logging
import math
import pstats
import tempfile
import threading
import time
from pathlib import Path

import common
from common import CpuClock, FeedbackSource, Peer, Reporter

#: the e2e variant with the bridge's reader at can.read_period 0 (read whenever frames are ready: main's path)
E2E_OLD = "e2e_read0ms"

# --------------------------------------------------------------------------------------------------- naive


class NaivePipeline:
    """The per-frame pipeline a user would write with the same libraries (no batching, no precompiling)."""

    def __init__(self, cfg, protocol, session, key: str, sample_sets: list[list]) -> None:
        import numpy as np

        self.np = np
        self.db = protocol.database
        model = cfg.drive.model
        self.n = model.n_wheels
        # the unit conversion a user would hard-code: DBC velocity signal → wheel rad/s (sign, gear, units)
        self.map: dict[int, tuple[int, str, float]] = {}
        for frame in common.flatten(sample_sets):
            fb = protocol.decode(frame.arbitration_id, frame.is_extended_id, frame.data, frame.timestamp)
            w = protocol.wheels[fb.wheel]
            msg = self.db.get_message_by_frame_id(frame.arbitration_id)
            if fb.velocity_rad_s is None or msg.name != w.messages.get("feedback"):
                continue
            sig = w.messages["velocity"]
            raw = self.db.decode_message(frame.arbitration_id, frame.data)[sig]
            self.map[frame.arbitration_id] = (fb.wheel, sig, fb.velocity_rad_s / raw if raw else 1.0)
        # wheel speeds = K · twist (the rolling rows of the IK); FK by least squares on K
        self.K = np.column_stack([model.inverse(e).wheel_speeds for e in np.eye(3)])
        self.speeds = np.zeros(self.n)
        self.x = self.y = self.th = 0.0
        self.last_t: float | None = None
        self.pub = session.declare_publisher(key)
        self.puts = 0

    def reset(self) -> None:
        self.speeds[:] = 0.0
        self.x = self.y = self.th = 0.0
        self.last_t = None

    def on_message(self, msg) -> None:
        entry = self.map.get(msg.arbitration_id)
        if entry is None:  # not an encoder frame (a drive heartbeat): a user's pipeline skips it
            return
        d = self.db.decode_message(msg.arbitration_id, msg.data)
        wheel, sig, factor = entry
        self.speeds[wheel] = d[sig] * factor
        vx, vy, wz = self.np.linalg.lstsq(self.K, self.speeds, rcond=None)[0]
        t = msg.timestamp
        if self.last_t is not None:
            dt = t - self.last_t
            c, s = math.cos(self.th), math.sin(self.th)
            self.x += (c * vx - s * vy) * dt
            self.y += (s * vx + c * vy) * dt
            self.th += wz * dt
        self.last_t = t
        self.pub.put(json.dumps({"stamp": t, "x": self.x, "y": self.y, "theta": self.th,
                                 "vx": float(vx), "vy": float(vy), "wz": float(wz)}))
        self.puts += 1


def send_frames(bus, sets: list[list], rate: float | None, stop: threading.Event) -> None:
    """Sender thread: every set at once (``rate`` None) or one set every 1/rate s (catching up when late)."""
    send = bus.send
    if rate is None:
        for s in sets:
            for m in s:
                send(m)
            if stop.is_set():
                return
        return
    start = time.perf_counter()
    for j, s in enumerate(sets):
        delay = start + j / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        if stop.is_set():
            return
        for m in s:
            send(m)


def drain(bus) -> None:
    while bus.recv(0.0) is not None:
        pass


# --------------------------------------------------------------------------------------------------- runs


def parse_spec(spec: str) -> tuple[str, dict[str, float]]:
    """``skid_steer`` or ``skid_steer:publish_rate=100`` (control-section overrides)."""
    name, _, rest = spec.partition(":")
    overrides = {}
    for item in filter(None, rest.split(";")):
        k, _, v = item.partition("=")
        overrides[k.strip()] = float(v)
    return name, overrides


class Bench:
    def __init__(self, spec: str, args, rep: Reporter) -> None:
        name, overrides = parse_spec(spec)
        self.name = name + "".join(f"@{k}={v:g}" for k, v in overrides.items())
        self.args = args
        self.rep = rep
        self.cfg = common.bench_config(name, **overrides)
        self.src = FeedbackSource(self.cfg, rate=1000.0)

    async def run(self) -> None:
        import can
        import zenoh

        from amrbridge import Bridge
        from amrbridge.transport.zenoh_config import loopback_config

        a, cfg = self.args, self.cfg
        n_wheels = cfg.drive.model.n_wheels
        max_sets = a.sets
        paced_sets = int(a.paced_seconds * 1000)
        t_build = time.perf_counter()
        self.max_frames_sets = self.src.sets(max_sets)
        self.src.k = 0
        self.paced_frames_sets = self.src.sets(paced_sets)
        build_s = time.perf_counter() - t_build
        self._tmp = tempfile.TemporaryDirectory()
        self.socket_files = {m: common.socket_frames_file(sets, Path(self._tmp.name) / f"{m}.bin") for m, sets in
                             (("max", self.max_frames_sets), ("paced", self.paced_frames_sets))}
        n_max = sum(len(s) for s in self.max_frames_sets)
        n_paced = sum(len(s) for s in self.paced_frames_sets)
        naive_port = common.free_port()
        naive_channel = f"naive-{self.cfg.can.channel}"
        prefix = cfg.key_prefix
        async with Bridge(cfg) as bridge:
            self.bridge = bridge
            naive_session = await asyncio.to_thread(zenoh.open, loopback_config(
                "peer", listen=[f"tcp/127.0.0.1:{naive_port}"]))
            peer = await Peer.start("count", "--zenoh-mode", "peer",
                                    "--connect", f"tcp/127.0.0.1:{common.listen_port(cfg)}",
                                    "--connect", f"tcp/127.0.0.1:{naive_port}",
                                    "--key", f"{prefix}/pose", "--key", f"{prefix}/odom", "--key", "naive/pose")
            naive = NaivePipeline(cfg, bridge.protocol, naive_session, "naive/pose", self.max_frames_sets[:4])
            tx = can.Bus(interface="virtual", channel=cfg.can.channel, preserve_timestamps=True)
            naive_tx = can.Bus(interface="virtual", channel=naive_channel, preserve_timestamps=True)
            naive_rx = can.Bus(interface="virtual", channel=naive_channel)
            dummy_tx = can.Bus(interface="virtual", channel=f"dummy-{naive_channel}", preserve_timestamps=True)
            dummy_rx = can.Bus(interface="virtual", channel=f"dummy-{naive_channel}")
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(naive_rx, [reader], loop=asyncio.get_running_loop())
            self.tx, self.naive, self.naive_tx, self.reader = tx, naive, naive_tx, reader
            self.dummy_tx, self.dummy_rx = dummy_tx, dummy_rx
            try:
                await self._warm(peer)
                results: dict[str, dict[str, list[float]]] = {}
                variants = ["direct", "e2e", E2E_OLD, "fd", "naive", "sender", "ticks"]
                for r in range(a.runs):
                    k = r % len(variants)
                    order = variants[k:] + variants[:k]
                    for mode in ("max", "paced"):
                        for v in order:
                            if v == "ticks" and mode == "max":
                                continue
                            if v == "fd" and mode == "max" and n_wheels > 2:  # see fd in the docstring
                                continue
                            res = await self._one(v, mode)
                            for k, val in res.items():
                                results.setdefault(f"{mode}.{v}", {}).setdefault(k, []).append(val)
                    idle = await self._idle(max(0.1, a.paced_seconds))
                    results.setdefault("idle", {}).setdefault("cpu_pct", []).append(idle)
                await asyncio.sleep(0.5)
                counts = (await peer.ask("r"))["counts"]
            finally:
                notifier.stop()
                for b in (tx, naive_tx, naive_rx, dummy_tx, dummy_rx):
                    b.shutdown()
                await peer.close()
                with contextlib.suppress(Exception):
                    naive.pub.undeclare()
                await asyncio.to_thread(naive_session.close)
        self._report(results, counts, n_max, n_paced, n_wheels, build_s)

    async def _warm(self, peer: Peer) -> None:
        """Until the separate subscriber gets the bridge's and the naive pipeline's poses."""
        src = FeedbackSource(self.cfg, rate=1000.0)
        for _ in range(200):
            self._reset()
            for s in src.sets(8):
                self.bridge._on_frames(list(s))
            for s in src.sets(2):
                for m in s:
                    self.naive.on_message(m)
            await asyncio.sleep(0.05)
            counts = (await peer.ask("r"))["counts"]
            if all(counts.get(k, 0) > 0 for k in (f"{self.cfg.key_prefix}/pose", "naive/pose")):
                return
        raise TimeoutError(f"the subscriber never saw a pose: {counts}")

    def _reset(self) -> None:
        self.bridge.core.feedback.rebaseline()
        self.naive.reset()

    async def _one(self, variant: str, mode: str) -> dict[str, float]:
        from amrbridge.can.bus import FrameReader

        sets = self.max_frames_sets if mode == "max" else self.paced_frames_sets
        rate = None if mode == "max" else 1000.0
        n = sum(len(s) for s in sets)
        self._reset()
        drain(self.tx)
        b = self.bridge
        poses0, frames0, bad0 = b.publisher.poses, b.counters.frames, sum(b.counters.bad_frames.values())
        puts0 = self.naive.puts
        stop = threading.Event()
        sender = None
        if variant == "fd":
            fd_sender = common.SocketSender(self.socket_files[mode], paced=rate is not None)
            fd_sender.start()
        await asyncio.sleep(0.05)
        with CpuClock() as clk:
            if variant in ("direct", "ticks"):
                deliver = b._on_frames if variant == "direct" else (lambda batch: None)
                if rate is None:
                    batch = self.args.batch
                    for s in common.batches(common.flatten(sets), batch):
                        b._on_frames(s)
                        await asyncio.sleep(0)
                else:
                    start = time.perf_counter()
                    j = 0
                    while j < len(sets):
                        due = int((time.perf_counter() - start) * rate) + 1
                        batch = common.flatten(sets[j:due])
                        j = max(j, due)
                        if batch:
                            deliver(batch)
                        await asyncio.sleep(max(0.0, start + j / rate - time.perf_counter()))
            elif variant == "fd":  # SocketCAN's path: a sender process, the loop's fd callback drains the socket
                fd_reader = FrameReader(fd_sender.bus, b._on_frames, period=b.config.can.read_period)  # noqa: SLF001
                fd_reader.start()
                fd_sender.go()
                end = time.monotonic() + 120
                while b.counters.frames - frames0 < n and time.monotonic() < end:
                    await asyncio.sleep(0.001)
                fd_reader.stop()
                fd_sender.close()
            else:
                bus = {"e2e": self.tx, E2E_OLD: self.tx, "naive": self.naive_tx, "sender": self.dummy_tx}[variant]
                reader = b._reader  # noqa: SLF001 - the bridge's FrameReader: old = read whenever frames are ready
                period, reader.period = reader.period, 0.0 if variant == E2E_OLD else reader.period
                sender = threading.Thread(target=send_frames, args=(bus, sets, rate, stop), daemon=True)
                sender.start()
                if variant in ("e2e", E2E_OLD):
                    end = time.monotonic() + 120
                    while b.counters.frames - frames0 < n and time.monotonic() < end:
                        await asyncio.sleep(0.001)
                elif variant == "naive":
                    get, on_message = self.reader.get_message, self.naive.on_message
                    for _ in range(n):
                        on_message(await asyncio.wait_for(get(), 30))
                else:  # sender alone: the bus-send share of e2e and naive (a receiver queue, nobody reading)
                    while sender.is_alive():
                        await asyncio.sleep(0.001)
                sender.join(30)
                reader.period = period
        stop.set()
        if variant in ("sender", "ticks"):
            drain(self.dummy_rx)
            published = 0
        elif variant == "naive":
            published = self.naive.puts - puts0
        else:
            published = b.publisher.poses - poses0  # the newest step per batch: fewer than the core's steps
            got = b.counters.frames - frames0
            if got < n:
                raise RuntimeError(f"{variant}: the bridge saw {got} of {n} frames")
        bad = sum(b.counters.bad_frames.values()) - bad0
        if variant in ("direct", "e2e", E2E_OLD, "fd") and bad:
            raise RuntimeError(f"{variant}: {bad} bad frames: {dict(b.counters.bad_frames)}")
        return {"frames_per_s": n / clk.wall, "cpu_us_per_frame": clk.process / n * 1e6,
                "loop_cpu_us_per_frame": clk.thread / n * 1e6, "cpu_pct": 100.0 * clk.process / clk.wall,
                "published": published, "frames": n}

    async def _idle(self, seconds: float) -> float:
        await asyncio.sleep(0.05)
        with CpuClock() as clk:
            await asyncio.sleep(seconds)
        return 100.0 * clk.process / clk.wall

    def _report(self, results, counts, n_max, n_paced, n_wheels, build_s) -> None:
        rep, c = self.rep, self.name
        prefix = self.cfg.key_prefix
        common_extra = {"config": c, "wheels": n_wheels, "profile": self.cfg.protocol.profile}
        idle = results["idle"]["cpu_pct"]
        rep.figure(f"{c}.idle.cpu_pct", idle, "%", **common_extra,
                   note="bridge running, no frames (control 50 Hz, heartbeats, status, Zenoh)")
        for mode in ("max", "paced"):
            load = f"{n_max} frames at full speed" if mode == "max" else f"{n_wheels} wheels x 1 kHz, paced"
            for v in ("direct", "e2e", E2E_OLD, "fd", "naive"):
                if f"{mode}.{v}" not in results:
                    continue
                r = results[f"{mode}.{v}"]
                extra = {**common_extra, "mode": mode, "variant": v, "load": load}
                rep.figure(f"{c}.{mode}.{v}.frames_per_s", r["frames_per_s"], "frames/s", **extra)
                rep.figure(f"{c}.{mode}.{v}.cpu_per_frame", r["cpu_us_per_frame"], "us", **extra,
                           note="process CPU / frame")
                if mode == "paced":
                    # idle CPU % of one core spread over the paced frame rate (n_wheels kHz) → µs per frame
                    net = [cpu - i / 100.0 / (n_wheels * 1000.0) * 1e6 for cpu, i in
                           zip(r["cpu_us_per_frame"], idle, strict=False)]
                    rep.figure(f"{c}.{mode}.{v}.net_cpu_per_frame", net, "us", **extra,
                               note="minus the idle CPU of the same run")
                    rep.figure(f"{c}.{mode}.{v}.cpu_pct", r["cpu_pct"], "%", **extra, note="of one core")
                if v != "naive":
                    rep.figure(f"{c}.{mode}.{v}.loop_cpu_per_frame", r["loop_cpu_us_per_frame"], "us", **extra,
                               note="loop thread only")
            for v in ("sender", "ticks"):
                if f"{mode}.{v}" in results:
                    rep.figure(f"{c}.{mode}.baseline.{v}.cpu_per_frame", results[f"{mode}.{v}"]["cpu_us_per_frame"],
                               "us", **common_extra, mode=mode,
                               note={"sender": "sender thread + virtual-bus send alone (in e2e and naive)",
                                     "ticks": "the paced 1 kHz loop alone, delivering nothing"}[v])
            naive_cpu = results[f"{mode}.naive"]["cpu_us_per_frame"]
            old = results[f"{mode}.{E2E_OLD}"]["cpu_us_per_frame"]
            ratio = [o / n for o, n in zip(old, results[f"{mode}.e2e"]["cpu_us_per_frame"], strict=True)]
            rep.figure(f"{c}.{mode}.ratio.{E2E_OLD}_over_e2e", ratio, "x", **common_extra, mode=mode,
                       read_period=self.cfg.can.read_period, note="old (read whenever ready) / new, same run")
            for v in ("direct", "e2e", E2E_OLD, "fd"):
                if f"{mode}.{v}" not in results:
                    continue
                ratio = [n / b for n, b in zip(naive_cpu, results[f"{mode}.{v}"]["cpu_us_per_frame"], strict=True)]
                rep.figure(f"{c}.{mode}.ratio.naive_over_{v}", ratio, "x", **common_extra, mode=mode,
                           note="CPU per frame, same run; target >= 4")
            snd = results[f"{mode}.sender"]["cpu_us_per_frame"]
            ratio = [(n - s) / max(1e-9, e - s) for n, e, s in
                     zip(naive_cpu, results[f"{mode}.e2e"]["cpu_us_per_frame"], snd, strict=True)]
            rep.figure(f"{c}.{mode}.ratio.naive_over_e2e.minus_sender", ratio, "x", **common_extra, mode=mode,
                       note="both minus the shared sender-thread cost")
        sent_bridge = sum(sum(results[f"{m}.{v}"]["published"]) for m in ("max", "paced")
                          for v in ("direct", "e2e", E2E_OLD, "fd") if f"{m}.{v}" in results)
        sent_naive = sum(sum(results[f"{m}.naive"]["published"]) for m in ("max", "paced"))
        if self.cfg.control.publish_rate is None:  # else poses are published at that rate, not per step
            rep.figure(f"{c}.delivered.bridge_pose", counts.get(f"{prefix}/pose", 0) / max(1, sent_bridge) * 100,
                       "%", **common_extra, sent=sent_bridge, note="poses the separate subscriber got (incl. warm-up)")
        rep.figure(f"{c}.delivered.naive_pose", counts.get("naive/pose", 0) / max(1, sent_naive) * 100, "%",
                   **common_extra, sent=sent_naive, note="poses the separate subscriber got (incl. warm-up)")
        rep.figure(f"{c}.frame_build_s", build_s, "s", **common_extra,
                   note=f"firmware encoder, {n_max + n_paced} frames (not in any figure)")


# --------------------------------------------------------------------------------------------------- breakdown


def spaced_cost(fn, n: int, gap_s: float = 1e-3) -> tuple[float, float]:
    """(caller-thread, other-threads) CPU µs per call of fn() when calls come ``gap_s`` apart, as in the bridge
    at a realistic load (a tight loop lets Zenoh batch and hides the per-put wake-up and send cost).
    Caller: this thread's CPU around each call. Others: the process's CPU outside this thread (Zenoh's
    threads) during the loop, minus the same over a loop of the gaps alone."""
    tt = time.thread_time

    def others(with_fn: bool) -> tuple[float, float]:
        own = 0.0
        p0, t0 = time.process_time(), tt()
        for _ in range(n):
            if with_fn:
                a = tt()
                fn()
                own += tt() - a
            time.sleep(gap_s)
        return (time.process_time() - p0) - (tt() - t0), own

    base, _ = others(False)
    rest, own = others(True)
    return own / n * 1e6, max(0.0, rest - base) / n * 1e6


def timeit(fn, n: int) -> float:
    """µs per call of fn() (n calls)."""
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def step_costs(bridge, est, steps, m: int, integration) -> dict[str, float]:
    """µs per call of each per-step stage (an odometry step runs once per complete set of frames)."""
    from amrbridge import messages
    from amrbridge.odometry import integrate
    from amrbridge.odometry_covariance import ErrorModel, OdometryCovariance
    from amrbridge.safety import residual_check

    cov = OdometryCovariance(model=ErrorModel(enabled=True))

    model, zio, odom = bridge.model, bridge.publisher.zio, bridge.publisher.odom
    last = steps[-1]
    speeds = last.wheel_speeds
    steer = model.default_steering() if model.steer_indices else None
    out = {
        "forward": timeit(lambda: model.forward(speeds, steer), m),
        "integrate": timeit(lambda: integrate(est.pose, est.twist, 1e-3, integration), m),
        "step_record": timeit(lambda: type(last)(stamp=1.0, seq=1, pose=est.pose, twist=est.twist, dt=1e-3,
                                                 residual=0.0, wheel_residuals=speeds, wheel_speeds=speeds), m),
        "residual_check": timeit(lambda: residual_check(model, speeds, steer, 0.0, 0.05), m),
        "slip_checks": timeit(lambda: bridge.core.check_residual(last, 1.0), m),
        "pose_json": timeit(lambda: messages.encode_pose_json(1.0, 1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6), m),
        "odom_cdr": timeit(lambda: odom.encode(1.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6), m),
        # drive.odometry.error_model on (off by default: neither runs): its update per step, its pack per pose
        "covariance_update": timeit(lambda: cov.update(est.pose, False), m),
        "odom_cdr_covariance": timeit(lambda: (odom.write_covariance(cov.state, 1.0),
                                               odom.encode(1.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)), m),
    }
    pj = messages.encode_pose_json(1.0, 1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    cdr = odom.encode(1.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    puts = {"put_pose": lambda: zio.pose.put(pj), "put_odom": lambda: zio.odom.put(cdr)}
    for label, fn in puts.items():
        out[label] = timeit(fn, m)
        caller_us, zenoh_us = spaced_cost(fn, max(50, m // 10))
        out[f"{label}_1ms_apart.caller"] = caller_us
        out[f"{label}_1ms_apart.zenoh_threads"] = zenoh_us
    return out


async def breakdown(cfg_name: str, args, rep: Reporter) -> None:
    """Each stage of the per-frame path alone, on a live bridge (real Zenoh session and publishers)."""
    from amrbridge import Bridge
    from amrbridge.can.protocol import EXT_FLAG
    from amrbridge.feedback import FeedbackPipeline

    cfg = common.bench_config(cfg_name)
    src = FeedbackSource(cfg, rate=1000.0)
    sets = src.sets(args.breakdown_sets)
    frames = common.flatten(sets)
    n, nw = len(frames), cfg.drive.model.n_wheels
    peer = None
    results: dict[str, list[float]] = {}
    async with Bridge(cfg) as bridge:
        peer = await Peer.start("count", "--connect", f"tcp/127.0.0.1:{common.listen_port(cfg)}",
                                "--key", f"{cfg.key_prefix}/**")
        await asyncio.sleep(0.3)
        proto, model = bridge.protocol, bridge.model
        for _ in range(args.runs):
            r: dict[str, float] = {}
            t = time.perf_counter()
            dec = proto.decode
            fbs = [dec(m.arbitration_id, m.is_extended_id, m.data, m.timestamp) for m in frames]
            r["decode"] = (time.perf_counter() - t) / n * 1e6
            chk = proto.new_counter_checker()
            t = time.perf_counter()
            for fb in fbs:
                chk.check(fb)
            r["counter_check"] = (time.perf_counter() - t) / n * 1e6
            pipe = FeedbackPipeline(proto, model, integration=cfg.drive.odometry.integration,
                                    max_speed=cfg.control.max_feedback_speed)
            est, on_frame = pipe.estimator, pipe.on_frame
            keyed = [(m.arbitration_id | EXT_FLAG if m.is_extended_id else m.arbitration_id, m.data, m.timestamp)
                     for m in frames]
            steps = []
            t = time.perf_counter()
            for key, data, stamp in keyed:
                s = on_frame(key, data, stamp, stamp)
                if s is not None:
                    steps.append(s)
            r["pipeline_total"] = (time.perf_counter() - t) / n * 1e6
            per_step = step_costs(bridge, est, steps, max(200, len(steps) // 4), cfg.drive.odometry.integration)
            for key, us in per_step.items():
                r[f"step.{key}"] = us
            # the whole bridge path on the same frames (the loop thread's time)
            bridge.core.feedback.rebaseline()
            t = time.perf_counter()
            for bt in common.batches(frames, args.batch):
                bridge._on_frames(bt)
            r["on_frames_total"] = (time.perf_counter() - t) / n * 1e6
            # the same path woken as the live bridge is: 16 frames every 2 ms (a saturated bus at the default
            # read period), the thread asleep in between vs spinning in between (this thread's CPU in the calls)
            for idle in ("sleep", "spin"):
                bridge.core.feedback.rebaseline()
                cpu = 0
                for bt in common.batches(frames, 16):
                    if idle == "sleep":
                        time.sleep(0.002)
                    else:
                        end = time.perf_counter() + 0.002
                        while time.perf_counter() < end:
                            pass
                    t0 = time.thread_time_ns()
                    bridge._on_frames(bt)
                    cpu += time.thread_time_ns() - t0
                r[f"on_frames_16_after_2ms_{idle}"] = cpu / n / 1e3
            for key, v in r.items():
                results.setdefault(key, []).append(v)
            await asyncio.sleep(0.05)
        # cProfile of _on_frames
        bridge.core.feedback.rebaseline()
        prof = cProfile.Profile()
        prof.enable()
        for bt in common.batches(frames, args.batch):
            bridge._on_frames(bt)
        prof.disable()
        await peer.close()
    extra = {"config": cfg_name, "wheels": nw}
    for key, vals in results.items():
        if key.startswith("step."):
            rep.figure(f"breakdown.{cfg_name}.{key}", [v / nw for v in vals], "us/frame", **extra,
                       us_per_step=common.summary(vals)["value"], note=f"per odometry step / {nw} frames")
        else:
            rep.figure(f"breakdown.{cfg_name}.{key}", vals, "us/frame", **extra)
    stats = pstats.Stats(prof)
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:args.profile_top]
    total = sum(v[2] for v in stats.stats.values())
    rep.figure(f"profile.{cfg_name}.total", total / n * 1e6, "us/frame", **extra,
               note="under cProfile (inflated)")
    for (file, line, func), (_cc, nc, tt, ct, _callers) in rows:
        where = f"{file.rsplit('/', 2)[-1] if '/' in file else file}:{line}:{func}"
        rep.figure(f"profile.{cfg_name}.{where}", tt / n * 1e6, "us/frame", **extra, calls_per_frame=round(nc / n, 3),
                   cum_us_per_frame=round(ct / n * 1e6, 3), note="own time under cProfile")


def core_measure(names: list[str], args) -> None:
    """Worker: the bridge's per-frame core alone — ``Bridge._on_frames`` on prebuilt batches of a Bridge that is
    never entered (no bus, no Zenoh: nothing publishes), thread CPU per frame — for each config, ``--core-reps``
    passes after one warm-up pass; one JSON line per config. Runs against whichever amrbridge this process
    imports (see common.run_worker), so the same code measures the baseline and this tree."""
    import gc

    from amrbridge import Bridge

    for name in names:
        cfg = common.bench_config(name)
        frames = common.flatten(FeedbackSource(cfg, rate=1000.0).sets(args.core_sets))
        batches = common.batches(frames, args.batch)
        bridge = Bridge(cfg)
        # the baseline tree (bd82035) keeps its pipeline on the bridge, this one on the bridge's core
        feedback = bridge.core.feedback if hasattr(bridge, "core") else bridge.feedback
        us = []
        for r in range(args.core_reps + 1):
            feedback.rebaseline()
            gc.collect()
            t = time.thread_time()
            for b in batches:
                bridge._on_frames(b)
            if r:
                us.append((time.thread_time() - t) / len(frames) * 1e6)
        bad = dict(bridge.counters.bad_frames)
        print(json.dumps({"config": name, "us": us, "frames": len(frames), "poses": bridge.counters.poses,
                          "bad": bad, "clock_us": frame_clock_cost(frames, bridge, args.core_reps)}), flush=True)


def frame_clock_cost(frames, bridge, reps: int) -> float | None:
    """µs per frame of the clock-step guard (``FrameClock.stepped``, once per frame in
    ``FeedbackPipeline.on_frame``) alone, on the same frames, with the receive time following the stamps as on a live
    bus (no step); the median of ``reps`` passes. None in a tree without it (the baseline)."""
    import statistics

    try:  # since the clock-step rule moved into the feedback pipeline
        from amrbridge.feedback.frame_clock import FrameClock
    except ImportError:
        return None
    tol = bridge.core.feedback.clock.tolerance
    pairs = [(m.timestamp, m.timestamp + 0.5) for m in frames]
    since = pairs[0][0] - 1.0  # an odometry step before every frame: no step
    out = []
    for _ in range(reps + 1):
        stepped = FrameClock(tol).stepped
        t = time.thread_time()
        for stamp, now in pairs:
            stepped(stamp, now, since)
        out.append((time.thread_time() - t) / len(pairs) * 1e6)
    return statistics.median(out[1:])


def core(names: list[str], args, rep: Reporter) -> None:
    """Old vs new side by side: the per-frame core (:func:`core_measure`) of the baseline commit
    (common.BASELINE, extracted with ``git archive``) and of this tree, each in its own process, alternating
    old/new and new/old for ``--runs`` rounds in this one invocation; per round the median of the worker's
    passes. ``core.<config>.{old,new}.cpu_per_frame`` and ``core.<config>.ratio.new_over_old``."""
    import statistics
    from pathlib import Path

    tree = common.source_tree(common.BASELINE)
    script = Path(__file__).resolve()
    worker = ["--core-worker", "--core", ",".join(names), "--core-sets", str(args.core_sets),
              "--batch", str(args.batch), "--core-reps", str(args.core_reps)]
    runs: dict[str, dict[str, list[float]]] = {n: {"old": [], "new": [], "clock": []} for n in names}
    steps: dict[str, dict[str, int]] = {n: {} for n in names}
    for r in range(args.runs):
        for variant in (("old", "new") if r % 2 == 0 else ("new", "old")):
            for row in common.run_worker(script, tree if variant == "old" else None, *worker):
                if row["bad"]:
                    raise RuntimeError(f"{variant} {row['config']}: bad frames {row['bad']}")
                runs[row["config"]][variant].append(statistics.median(row["us"]))
                if variant == "new" and row.get("clock_us") is not None:
                    runs[row["config"]]["clock"].append(row["clock_us"])
                steps[row["config"]][variant] = row["poses"]
    for name in names:
        old, new = runs[name]["old"], runs[name]["new"]
        extra = {"config": name, "frames": 4 * args.core_sets, "baseline": common.BASELINE,
                 "note": "Bridge._on_frames, prebuilt batches, no publishing (thread CPU)"}
        rep.figure(f"core.{name}.old.cpu_per_frame", old, "us", **extra, poses=steps[name].get("old"))
        rep.figure(f"core.{name}.new.cpu_per_frame", new, "us", **extra, poses=steps[name].get("new"))
        rep.figure(f"core.{name}.ratio.new_over_old", [n / o for n, o in zip(new, old, strict=True)], "x",
                   config=name, baseline=common.BASELINE, note="same round, < 1.1 is the no-regression bound")
        if runs[name]["clock"]:
            rep.figure(f"core.{name}.new.frame_clock_per_frame", runs[name]["clock"], "us", config=name,
                       share_pct=round(100 * statistics.median(runs[name]["clock"]) / statistics.median(new), 1),
                       note="FrameClock.stepped alone (in new.cpu_per_frame), thread CPU")


async def amain(args) -> None:
    rep = Reporter("ingest", args.out)
    if args.core:
        core(args.core, args, rep)
    for name in args.configs:
        await Bench(name, args, rep).run()
    if args.breakdown_sets:
        await breakdown(parse_spec(args.configs[0])[0], args, rep)
    rep.table("ingest: bridge vs naive (CPU per encoder frame, process time)")


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0])
    p.add_argument("--configs", default="differential,skid_steer,skid_steer:publish_rate=100,mecanum",
                   help="comma-separated config/ names, each optionally :control_key=value;…")
    p.add_argument("--sets", type=int, default=None, help="sets of frames (one per wheel) at maximum rate")
    p.add_argument("--paced-seconds", type=float, default=None)
    p.add_argument("--batch", type=int, default=64, help="frames per _on_frames call at maximum rate (direct)")
    p.add_argument("--breakdown-sets", type=int, default=None)
    p.add_argument("--core", default="mecanum,vesc_differential,skid_steer,differential",
                   help="configs for the per-frame core figure (no publishing); empty = skip")
    p.add_argument("--core-sets", type=int, default=None)
    p.add_argument("--core-reps", type=int, default=None, help="passes per worker process (median)")
    p.add_argument("--core-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--profile-top", type=int, default=12)
    args = p.parse_args(argv)
    common.limit_blas_threads(args.blas_threads or None)
    args.configs = [c for c in args.configs.split(",") if c]
    args.core = [c for c in args.core.split(",") if c]
    if args.core_worker:
        core_measure(args.core, args)
        return 0
    if args.quick:
        args.configs = args.configs[:1]
        args.runs = args.runs or 1
        args.sets = args.sets or 200
        args.paced_seconds = args.paced_seconds or 0.1
        args.breakdown_sets = 100 if args.breakdown_sets is None else args.breakdown_sets
        args.core = args.core[:1]
        args.core_sets = args.core_sets or 100
        args.core_reps = args.core_reps or 1
        args.profile_top = 5
    args.runs = args.runs or 5
    args.sets = args.sets or 8000
    args.paced_seconds = args.paced_seconds or 1.5
    args.breakdown_sets = 5000 if args.breakdown_sets is None else args.breakdown_sets
    args.core_sets = args.core_sets or 5000
    args.core_reps = args.core_reps or 3
    logging.basicConfig(level=logging.CRITICAL)
    asyncio.run(amain(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
