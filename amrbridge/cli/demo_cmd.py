"""``amrbridge demo``: drive a square and a figure eight on the embedded default, odometry vs ground truth.

Everything real but the wheels: the bridge and the firmware simulator run in this process on a virtual
bus, and the demo sends its commands over a Zenoh client session to the bridge, exactly as teleop would.
The manoeuvres adapt to the drive: drives that can turn in place do so at the square's corners, the others
drive an arc; a synchro drive (which cannot rotate) translates along both paths. Each leg prints odometry
and truth as the leg ends (while moving, so the odometry trails by the frames in flight); the summary's
``final_error_m`` compares them once the robot has stopped (``at_rest``), which is the odometry's own error.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import uuid
from typing import Any

from amrbridge.cli.common import positive_float
from amrbridge.kinematics.drives import DriveType

#: Geometry of the demo robot per drive type (the embedded default is the differential one).
GEOMETRY: dict[str, dict[str, float]] = {
    "differential": {"wheel_radius": 0.1, "wheel_separation": 0.5},
    "skid_steer": {"wheel_radius": 0.12, "wheel_separation": 0.55, "wheelbase": 0.45},
    "mecanum": {"wheel_radius": 0.076, "wheelbase": 0.5, "track_width": 0.5},
    "omni": {"wheel_radius": 0.05, "wheel_distance": 0.2, "wheel_count": 3},
    "steered": {"wheel_radius": 0.1, "wheel_distance": 0.4},
    "tricycle": {"wheel_radius": 0.1, "wheelbase": 0.6, "wheel_separation": 0.5},
    "synchro": {"wheel_radius": 0.08, "wheel_distance": 0.25, "wheel_count": 3},
    "ackermann": {"wheel_radius": 0.15, "wheelbase": 1.0, "track_width": 0.7},
    "omnidrive": {"wheel_radius": 0.1, "wheel_distance": 0.35},
    "bicycle": {"wheel_radius": 0.3, "front_distance": 0.6, "rear_distance": 0.5},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drive", default="differential", choices=sorted(GEOMETRY), help="drive type of the robot")
    p.add_argument("--plot", metavar="PNG", default=None, help="write both paths (odometry, truth) to a PNG")
    p.add_argument("--speed", type=positive_float, default=0.4, help="linear speed [m/s] (default 0.4)")
    p.add_argument("--size", type=positive_float, default=1.0, help="square side and eight diameter [m]")


def demo_config_text(drive: str, channel: str, port: int) -> str:
    params = ", ".join(f"{k}: {v}" for k, v in GEOMETRY[drive].items())
    return (f"robot: {{name: demo}}\ndrive: {{type: {drive}, {params}}}\n"
            f"can: {{interface: virtual, channel: {channel}}}\nprotocol: {{profile: amr_drive}}\n"
            f"zenoh: {{mode: peer, listen: [tcp/127.0.0.1:{port}]}}\ncontrol: {{cmd_vel_timeout: 0.3}}\n")


def legs(model, speed: float, size: float) -> list[tuple[str, tuple[float, float, float], float]]:
    """(name, twist, seconds) for a square and a figure eight that this drive can follow."""
    from amrbridge.kinematics.tolerance import Feasibility

    feasible = Feasibility(model).feasible  # the bridge's own rule: what it admits, the demo may command
    rotate_in_place = feasible([0.0, 0.0, 1.0])
    can_rotate = feasible([1.0, 0.0, 1.0])
    side = size / speed
    out: list[tuple[str, tuple[float, float, float], float]] = []
    if not can_rotate:  # synchro: translate along the square and two circles
        for k, (vx, vy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
            out.append((f"square side {k + 1}", (vx * speed, vy * speed, 0.0), side))
        n = 24
        r = size / 2
        for sign, name in ((1, "eight, left loop"), (-1, "eight, right loop")):
            for i in range(n):  # a circle as n chords, heading fixed
                a = 2 * math.pi * (i + 0.5) / n
                out.append((name, (speed * math.cos(a), sign * speed * math.sin(a), 0.0), 2 * math.pi * r / speed / n))
        return out
    radius = size / 4
    for k in range(4):
        out.append((f"square side {k + 1}", (speed, 0.0, 0.0), side))
        if rotate_in_place:
            w = min(2.0, speed / radius)
            out.append((f"square corner {k + 1}", (0.0, 0.0, w), (math.pi / 2) / w))
        else:  # a quarter arc
            out.append((f"square corner {k + 1}", (speed, 0.0, speed / radius), (math.pi / 2) * radius / speed))
    r = size / 2
    w = speed / r
    out.append(("eight, left loop", (speed, 0.0, w), 2 * math.pi / w))
    out.append(("eight, right loop", (speed, 0.0, -w), 2 * math.pi / w))
    return out


async def run_demo(args: argparse.Namespace) -> dict:
    import zenoh

    from amrbridge.config import load_config_text
    from amrbridge.service import Bridge, State
    from amrbridge.transport.zenoh_config import loopback_config

    port = _free_port()
    cfg = load_config_text(demo_config_text(args.drive, f"demo-{uuid.uuid4().hex[:8]}", port), source="demo")
    model = cfg.drive.model
    path_odom: list[tuple[float, float]] = []
    path_truth: list[tuple[float, float]] = []
    report: list[dict[str, Any]] = []
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        session = await asyncio.to_thread(zenoh.open, loopback_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
        pub = session.declare_publisher(f"{cfg.key_prefix}/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON)
        try:
            loop = asyncio.get_running_loop()
            end = loop.time() + 15
            while bridge.state is not State.RUNNING:
                if loop.time() > end:
                    raise RuntimeError(f"the bridge did not start: {bridge.last_error}")
                await asyncio.sleep(0.05)
            for name, twist, seconds in legs(model, args.speed, args.size):
                payload = json.dumps({"vx": twist[0], "vy": twist[1], "wz": twist[2]})
                t_end = loop.time() + seconds
                while loop.time() < t_end:
                    pub.put(payload)
                    p, t = bridge.pose, bridge.firmware.truth_pose
                    path_odom.append((p.x, p.y))
                    path_truth.append((t.x, t.y))
                    await asyncio.sleep(0.05)
                p, t = bridge.pose, bridge.firmware.truth_pose
                row = {"leg": name, "odom": [round(p.x, 4), round(p.y, 4), round(p.theta, 4)],
                       "truth": [round(t.x, 4), round(t.y, 4), round(t.theta, 4)],
                       "error_m": round(math.hypot(p.x - t.x, p.y - t.y), 4)}
                report.append(row)
                print(f"{name:20s} odom ({p.x:+.3f}, {p.y:+.3f}, {p.theta:+.3f})   "
                      f"truth ({t.x:+.3f}, {t.y:+.3f}, {t.theta:+.3f})   error {row['error_m']:.3f} m", flush=True)
            # compare at rest: while moving, the odometry trails the truth by the frames still in flight
            # (tens of ms on a loaded machine: centimetres at 0.8 m/s)
            zero = json.dumps({"vx": 0.0, "vy": 0.0, "wz": 0.0})
            end = loop.time() + 5.0
            still = 0
            while still < 5 and loop.time() < end:
                pub.put(zero)
                await asyncio.sleep(0.05)
                tw, est = bridge.firmware.truth_twist, bridge.estimator.twist
                at_rest = max(abs(tw.vx), abs(tw.vy), abs(tw.wz), abs(est.vx), abs(est.vy), abs(est.wz)) < 1e-6
                still = still + 1 if at_rest else 0
            p, t = bridge.pose, bridge.firmware.truth_pose
            at_rest_row = {"odom": [round(p.x, 4), round(p.y, 4), round(p.theta, 4)],
                           "truth": [round(t.x, 4), round(t.y, 4), round(t.theta, 4)],
                           "error_m": round(math.hypot(p.x - t.x, p.y - t.y), 4), "at_rest": still >= 5}
            print(f"{'stopped':20s} odom ({p.x:+.3f}, {p.y:+.3f}, {p.theta:+.3f})   "
                  f"truth ({t.x:+.3f}, {t.y:+.3f}, {t.theta:+.3f})   error {at_rest_row['error_m']:.3f} m", flush=True)
        finally:
            pub.undeclare()
            await asyncio.to_thread(session.close)
            bridge.stop()
            await runner
    final = at_rest_row
    summary = {"drive": args.drive, "legs": len(report), "final_odom": final["odom"], "final_truth": final["truth"],
               "final_error_m": final["error_m"], "at_rest": final["at_rest"],
               "max_error_m": max(r["error_m"] for r in report)}
    if args.plot:
        _plot(args.plot, args.drive, path_odom, path_truth)
        summary["plot"] = args.plot
    return summary


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _plot(path: str, drive: str, odom: list, truth: list) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from amrbridge.cli import UsageError

        raise UsageError("--plot needs matplotlib: pip install 'amrbridge[plot]'") from None
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(*zip(*truth, strict=True), label="ground truth (simulator)", lw=3, alpha=0.5)
    ax.plot(*zip(*odom, strict=True), label="odometry (bridge)", lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"amrbridge demo: {drive} drive")
    ax.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    if args.drive not in {t.value for t in DriveType}:
        from amrbridge.cli import UsageError

        raise UsageError(f"--drive: unknown drive type {args.drive!r}")
    summary = asyncio.run(run_demo(args))
    json.dump(summary, sys.stdout)
    sys.stdout.write("\n")
    return 0
