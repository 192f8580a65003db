"""``amrbridge kinematics``: the drive model of a robot config, as JSON on stdout.

Exit codes: 0 a result, 2 bad input (one line on stderr, also for a result that is not a finite number,
e.g. ``--wheel-speeds 1e308,1e308``), 3 ``inverse`` of an infeasible twist (the JSON is still printed: the
least-squares wheel speeds and the sliding-constraint residual; a warning line names the constraint).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from amrbridge.cli.common import add_config_argument, config_of, finite_float, float_list, print_json

EXIT_INFEASIBLE = 3
MAX_STEPS = 10_000_000  # --steps: about 10 s of pure Python per 10⁶ steps; beyond this, raise --dt instead


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    ana = sub.add_parser("analyze", help="degrees of mobility, steerability, maneuverability; wheel names")
    fwd = sub.add_parser("forward", help="wheel speeds [rad/s] (+ steering headings [rad]) → body twist")
    fwd.add_argument("--wheel-speeds", type=float_list, required=True, metavar="A,B,…",
                     help="ψ̇ per wheel in config order [rad/s], or per measured wheel only (castors and other "
                          "wheels with measured: false have no encoder)")
    fwd.add_argument("--steering", type=float_list, default=None, metavar="H1,H2,…",
                     help="heading per steerable wheel in order [rad], 0 = rolling forward")
    subs = [ana, fwd]
    for name in ("inverse", "integrate"):
        q = sub.add_parser(name, help="body twist → wheel speeds, steering and castor rates (exit 3: infeasible)"
                           if name == "inverse" else "integrate a constant body twist from the origin")
        subs.append(q)
        q.add_argument("--vx", type=finite_float, default=0.0, help="m/s")
        q.add_argument("--vy", type=finite_float, default=0.0, help="m/s")
        q.add_argument("--wz", type=finite_float, default=0.0, help="rad/s")
        if name == "inverse":
            q.add_argument("--steering", type=float_list, default=None, metavar="H1,H2,…",
                           help="current heading per steerable wheel [rad] for the flip rule (default: none, "
                                "headings come out in [−π/2, π/2])")
        if name == "integrate":
            q.add_argument("--dt", type=finite_float, required=True, help="step [s], > 0")
            q.add_argument("--steps", type=int, default=1, help=f"number of steps, 1…{MAX_STEPS:,} (default 1)")
    for q in subs:  # -c/--config and --set after the action too: `kinematics analyze -c robot.yaml`
        add_config_argument(q, suppress=True)


def _finite(obj: Any, what: str) -> Any:
    """*obj* (numbers, lists, dicts of them) if every number in it is finite; else a one-line usage error."""
    from amrbridge.cli import UsageError

    def walk(v: Any) -> None:
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list | tuple):
            for x in v:
                walk(x)
        elif isinstance(v, float) and not math.isfinite(v):
            raise UsageError(f"{what}: the result is out of range (not a finite number); use smaller inputs")
    walk(obj)
    return obj


def main(args: argparse.Namespace) -> int:
    from amrbridge.cli import UsageError

    cfg = config_of(args)
    model = cfg.drive.model
    if args.action == "analyze":
        d = model.degrees()
        rank = model.forward(np.zeros(model.n_wheels)).rank  # the measured rows: can odometry see (vx, vy, wz)?
        print_json({"forward_rank": rank, "underdetermined": rank < 3, "mobility": d.mobility,
                    "steerability": d.steerability,
                    "maneuverability": d.maneuverability, "wheels": list(model.wheel_names),
                    "steerable": [w.name for w in model.steerable], "castors": [w.name for w in model.castors],
                    "measured": [w.name for w in model.wheels if w.measured], "drive": cfg.drive.type.value})
    elif args.action == "forward":
        measured = [i for i, w in enumerate(model.wheels) if w.measured]
        speeds = list(args.wheel_speeds)
        if len(speeds) == len(measured) and len(measured) < model.n_wheels:  # unmeasured wheels: no value
            full = [0.0] * model.n_wheels
            for i, v in zip(measured, speeds, strict=True):
                full[i] = v
            speeds = full
        elif len(speeds) != model.n_wheels:
            names = ", ".join(model.wheel_names)
            also = "" if len(measured) == model.n_wheels else \
                f", or {len(measured)} for the measured ones ({', '.join(model.wheel_names[i] for i in measured)})"
            raise UsageError(f"--wheel-speeds: expected {model.n_wheels} values ({names}){also}, got {len(speeds)}")
        n_steer = len(model.steerable)
        if args.steering is not None and len(args.steering) != n_steer:
            raise UsageError(f"--steering: expected {n_steer} values "
                             f"({', '.join(w.name for w in model.steerable)}), got {len(args.steering)}")
        with np.errstate(all="ignore"):
            fk = model.forward(speeds, args.steering)
        print_json(_finite({"vx": float(fk.twist[0]), "vy": float(fk.twist[1]), "wz": float(fk.twist[2]),
                            "residual": float(fk.residual)}, "forward"))
    elif args.action == "inverse":
        from amrbridge.kinematics.angles import HeadingRange
        from amrbridge.kinematics.tolerance import Feasibility

        n_steer = len(model.steerable)
        if args.steering is not None and len(args.steering) != n_steer:
            raise UsageError(f"--steering: expected {n_steer} values "
                             f"({', '.join(w.name for w in model.steerable)}), got {len(args.steering)}")
        lim = cfg.limits.steering  # the gate's flip rule: inside limits.steering
        twist = np.array([args.vx, args.vy, args.wz])
        with np.errstate(all="ignore"):
            inv = model.inverse(twist, args.steering, limits=HeadingRange.of(lim.min_angle, lim.max_angle))
        out = _finite({"wheel_speeds": inv.wheel_speeds.tolist(), "steering": inv.steering.tolist(),
                       "castor_rates": dict(zip((w.name for w in model.castors), inv.castor_rates.tolist(),
                                                strict=True)),
                       "infeasibility": float(inv.sliding_residual),
                       "unreachable": [model.steerable[k].name for k in inv.unreachable]}, "inverse")
        print_json(out)
        if not Feasibility(model).feasible(twist):
            from amrbridge.safety.admission import infeasible_detail

            print(f"warning: infeasible: {infeasible_detail(model, twist, inv.sliding_residual)}", file=sys.stderr)
            return EXIT_INFEASIBLE
    else:
        from amrbridge.odometry import Pose2D, Twist2D, integrate

        if args.dt <= 0:
            raise UsageError("--dt: must be > 0 s")
        if not 1 <= args.steps <= MAX_STEPS:
            raise UsageError(f"--steps: must be within 1…{MAX_STEPS} (for a longer horizon use a larger --dt)")
        pose, body = Pose2D(0.0, 0.0, 0.0), Twist2D(args.vx, args.vy, args.wz)
        progress = sys.stderr.isatty() and args.steps >= 1_000_000
        chunk = max(1, args.steps // 100)
        with np.errstate(all="ignore"):
            for k in range(args.steps):
                try:
                    pose = integrate(pose, body, args.dt, cfg.drive.odometry.integration)
                except ValueError as exc:  # the pose left the floats: an out-of-range result, not a crash
                    raise UsageError(f"integrate: the result is out of range after {k} steps ({exc})") from None
                if progress and k % chunk == 0:
                    print(f"\rintegrate: {100 * k // args.steps:3d} %", end="", file=sys.stderr, flush=True)
        if progress:
            print("\r\x1b[K", end="", file=sys.stderr, flush=True)
        print_json(_finite({"x": float(pose.x), "y": float(pose.y), "theta": float(pose.theta)}, "integrate"))
    return 0
