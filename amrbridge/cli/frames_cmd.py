"""``amrbridge frames``: the command path as a dry run, setpoint frames printed in candump log format.

A body twist goes through inverse kinematics (fresh: every steerable wheel's current heading is 0, or as
``--steering`` gives it) and the protocol's setpoint encoding, exactly as the bridge would send it; each
frame is printed as one ``candump -L`` line, ``(t) iface ID#DATA``::

    (1700000000.000000) vcan0 101#F4010000000000F7

(3 hex digits for a standard id, 8 for an extended one; uppercase data), so ``canplayer -I`` or
``can.LogReader`` reads it back. A twist the drive cannot follow (``model.infeasibility > 1e-9``) is
refused unless ``--project`` replaces it with the nearest feasible one; a wheel speed or heading outside
its DBC range is refused. Both exit 2 with one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import can
import numpy as np

from amrbridge.cli.common import add_config_argument, config_of, finite_float, float_list

#: A twist breaking a sliding constraint by more than this [m/s, rad/s] is infeasible.
FEASIBILITY_TOL = 1e-9


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--vx", type=finite_float, required=True, help="forward speed [m/s]")
    p.add_argument("--vy", type=finite_float, required=True, help="left speed [m/s]")
    p.add_argument("--wz", type=finite_float, required=True, help="yaw rate, counter-clockwise [rad/s]")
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


def violated_constraint(model, twist: np.ndarray) -> str:
    """Which sliding constraint ``twist`` breaks most, in words (the rows of ``model.infeasibility``)."""
    from amrbridge.kinematics.model import Coupling
    from amrbridge.kinematics.wheels import WheelType, sliding_row

    worst, text = -1.0, "a sliding constraint"
    for w in model.wheels:
        if w.type is not WheelType.FIXED:
            continue
        row = sliding_row(w)
        if w.skid:  # skid wheels: only the lateral velocity at the kinematic centre is constrained
            row[2] = 0.0
        r = abs(float(row @ twist))
        if r > worst:
            worst = r
            text = (f"fixed wheel {w.name!r} would slide sideways at {r:.6g} m/s" if not w.skid else
                    f"skid wheels allow no lateral velocity at the centre (vy = {twist[1]:.6g} m/s)")
    for g in model.groups:
        if g.coupling is Coupling.PARALLEL and len(g.wheels) > 1 and abs(twist[2]) > worst:
            worst = abs(float(twist[2]))
            text = (f"parallel steering group ({', '.join(g.wheels)}) cannot rotate the body "
                    f"(wz = {twist[2]:.6g} rad/s)")
    return text


def main(args: argparse.Namespace) -> int:
    from amrbridge.can.protocol import FrameError, compile_protocol
    from amrbridge.cli import UsageError

    cfg = config_of(args)
    model = cfg.drive.model
    steerable = model.steerable
    if args.steering is not None and len(args.steering) != len(steerable):
        names = ", ".join(w.name for w in steerable) or "none"
        raise UsageError(f"--steering: expected {len(steerable)} values (steerable wheels: {names}), "
                         f"got {len(args.steering)}")
    twist = np.array([args.vx, args.vy, args.wz], dtype=float)
    bad = model.infeasibility(twist)
    if bad > FEASIBILITY_TOL:
        if not args.project:
            raise UsageError(f"infeasible twist for a {model.name} drive: {violated_constraint(model, twist)} "
                             f"(infeasibility {bad:.6g}); --project uses the nearest feasible twist")
        twist = model.project_feasible(twist)
        twist[np.abs(twist) < 1e-12] = 0.0  # no -0.0 / 1e-17 noise from the projector
        print("projected twist: " + json.dumps({"vx": float(twist[0]), "vy": float(twist[1]),
                                                "wz": float(twist[2])}), file=sys.stderr)
    current = [0.0] * len(steerable) if args.steering is None else [float(h) for h in args.steering]
    inv = model.inverse(twist, current)
    protocol = compile_protocol(cfg.protocol)
    steer_slot = {name: k for k, name in enumerate(w.name for w in steerable)}
    frames: list[can.Message] = []
    for i, wheel in enumerate(model.wheels):
        speed = float(inv.wheel_speeds[i])
        k = steer_slot.get(wheel.name)
        heading = None if k is None else float(inv.steering[k])
        if not math.isfinite(speed):  # cannot happen for a finite twist; the protocol would refuse it anyway
            raise UsageError(f"wheel {wheel.name!r}: speed {speed!r} rad/s is not finite")
        try:
            frames += protocol.encode_setpoint(i, speed, heading)
        except FrameError as e:
            what = f"speed {speed:.6g} rad/s" + ("" if heading is None else f", heading {heading:.6g} rad")
            raise UsageError(f"wheel {wheel.name!r}: {what} cannot be encoded: {e}") from None
    channel = args.channel or cfg.can.channel
    now = time.time()
    sys.stdout.write("".join(candump_line(m, channel, now) + "\n" for m in frames))
    sys.stdout.flush()
    return 0
