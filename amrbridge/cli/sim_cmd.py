"""``amrbridge sim``: the drive firmware simulator on the robot's CAN bus, until SIGINT / SIGTERM or ``--duration``.

One status line per second on stderr; ``--print-truth`` prints the final ground-truth pose as JSON on stdout.
Fault flags override the config's ``sim:`` values through the config loader (same checks, errors name the flag).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import re
import signal
import sys
import time
from typing import TYPE_CHECKING

from amrbridge.cli.common import add_config_argument, config_of, positive_float, print_json
from amrbridge.errors import ConfigError

if TYPE_CHECKING:
    from amrbridge.config import Config
    from amrbridge.sim.cia402_drive import Cia402Firmware
    from amrbridge.sim.firmware import Firmware


#: flag → the config key it sets; its value goes through the config loader like the file's (YAML, then the
#: key's type and rule), so ``--slip-scale -1`` says ``--slip-scale: sim.slip_scale: must be within [0, 10]``.
FLAGS = {
    "--interface": ("can.interface", "python-can interface instead of the config's (socketcan for vcan0)"),
    "--channel": ("can.channel", "CAN channel instead of the config's can.channel (vcan0, can0: on SocketCAN "
                                 "unless --interface says otherwise)"),
    "--slip-wheel": ("sim.slip_wheel", "fault: this wheel slips"),
    "--slip-scale": ("sim.slip_scale", "ground / own speed of the slipping wheel"),
    "--lock-wheel": ("sim.lock_wheel", "fault: this wheel is locked (skids, encoder reads 0)"),
    "--drop-rate": ("sim.drop_rate", "fault: drop each feedback frame with this probability"),
    "--stuck-encoder": ("sim.stuck_encoder", "fault: this wheel's encoder stops counting"),
    "--counter-start": ("sim.counter_start", "fault: encoder counters start at this raw value (0x… allowed)"),
    "--latency": ("sim.latency", "fault: feedback frames this many seconds late"),
    "--seed": ("sim.seed", "random seed of the fault injection"),
    "--watchdog": ("sim.watchdog", "setpoint timeout [s] (default: amr_drive 5 setpoint cycles, others 0.1 s)"),
}


def _dest(flag: str) -> str:
    return "sim_" + flag.lstrip("-").replace("-", "_")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    for flag, (key, help_text) in FLAGS.items():
        p.add_argument(flag, dest=_dest(flag), metavar=key.rpartition(".")[2].upper(), help=f"{help_text} ({key})")
    p.add_argument("--heartbeat-loss", dest=_dest("--heartbeat-loss"), action="store_true", default=None,
                   help="fault: no drive heartbeats (sim.heartbeat_loss)")
    # cia402: fault injection of the CiA 402 drive simulator (amrbridge/sim/cia402_drive.py)
    p.add_argument("--fault-node", type=_int, metavar="N", help="cia402: drive N faults (EMCY, statusword fault)")
    p.add_argument("--emcy", type=_int, metavar="CODE", help="cia402: the fault's error code (default 0x2310)")
    p.add_argument("--fault-after", type=positive_float, metavar="S",
                   help="cia402: the fault comes S seconds after the drive is first enabled (default 1)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--print-truth", action="store_true", help="print the final ground-truth pose as JSON")


def overrides(args: argparse.Namespace) -> list[tuple[str, str, object]]:
    """The flags given, as config overrides (flag, key, value)."""
    flags = {**{f: key for f, (key, _) in FLAGS.items()}, "--heartbeat-loss": "sim.heartbeat_loss"}
    return [(flag, key, getattr(args, _dest(flag))) for flag, key in flags.items()
            if getattr(args, _dest(flag)) is not None]


#: channel names that only exist on SocketCAN: `--channel vcan0` on a virtual-bus config means SocketCAN
_SOCKETCAN_CHANNEL = re.compile(r"^(v|vx|sl)?can\d+$")


def virtual_warning(cfg: Config) -> str:
    return (f"warning: can.interface is 'virtual' (channel {cfg.can.channel!r}): python-can's in-process bus, "
            "which NO OTHER PROCESS can reach (not `amrbridge run`, not candump); the simulator talks to nobody. "
            "For two processes use SocketCAN: --channel vcan0 (or -c config/differential_vcan.yaml), see the "
            "README's \"Bridge and simulator as two processes\"; `amrbridge run` without --config runs the "
            "simulator in-process")


def _int(text: str) -> int:
    return int(text, 0)  # 0x2310 as well as 8976


def cia402_faults(args: argparse.Namespace, cfg: Config) -> dict[str, int | float]:
    """The cia402 fault flags given, as Cia402Firmware keywords; UsageError names the flag."""
    from amrbridge.cli import UsageError

    given = {"fault_node": args.fault_node, "fault_code": args.emcy, "fault_after": args.fault_after}
    flags = {"fault_node": "--fault-node", "fault_code": "--emcy", "fault_after": "--fault-after"}
    for key, value in given.items():
        if value is not None and cfg.protocol.profile != "cia402":
            raise UsageError(f"{flags[key]}: only for profile cia402 (this robot uses {cfg.protocol.profile})")
        if value is not None and key != "fault_node" and args.fault_node is None:
            raise UsageError(f"{flags[key]}: needs --fault-node")
    nodes = [link.node_id for link in cfg.protocol.wheels]
    if args.fault_node is not None and args.fault_node not in nodes:
        raise UsageError(f"--fault-node: no drive {args.fault_node} (nodes: {', '.join(map(str, nodes))})")
    if args.emcy is not None and not 0 < args.emcy <= 0xFFFF:
        raise UsageError(f"--emcy: an error code is 0x0001..0xFFFF, got {args.emcy:#x}")
    return {k: v for k, v in given.items() if v is not None}


def main(args: argparse.Namespace) -> int:
    given = overrides(args)
    channel = args.sim_channel
    if channel is not None and args.sim_interface is None and _SOCKETCAN_CHANNEL.match(str(channel)):
        probe = config_of(args, given)
        if probe.can.interface == "virtual":  # honour --channel vcan0: the name only exists on SocketCAN
            given.append(("--channel", "can.interface", "socketcan"))
            print(f"sim: --channel {channel}: SocketCAN (the config's can.interface is virtual)", file=sys.stderr)
    cfg = config_of(args, given)
    args.cia402 = cia402_faults(args, cfg)
    try:
        return asyncio.run(_serve(cfg, args))
    except ConfigError as exc:  # a rule the simulator checks against the protocol (counter_start's range)
        flag = next((f for f, key, _ in given if key == exc.path), None)
        if flag is None or exc.source is not None:
            raise
        raise ConfigError(exc.reason, path=exc.path, source=flag) from None


async def _serve(cfg: Config, args: argparse.Namespace) -> int:
    from amrbridge.sim.firmware import Firmware

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):  # not the main thread
            loop.add_signal_handler(sig, stop.set)
    if cfg.protocol.profile == "cia402":  # the CiA 402 drive simulator (CANopen slaves)
        from amrbridge.sim.cia402_drive import Cia402Firmware as Cia402Sim

        fw: Firmware | Cia402Firmware = Cia402Sim(cfg, **args.cia402)
    else:
        fw = Firmware(cfg)
    if cfg.can.interface == "virtual":  # after the firmware's own checks: a bad flag stays one line
        print(virtual_warning(cfg), file=sys.stderr, flush=True)
    try:
        async with fw:
            print(f"sim: {fw.protocol.profile} drives of {cfg.robot.name} on {cfg.can.interface}:{cfg.can.channel}, "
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


def _status(fw: Firmware | Cia402Firmware) -> None:
    pose, s = fw.truth_pose, fw.stats()
    bad = sum(s.bad_frames.values())
    print(f"sim: t={fw.plant.time:7.2f} s  truth x={pose.x:+.3f} y={pose.y:+.3f} θ={pose.theta:+.3f}  "
          f"sent={s.frames_sent} dropped={s.frames_dropped} received={s.frames_received} bad={bad}",
          file=sys.stderr, flush=True)
