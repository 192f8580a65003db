"""``amrbridge demo``: drive a square and a figure eight on the embedded default, odometry vs ground truth.

Everything real but the wheels: the bridge and the firmware simulator run in this process on a virtual
bus; the demo is a :class:`~amrbridge.client.RobotClient` of it, as an application would be. It drives
closed-loop on the odometry it reads from ``…/pose``: waypoints followed by pure pursuit (:class:`Pursuit`),
so the square closes however late the loop runs on a loaded machine. The manoeuvres adapt to the drive
(:func:`mode_of`): drives that turn in place stop and turn at the square's corners, cars round them,
holonomic drives translate and hold their heading, a synchro drive translates. At each corner (and at the
end of each loop of the eight) it prints odometry and truth with the position and heading error;
``square_closure_m`` is how far the *true* robot ends from where the square started, ``final_error_m`` the
odometry's own error once both have stopped (``at_rest``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import sys
import uuid
from dataclasses import dataclass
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
            f"zenoh: {{mode: peer, listen: [tcp/127.0.0.1:{port}]}}\ncontrol: {{cmd_vel_timeout: 0.3}}\n"
            # the bridge ramps the twist (its gate), the simulated drives can follow the ramp: the tracking
            # slip check then compares a healthy wheel with a setpoint it can reach
            "limits: {linear: {x: {max_acceleration: 1.0}, y: {max_acceleration: 1.0}}, "
            "angular: {z: {max_acceleration: 3.0}}}\nsim: {max_acceleration: 100.0}\n")


# ------------------------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Route:
    """One path to follow: waypoints in the odom frame; ``stop`` = come to rest at the end (a square corner),
    then turn in place to ``turn_to`` if given."""

    name: str
    points: tuple[tuple[float, float], ...]
    stop: bool = True
    turn_to: float | None = None


def mode_of(model) -> str:
    """How this drive follows a path, by the bridge's own feasibility rule (what it admits, the demo may
    command): ``holonomic`` (translates any way, holds its heading), ``translate`` (cannot rotate: synchro),
    ``spin`` (differential-like, turns in place at corners), ``car`` (needs forward speed to turn)."""
    from amrbridge.kinematics.tolerance import Feasibility

    feasible = Feasibility(model).feasible
    if not feasible([1.0, 0.0, 1.0]):
        return "translate"
    if feasible([0.0, 1.0, 0.0]) and feasible([1.0, 1.0, 1.0]):
        return "holonomic"
    return "spin" if feasible([0.0, 0.0, 1.0]) else "car"


def routes(mode: str, size: float) -> list[Route]:
    """A square (side *size*, counter-clockwise from the origin along +x) and a figure eight (two loops of
    diameter *size* through the origin), as waypoints."""
    corners = [(size, 0.0), (size, size), (0.0, size), (0.0, 0.0)]
    out: list[Route] = []
    start = (0.0, 0.0)
    for k, c in enumerate(corners):
        if mode == "spin":  # drive the side, stop, turn in place to the next side's heading
            out.append(Route(f"square corner {k + 1}", (start, c), stop=True, turn_to=_wrap(math.pi / 2 * (k + 1))))
        else:  # a car rounds the corner without stopping, a holonomic robot stops and changes direction
            out.append(Route(f"square corner {k + 1}", (start, c), stop=mode != "car"))
        start = c
    r, n = size / 2, 36
    for sign, name in ((1.0, "eight, left loop"), (-1.0, "eight, right loop")):
        # a circle of radius r through the origin, centre (0, ±r), starting along +x
        pts = tuple((r * math.sin(2 * math.pi * i / n), sign * r * (1 - math.cos(2 * math.pi * i / n)))
                    for i in range(1, n + 1))
        out.append(Route(name, ((0.0, 0.0), *pts), stop=True))
    return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class Pursuit:
    """Pure pursuit on the odometry: a carrot ``lookahead`` m ahead on the route; curvature 2·y/L² toward it
    (``spin``/``car``), or a velocity straight at it with the heading held (``holonomic``/``translate``).
    The speed tapers towards the end of a route that stops there. Pure: pose in, twist out."""

    def __init__(self, mode: str, speed: float, lookahead: float, max_wz: float = 2.0, decel: float = 0.5) -> None:
        # decel [m/s²]: the taper v = √(2·a·d) stops at the end; below the bridge's limit so that it can follow
        self.mode, self.speed, self.lookahead, self.max_wz, self.decel = mode, speed, lookahead, max_wz, decel

    def command(self, route: Route, seg: int, pose: tuple[float, float, float],
                hold: float = 0.0) -> tuple[int, tuple[float, float, float], float]:
        """(waypoint index, body twist (vx, vy, wz), distance to the route's end once its last waypoint is
        the carrot, else inf)."""
        x, y, th = pose
        pts = route.points
        while seg < len(pts) - 1 and math.hypot(pts[seg][0] - x, pts[seg][1] - y) < self.lookahead:
            seg += 1  # passed (or within reach of) this waypoint: aim at the next
        tx, ty = pts[seg]
        remaining = math.hypot(pts[-1][0] - x, pts[-1][1] - y) if seg == len(pts) - 1 else math.inf
        v = self.speed if not route.stop else min(self.speed, max(0.03, math.sqrt(2.0 * self.decel * remaining)))
        dx, dy = tx - x, ty - y
        lx, ly = math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy
        dist = math.hypot(lx, ly)
        if self.mode in ("holonomic", "translate"):
            vx, vy = (v * lx / dist, v * ly / dist) if dist > 1e-9 else (0.0, 0.0)
            wz = 0.0 if self.mode == "translate" else max(-self.max_wz, min(self.max_wz, 2.0 * _wrap(hold - th)))
            return seg, (vx, vy, wz), remaining
        if self.mode == "car" and lx <= 0.0:  # a car cannot turn on the spot: the tightest curve towards it
            return seg, (v, 0.0, math.copysign(self.max_wz, ly or 1.0)), remaining
        if lx <= 0.0 and remaining < self.lookahead:  # the end is behind, and close: passed it, arrived
            return seg, (0.0, 0.0, 0.0), 0.0
        if lx <= 0.0 and self.mode == "spin":  # the carrot is behind: turn towards it first
            return seg, (0.0, 0.0, math.copysign(min(self.max_wz, 1.5), ly or 1.0)), remaining
        kappa = 2.0 * ly / max(dist * dist, 1e-9)
        v = min(v, self.max_wz / abs(kappa)) if kappa else v  # slow down rather than leave the curve
        return seg, (v, 0.0, max(-self.max_wz, min(self.max_wz, v * kappa))), remaining


# ------------------------------------------------------------------------------------------- the run
ARRIVED = 0.01  # m from a route's end (odometry): arrived
ALIGNED = 0.005  # rad: turned in place to the next side
TICK = 0.05  # s between commands (the bridge holds each for control.cmd_vel_timeout)


async def run_demo(args: argparse.Namespace) -> dict:
    from amrbridge.client import RobotClient
    from amrbridge.config import load_config_text
    from amrbridge.service import Bridge, State

    port = _free_port()
    cfg = load_config_text(demo_config_text(args.drive, f"demo-{uuid.uuid4().hex[:8]}", port), source="demo")
    mode = mode_of(cfg.drive.model)
    ctl = Pursuit(mode, args.speed, lookahead=max(0.1, 0.3 * args.size), max_wz=1.5)
    path_odom: list[tuple[float, float, float]] = []
    path_truth: list[tuple[float, float, float]] = []
    report: list[dict[str, Any]] = []
    square_closure = math.nan
    async with Bridge(cfg, simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        try:
            async with RobotClient(cfg) as robot:
                loop = asyncio.get_running_loop()
                end = loop.time() + 15
                while bridge.state is not State.RUNNING:
                    if loop.time() > end:
                        raise RuntimeError(f"the bridge did not start: {bridge.last_error}")
                    await asyncio.sleep(0.05)
                latest: dict[str, Any] = {}
                feed = asyncio.ensure_future(_latest(robot.poses(), latest))

                def healthy() -> str | None:
                    ok = bridge.state is State.RUNNING
                    return None if ok else f"the bridge is {bridge.state.value}: {bridge.last_error}"

                def truth() -> tuple[float, float, float]:
                    t = bridge.firmware.truth_pose
                    return (t.x, t.y, t.theta)

                async def pose() -> tuple[float, float, float]:  # the odometry as a client sees it
                    while "pose" not in latest:
                        await asyncio.sleep(0.01)
                    p = latest["pose"]
                    return (p["x"], p["y"], p["theta"])

                try:
                    for route in routes(mode, args.size):
                        row = await _follow(robot, ctl, route, pose, truth, path_odom, path_truth, args.speed,
                                            healthy)
                        report.append(row)
                        _print_row(route.name, row)
                        if route.name == "square corner 4":
                            square_closure = math.hypot(*truth()[:2])
                    at_rest_row = await _at_rest(robot, bridge)
                finally:
                    feed.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await feed
        finally:
            bridge.stop()
            await runner
    _print_row("stopped", at_rest_row)
    summary = {"drive": args.drive, "mode": mode, "legs": len(report), "corners": report,
               "square_closure_m": round(square_closure, 4),
               "final_odom": at_rest_row["odom"], "final_truth": at_rest_row["truth"],
               "final_error_m": at_rest_row["error_m"],
               "final_heading_error_rad": at_rest_row["heading_error_rad"], "at_rest": at_rest_row["at_rest"],
               "max_error_m": max(r["error_m"] for r in report),
               "max_heading_error_rad": max(abs(r["heading_error_rad"]) for r in report),
               "timeouts": sum(r["timeout"] for r in report)}
    if args.plot:
        _plot(args.plot, args.drive, path_odom, path_truth)
        summary["plot"] = args.plot
    return summary


def _print_row(name: str, row: dict[str, Any]) -> None:
    o, t = row["odom"], row["truth"]
    print(f"{name:20s} odom ({o[0]:+.3f}, {o[1]:+.3f}, {o[2]:+.3f})   truth ({t[0]:+.3f}, {t[1]:+.3f}, "
          f"{t[2]:+.3f})   error {row['error_m']:.3f} m {math.degrees(row['heading_error_rad']):+.2f}°"
          + ("   (timed out)" if row.get("timeout") else ""), flush=True)


async def _latest(poses: Any, into: dict[str, Any]) -> None:
    async for p in poses:
        into["pose"] = p


def _row(name: str, odom: tuple[float, float, float], truth: tuple[float, float, float]) -> dict[str, Any]:
    return {"leg": name, "odom": [round(v, 4) for v in odom], "truth": [round(v, 4) for v in truth],
            "error_m": round(math.hypot(odom[0] - truth[0], odom[1] - truth[1]), 4),
            "heading_error_rad": round(_wrap(odom[2] - truth[2]), 5)}


class DemoFault(Exception):
    """The bridge left ``running`` during the demo (a fault or a latched stop): the demo ends there."""


async def _follow(robot: Any, ctl: Pursuit, route: Route, pose: Any, truth: Any, path_odom: list,
                  path_truth: list, speed: float, healthy: Any = None) -> dict[str, Any]:
    """Drive *route* on the odometry until arrived (and turned); bounded by 5× its nominal time + 10 s."""
    loop = asyncio.get_running_loop()
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(route.points))
    deadline = loop.time() + 5.0 * length / speed + 10.0
    seg, timeout = 0, False
    while True:
        if healthy is not None and (why := healthy()) is not None:
            raise DemoFault(f"{route.name}: {why}")
        p = await pose()
        path_odom.append(p)
        path_truth.append(truth())
        seg, twist, remaining = ctl.command(route, seg, p)
        if remaining < ARRIVED or (not route.stop and remaining < ctl.lookahead):
            break
        if loop.time() > deadline:
            timeout = True
            break
        await robot.command(*twist)
        await asyncio.sleep(TICK)
    if route.stop:
        await robot.command(0.0, 0.0, 0.0)
    while route.turn_to is not None and not timeout:
        err = _wrap(route.turn_to - (await pose())[2])
        if abs(err) < ALIGNED:
            break
        if loop.time() > deadline:
            timeout = True
            break
        await robot.command(0.0, 0.0, math.copysign(max(0.1, min(1.5, 3.0 * abs(err))), err))
        await asyncio.sleep(TICK)
    if route.stop:  # compare once the robot no longer moves (while moving, the odometry trails the truth)
        await robot.command(0.0, 0.0, 0.0)
        await _settle(pose)
    row = _row(route.name, await pose(), truth())
    row["timeout"] = timeout
    return row


async def _settle(pose: Any, still: float = 1e-4, checks: int = 3) -> None:
    last, n = await pose(), 0
    for _ in range(40):
        await asyncio.sleep(TICK)
        now = await pose()
        n = n + 1 if max(abs(a - b) for a, b in zip(now, last, strict=True)) < still else 0
        last = now
        if n >= checks:
            return


async def _at_rest(robot: Any, bridge: Any) -> dict[str, Any]:
    """Zero until truth and odometry both stand still, then compare them (the odometry's own error)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + 5.0
    still = 0
    while still < 5 and loop.time() < end:
        await robot.command(0.0, 0.0, 0.0)
        await asyncio.sleep(TICK)
        tw, est = bridge.firmware.truth_twist, bridge.estimator.twist
        at_rest = max(abs(tw.vx), abs(tw.vy), abs(tw.wz), abs(est.vx), abs(est.vy), abs(est.wz)) < 1e-6
        still = still + 1 if at_rest else 0
    p, t = bridge.pose, bridge.firmware.truth_pose
    row = _row("stopped", (p.x, p.y, p.theta), (t.x, t.y, t.theta))
    row["at_rest"] = still >= 5
    return row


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
    ax.plot([p[0] for p in truth], [p[1] for p in truth], label="ground truth (simulator)", lw=3, alpha=0.5)
    ax.plot([p[0] for p in odom], [p[1] for p in odom], label="odometry (bridge)", lw=1)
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
    try:
        summary = asyncio.run(run_demo(args))
    except DemoFault as exc:
        print(f"error: demo stopped at {exc}", file=sys.stderr)
        return 1
    json.dump(summary, sys.stdout)
    sys.stdout.write("\n")
    return 0
