"""``amrbridge frames``: the dry run of the command path, setpoint frames printed in candump log format.

The twist goes through the bridge's own command path (``service/command_path.py``: admission, then the
command gate — limits, traction, saturation, steering — and the setpoint encoding), from rest, one control
period (``control.control_rate``) per tick: exactly the setpoints a running bridge puts on the bus for a
command that arrives and stays. By default it runs until the setpoints stop changing (steady), at most
:data:`MAX_SECONDS` of ticks; ``--ticks N`` runs N. ``--no-limits`` prints the inverse kinematics alone
(one tick, no caps and no gate; the feasibility rule still applies). Steerable wheels start at heading 0,
or where ``--steering`` says.

Each frame is one ``candump -L`` line, ``(t) iface ID#DATA``, tick k stamped now + k periods::

    (1700000000.000000) vcan0 101#F4010000000000F7

(3 hex digits for a standard id, 8 for an extended one; uppercase data), so ``canplayer -I`` or
``can.LogReader`` reads it back. A twist the bridge would refuse (beyond the caps; infeasible by the one
tolerance rule unless ``--project`` replaces it by the nearest feasible one; a heading outside the steering
limits; a value outside its DBC range) exits 2 with the refusal on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import can
import numpy as np

from amrbridge.cli.common import add_config_argument, config_of, finite_float, float_list

#: Without --ticks, stop after this much simulated time [s] if the setpoints never settle.
MAX_SECONDS = 120.0
#: Setpoints that change by less than this [rad/s, rad] from one tick to the next are steady.
STEADY = 1e-9


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--vx", type=finite_float, required=True, help="forward speed [m/s]")
    p.add_argument("--vy", type=finite_float, required=True, help="left speed [m/s]")
    p.add_argument("--wz", type=finite_float, required=True, help="yaw rate, counter-clockwise [rad/s]")
    p.add_argument("--ticks", type=int, default=None, metavar="N",
                   help="control ticks to run (default: until the setpoints are steady)")
    p.add_argument("--no-limits", action="store_true",
                   help="inverse kinematics alone: one tick, no caps, limits or steering stage")
    p.add_argument("--steering", type=float_list, default=None, metavar="H1,H2,…",
                   help="current heading per steerable wheel in order [rad] (default: all 0)")
    p.add_argument("--channel", default=None, metavar="NAME", help="interface name in the output "
                                                                   "(default: the config's can.channel)")
    p.add_argument("--project", action="store_true",
                   help="replace an infeasible twist by the nearest feasible one (printed on stderr)")


def candump_line(msg: can.Message, channel: str, timestamp: float) -> str:
    """One frame as ``candump -L`` writes it: ``(1700000000.000000) can0 123#DEADBEEF``."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"({timestamp:.6f}) {channel} {ident}#{bytes(msg.data).hex().upper()}"


def dry_run(path, twist: np.ndarray, period: float, ticks: int | None) -> list[list[can.Message]]:
    """The setpoint frames of each tick of ``path`` (a CommandPath) commanded ``twist`` from rest: ``ticks``
    of them, or until steady. Raises UsageError for a refusal."""
    from amrbridge.cli import UsageError

    out: list[list[can.Message]] = []
    last: np.ndarray | None = None
    limit = ticks if ticks is not None else max(1, round(MAX_SECONDS / period))
    for _ in range(limit):
        step = path.step(twist, period)
        if step.refused is not None:
            raise UsageError(f"refused on tick {len(out) + 1}: {step.refused}")
        now = np.concatenate([step.output.wheel_speeds, step.output.steering])
        if ticks is None and last is not None and np.allclose(now, last, rtol=0.0, atol=STEADY):
            return out  # steady: the previous tick already printed these setpoints
        out.append(step.frames)
        last = now
    if ticks is None:
        print(f"not steady after {limit} ticks ({MAX_SECONDS:g} s)", file=sys.stderr)
    return out


def main(args: argparse.Namespace) -> int:
    from amrbridge.can.protocol import compile_protocol
    from amrbridge.cli import UsageError
    from amrbridge.safety import Infeasible, Refusal
    from amrbridge.service.command_path import CommandPath

    cfg = config_of(args)
    if args.project:
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, infeasible=Infeasible.PROJECT))
    if args.ticks is not None and args.ticks < 1:
        raise UsageError(f"--ticks: must be ≥ 1, got {args.ticks}")
    model = cfg.drive.model
    steerable = model.steerable
    if args.steering is not None and len(args.steering) != len(steerable):
        names = ", ".join(w.name for w in steerable) or "none"
        raise UsageError(f"--steering: expected {len(steerable)} values (steerable wheels: {names}), "
                         f"got {len(args.steering)}")
    twist = np.array([args.vx, args.vy, args.wz], dtype=float)
    path = CommandPath(cfg, compile_protocol(cfg.protocol))
    current = np.zeros(len(steerable)) if args.steering is None else np.asarray(args.steering, dtype=float)
    path.set_headings(current)
    infeasible = path.admission.infeasible(twist)
    if args.project and infeasible is not None:
        shown = model.project_feasible(twist)
        shown[np.abs(shown) < 1e-12] = 0.0  # no -0.0 / 1e-17 noise from the projector
        print("projected twist: " + json.dumps({"vx": float(shown[0]), "vy": float(shown[1]),
                                                "wz": float(shown[2])}), file=sys.stderr)
    if args.no_limits:
        if infeasible is not None:
            if not args.project:
                raise UsageError(f"{infeasible}; --project uses the nearest feasible twist")
            twist = model.project_feasible(twist)
        inv = model.inverse(twist, current)
        frames, refused = path.encode(inv.wheel_speeds, inv.steering)
        if refused is not None:
            raise UsageError(str(refused))
        ticks = [frames]
    else:
        refused = path.admit(twist)
        if refused is not None:
            hint = "; --project uses the nearest feasible twist" if refused.reason is Refusal.INFEASIBLE else ""
            raise UsageError(f"the bridge would refuse this command: {refused}{hint}")
        ticks = dry_run(path, twist, 1.0 / cfg.control.control_rate, args.ticks)
    channel = args.channel or cfg.can.channel
    t0, period = time.time(), 1.0 / cfg.control.control_rate
    sys.stdout.write("".join(candump_line(m, channel, t0 + k * period) + "\n"
                             for k, frames in enumerate(ticks) for m in frames))
    sys.stdout.flush()
    return 0

