"""``amrbridge kinematics``: the drive model of a robot config, as JSON on stdout."""

from __future__ import annotations

import argparse

import numpy as np

from amrbridge.cli.common import add_config_argument, config_of, finite_float, float_list, print_json


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    sub.add_parser("analyze", help="degrees of mobility, steerability, maneuverability; wheel names")
    fwd = sub.add_parser("forward", help="wheel speeds [rad/s] (+ steering headings [rad]) → body twist")
    fwd.add_argument("--wheel-speeds", type=float_list, required=True, metavar="A,B,…",
                     help="ψ̇ per wheel in config order [rad/s]")
    fwd.add_argument("--steering", type=float_list, default=None, metavar="H1,H2,…",
                     help="heading per steerable wheel in order [rad], 0 = rolling forward")
    for name in ("inverse", "integrate"):
        q = sub.add_parser(name, help="body twist → wheel speeds and steering" if name == "inverse"
                           else "integrate a constant body twist from the origin")
        q.add_argument("--vx", type=finite_float, default=0.0, help="m/s")
        q.add_argument("--vy", type=finite_float, default=0.0, help="m/s")
        q.add_argument("--wz", type=finite_float, default=0.0, help="rad/s")
        if name == "inverse":
            q.add_argument("--steering", type=float_list, default=None, metavar="H1,H2,…",
                           help="current heading per steerable wheel [rad] for the flip rule (default: none, "
                                "headings come out in [−π/2, π/2])")
        if name == "integrate":
            q.add_argument("--dt", type=finite_float, required=True, help="step [s], > 0")
            q.add_argument("--steps", type=int, default=1, help="number of steps (default 1)")


def main(args: argparse.Namespace) -> int:
    from amrbridge.cli import UsageError

    cfg = config_of(args)
    model = cfg.drive.model
    if args.action == "analyze":
        d = model.degrees()
        print_json({"mobility": d.mobility, "steerability": d.steerability,
                    "maneuverability": d.maneuverability, "wheels": list(model.wheel_names),
                    "steerable": [w.name for w in model.steerable], "drive": cfg.drive.type.value})
    elif args.action == "forward":
        if len(args.wheel_speeds) != model.n_wheels:
            raise UsageError(f"--wheel-speeds: expected {model.n_wheels} values "
                             f"({', '.join(model.wheel_names)}), got {len(args.wheel_speeds)}")
        n_steer = len(model.steerable)
        if args.steering is not None and len(args.steering) != n_steer:
            raise UsageError(f"--steering: expected {n_steer} values "
                             f"({', '.join(w.name for w in model.steerable)}), got {len(args.steering)}")
        fk = model.forward(args.wheel_speeds, args.steering)
        print_json({"vx": float(fk.twist[0]), "vy": float(fk.twist[1]), "wz": float(fk.twist[2]),
                    "residual": fk.residual})
    elif args.action == "inverse":
        from amrbridge.kinematics.angles import HeadingRange

        n_steer = len(model.steerable)
        if args.steering is not None and len(args.steering) != n_steer:
            raise UsageError(f"--steering: expected {n_steer} values "
                             f"({', '.join(w.name for w in model.steerable)}), got {len(args.steering)}")
        lim = cfg.limits.steering  # the gate's flip rule: inside limits.steering
        inv = model.inverse(np.array([args.vx, args.vy, args.wz]), args.steering,
                            limits=HeadingRange.of(lim.min_angle, lim.max_angle))
        print_json({"wheel_speeds": inv.wheel_speeds.tolist(), "steering": inv.steering.tolist(),
                    "infeasibility": inv.sliding_residual,
                    "unreachable": [model.steerable[k].name for k in inv.unreachable]})
    else:
        from amrbridge.odometry import Pose2D, Twist2D, integrate

        if args.dt <= 0:
            raise UsageError("--dt: must be > 0 s")
        if args.steps < 1:
            raise UsageError("--steps: must be >= 1")
        pose, twist = Pose2D(0.0, 0.0, 0.0), Twist2D(args.vx, args.vy, args.wz)
        for _ in range(args.steps):
            pose = integrate(pose, twist, args.dt, cfg.drive.odometry.integration)
        print_json({"x": pose.x, "y": pose.y, "theta": pose.theta})
    return 0
