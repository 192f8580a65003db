"""``amrbridge demo``: closed-loop on the odometry for every drive; one run end to end with a plot."""

import json
import math

import pytest

from amrbridge.cli import main
from amrbridge.cli.demo_cmd import GEOMETRY, Pursuit, demo_config_text, mode_of, routes
from amrbridge.config import load_config_text
from amrbridge.kinematics.tolerance import Feasibility


def unicycle(ctl: Pursuit, route, pose, check, steps: int = 4000, dt: float = 0.02):
    """Follow *route* with the body twist integrated (a robot that does what it is told); *check* sees
    every command."""
    x, y, th = pose
    seg = 0
    for _ in range(steps):
        seg, (vx, vy, wz), remaining = ctl.command(route, seg, (x, y, th))
        check((vx, vy, wz))
        if remaining < 0.01 or (not route.stop and remaining < ctl.lookahead):
            return (x, y, th), True
        c, s = math.cos(th), math.sin(th)
        x, y, th = x + (c * vx - s * vy) * dt, y + (s * vx + c * vy) * dt, th + wz * dt
    return (x, y, th), False


@pytest.mark.parametrize("drive", sorted(GEOMETRY))
def test_every_command_is_one_the_bridge_admits_and_the_routes_are_reached(drive):
    model = load_config_text(demo_config_text(drive, "x", 7447)).drive.model
    mode = mode_of(model)
    feasible = Feasibility(model).feasible
    ctl = Pursuit(mode, 0.4, lookahead=0.3, max_wz=1.5)
    pose = (0.0, 0.0, 0.0)
    def check(twist):  # every command along the way is one the bridge admits for this drive
        assert feasible(twist), (drive, mode, twist)

    for route in routes(mode, 1.0):
        end, reached = unicycle(ctl, route, pose, check)
        assert reached, (drive, route.name, end)
        # where the route ends (a car rounding the square's corners passes within the lookahead)
        assert math.dist(end[:2], route.points[-1]) < (0.3 if not route.stop else 0.011), (drive, route.name)
        pose = (end[0], end[1], route.turn_to if route.turn_to is not None else end[2])


def test_modes_follow_the_feasibility_rule():
    def mode(drive):
        return mode_of(load_config_text(demo_config_text(drive, "x", 7447)).drive.model)

    assert mode("differential") == "spin"  # turns in place, cannot move sideways
    assert mode("mecanum") == "holonomic" and mode("omni") == "holonomic"
    assert mode("synchro") == "translate"  # cannot rotate its body
    # the demo's Ackermann car has no steering limits: the model lets it turn on the spot, so it does


def test_car_mode_rounds_the_corners_and_never_stops_or_reverses():
    ctl = Pursuit("car", 0.4, lookahead=0.3, max_wz=1.5)
    pose = (0.0, 0.0, 0.0)
    for route in routes("car", 1.0):
        seg = 0
        x, y, th = pose
        for _ in range(4000):
            seg, (vx, vy, wz), remaining = ctl.command(route, seg, (x, y, th))
            if remaining < 0.01 or (not route.stop and remaining < ctl.lookahead):
                break
            assert vx > 0.0 and vy == 0.0 and abs(wz) <= 1.5  # forward only, the tightest curve at most
            x, y, th = x + math.cos(th) * vx * 0.02, y + math.sin(th) * vx * 0.02, th + wz * 0.02
        else:
            raise AssertionError(f"{route.name} not reached from {pose}")
        pose = (x, y, th)


def test_demo_closes_the_square_and_reports_heading_error(capsys, tmp_path):
    png = tmp_path / "demo.png"
    code = main(["demo", "--speed", "0.8", "--size", "0.4", "--plot", str(png)])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    summary = json.loads(out[-1])
    assert summary["legs"] == 6 and summary["drive"] == "differential" and summary["mode"] == "spin"
    assert summary["timeouts"] == 0
    names = [c["leg"] for c in summary["corners"]]
    assert names == [f"square corner {k}" for k in (1, 2, 3, 4)] + ["eight, left loop", "eight, right loop"]
    for corner, want in zip(summary["corners"][:4], [(0.4, 0.0), (0.4, 0.4), (0.0, 0.4), (0.0, 0.0)],
                            strict=True):
        assert math.dist(corner["truth"][:2], want) < 0.05, corner  # closed loop: the true robot is there
        assert "heading_error_rad" in corner and abs(corner["heading_error_rad"]) < 0.02
    assert summary["square_closure_m"] < 0.05  # the true robot ends the square where it began
    # encoder odometry vs the simulator's true wheel motion, compared once both are at rest
    assert summary["at_rest"] is True
    assert summary["final_error_m"] < 0.05
    assert any(line.startswith("square corner 1") and "°" in line for line in out)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
