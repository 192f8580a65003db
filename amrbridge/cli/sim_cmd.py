"""``amrbridge sim``: the drive firmware simulator on the robot's CAN bus, until SIGINT / SIGTERM or ``--duration``.

One status line per second on stderr; ``--print-truth`` prints the final ground-truth pose as JSON on stdout.
Fault flags override the config's ``sim:`` values.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import math
import signal
import sys
import time
from typing import TYPE_CHECKING

from amrbridge.cli.common import add_config_argument, config_of, finite_float, positive_float, print_json

if TYPE_CHECKING:
    from amrbridge.config import Config, SimSection
    from amrbridge.sim.firmware import Firmware


def _int(text: str) -> int:
    try:
        return int(text, 0)  # 0x7FFFFFF0 reads better near a wrap than 2147483632
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--channel", default=None, help="CAN channel instead of the config's can.channel")
    p.add_argument("--slip-wheel", metavar="NAME", help="fault: this wheel slips")
    p.add_argument("--slip-scale", type=finite_float, metavar="S", help="ground / own speed of the slipping wheel")
    p.add_argument("--lock-wheel", metavar="NAME", help="fault: this wheel is locked (skids, encoder reads 0)")
    p.add_argument("--drop-rate", type=finite_float, metavar="P", help="fault: drop each feedback frame with P")
    p.add_argument("--stuck-encoder", metavar="NAME", help="fault: this wheel's encoder stops counting")
    p.add_argument("--counter-start", type=_int, metavar="N", help="fault: encoder counters start at raw N")
    p.add_argument("--latency", type=finite_float, metavar="S", help="fault: feedback frames S seconds late")
    p.add_argument("--heartbeat-loss", action="store_true", default=None, help="fault: no drive heartbeats")
    p.add_argument("--seed", type=_int, help="random seed of the fault injection")
    # cia402 hook: fault injection of the CiA 402 drive simulator (amrbridge/sim/cia402_drive.py)
    p.add_argument("--fault-node", type=_int, metavar="N", help="cia402: drive N faults (EMCY, statusword fault)")
    p.add_argument("--emcy", type=_int, metavar="CODE", help="cia402: the fault's error code (default 0x2310)")
    p.add_argument("--fault-after", type=positive_float, metavar="S",
                   help="cia402: the fault comes S seconds after the drive is first enabled (default 1)")
    p.add_argument("--watchdog", type=positive_float, metavar="S",
                   help="setpoint timeout [s] (default: amr_drive 5 setpoint cycles, others 0.1 s)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--print-truth", action="store_true", help="print the final ground-truth pose as JSON")


def main(args: argparse.Namespace) -> int:
    from amrbridge.cli import UsageError

    cfg = config_of(args)
    names = cfg.drive.model.wheel_names
    overrides = {}
    for key in ("slip_wheel", "lock_wheel", "stuck_encoder"):
        name = getattr(args, key)
        if name is not None:
            if name not in names:
                raise UsageError(f"--{key.replace('_', '-')}: no wheel {name!r} (wheels: {', '.join(names)})")
            overrides[key] = name
    checks = {"slip_scale": (lambda v: v >= 0, "must be >= 0"), "drop_rate": (lambda v: 0 <= v <= 1, "must be "
              "within [0, 1]"), "latency": (lambda v: v >= 0, "must be >= 0 s")}
    for key, (ok, rule) in checks.items():
        value = getattr(args, key)
        if value is not None:
            if not ok(value):
                raise UsageError(f"--{key.replace('_', '-')}: {rule}, got {value}")
            overrides[key] = value
    for key in ("counter_start", "heartbeat_loss", "seed"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    sim = dataclasses.replace(cfg.sim, **overrides)
    cia402 = {"fault_node": args.fault_node, "fault_code": args.emcy, "fault_after": args.fault_after}
    for key, value in cia402.items():
        flag = {"fault_node": "--fault-node", "fault_code": "--emcy", "fault_after": "--fault-after"}[key]
        if value is not None and cfg.protocol.profile != "cia402":
            raise UsageError(f"{flag}: only for profile cia402 (this robot uses {cfg.protocol.profile})")
        if value is not None and key != "fault_node" and args.fault_node is None:
            raise UsageError(f"{flag}: needs --fault-node")
    nodes = [link.node_id for link in cfg.protocol.wheels]
    if args.fault_node is not None and args.fault_node not in nodes:
        raise UsageError(f"--fault-node: no drive {args.fault_node} (nodes: {', '.join(map(str, nodes))})")
    if args.emcy is not None and not 0 < args.emcy <= 0xFFFF:
        raise UsageError(f"--emcy: an error code is 0x0001..0xFFFF, got {args.emcy:#x}")
    args.cia402 = {k: v for k, v in cia402.items() if v is not None}
    return asyncio.run(_serve(cfg, sim, args))


async def _serve(cfg: Config, sim: SimSection, args: argparse.Namespace) -> int:
    from amrbridge.sim.firmware import Firmware

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):  # not the main thread
            loop.add_signal_handler(sig, stop.set)
    if cfg.protocol.profile == "cia402":  # cia402 hook: the CiA 402 drive simulator
        from amrbridge.sim.cia402_drive import Cia402Firmware

        fw = Cia402Firmware(cfg, channel=args.channel, sim=sim, watchdog=args.watchdog, **args.cia402)
    else:
        fw = Firmware(cfg, channel=args.channel, sim=sim, watchdog=args.watchdog)
    try:
        async with fw:
            channel = args.channel or cfg.can.channel
            print(f"sim: {fw.protocol.profile} drives of {cfg.robot.name} on {cfg.can.interface}:{channel}, "
                  f"feedback every {fw.feedback_period * 1000:.0f} ms", file=sys.stderr)
            deadline = math.inf if args.duration is None else time.monotonic() + args.duration
            waiter = asyncio.ensure_future(stop.wait())
            failed = asyncio.ensure_future(fw.wait())
            try:
                while not stop.is_set() and not failed.done():
                    timeout = min(1.0, deadline - time.monotonic())
                    if timeout <= 0:
                        break
                    await asyncio.wait([waiter, failed], timeout=timeout)
                    if timeout >= 1.0 or stop.is_set():
                        _status(fw)
            finally:
                waiter.cancel()
                if failed.done():
                    failed.result()  # a loop of the firmware died: let its error out
                failed.cancel()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
    if args.print_truth:
        pose = fw.truth_pose
        s = fw.stats()
        print_json({"x": pose.x, "y": pose.y, "theta": pose.theta, "time": fw.plant.time,
                    "frames_sent": s.frames_sent, "frames_received": s.frames_received})
    return 0


def _status(fw: Firmware) -> None:
    pose, s = fw.truth_pose, fw.stats()
    bad = sum(s.bad_frames.values())
    print(f"sim: t={fw.plant.time:7.2f} s  truth x={pose.x:+.3f} y={pose.y:+.3f} θ={pose.theta:+.3f}  "
          f"sent={s.frames_sent} dropped={s.frames_dropped} received={s.frames_received} bad={bad}",
          file=sys.stderr, flush=True)
