"""UMBmark: the closed forms against an independent simulation of the wheels, hand-worked examples from the
paper's geometry, the CLI's scripted mode and its errors."""

from __future__ import annotations

import json
import math

import pytest
import yaml

from amrbridge.calibration import umbmark
from amrbridge.calibration.umbmark import Direction, DriveErrors
from amrbridge.cli import main
from amrbridge.config import load_config_text
from tests.helpers import ROOT

R, B = 0.1, 0.5  # configured wheel radius and separation [m] (the embedded default robot)
TRUTH = (0.101, 0.100, 0.51)  # the issue's robot: left wheel 1 % larger, separation 2 % wider


def wheels_oracle(rl: float, rr: float, bt: float, plan: list[tuple[float, float]], n: int = 4000):
    """Integrate a differential drive whose wheels turn by the planned angles [rad] (left, right) per segment,
    with true radii and separation, in n small steps each (midpoint heading): the truth the formulas must
    match, computed without any of them."""
    x = y = th = 0.0
    for pl, pr in plan:
        dl, dr = pl / n, pr / n
        for _ in range(n):
            v = (rl * dl + rr * dr) / 2
            w = (rr * dr - rl * dl) / bt
            x += v * math.cos(th + w / 2)
            y += v * math.sin(th + w / 2)
            th += w
    return x, y, th


def square_plan(side: float, direction: str) -> list[tuple[float, float]]:
    """What a perfect odometric controller does with the configured R, B: equal wheel angles side/R on a
    leg, ±(π/2)(B/2)/R on a corner (right wheel forward for a left turn)."""
    s = 1 if direction == "ccw" else -1
    turn = (math.pi / 2) * (B / 2) / R
    return [seg for _ in range(4) for seg in ((side / R, side / R), (-s * turn, s * turn))]


def errors_of(rl: float, rr: float, bt: float) -> DriveErrors:
    """E_d = D_R/D_L, E_s = mean/configured, E_b = b_true/(E_s b): the definitions of the module docstring."""
    e_s = (rl + rr) / (2 * R)
    return DriveErrors(rr / rl, bt / (e_s * B), e_s)


@pytest.mark.parametrize("truth", [TRUTH, (0.099, 0.1, 0.49), (0.1, 0.1, 0.5), (0.1005, 0.0995, 0.5)])
@pytest.mark.parametrize("side", [1.0, 4.0])
@pytest.mark.parametrize("direction", ["cw", "ccw"])
def test_square_return_is_the_true_end_of_the_wheel_motion(truth, side, direction):
    expected = wheels_oracle(*truth, square_plan(side, direction))
    got = umbmark.square_return(errors_of(*truth), side, B, Direction(direction))
    assert got == pytest.approx(expected, abs=1e-9)


def test_straight_return_is_the_arc_of_unequal_wheels():
    expected = wheels_oracle(*TRUTH, [(2.0 / R, 2.0 / R)])
    assert umbmark.straight_return(errors_of(*TRUTH), 2.0, B) == pytest.approx(expected, abs=1e-10)


@pytest.mark.parametrize("side", [1.0, 4.0])
def test_solve_recovers_the_issue_robot_exactly_with_a_straight_run(side):
    cw = wheels_oracle(*TRUTH, square_plan(side, "cw"))[:2]
    ccw = wheels_oracle(*TRUTH, square_plan(side, "ccw"))[:2]
    sx, sy, _ = wheels_oracle(*TRUTH, [(side / R, side / R)])
    sol = umbmark.solve(cw, ccw, side, B, straight=(sx - side, sy))
    assert sol.residual < 1e-9
    rl, rr, b = umbmark.corrected_geometry(R, R, B, sol.errors)
    assert (rl, rr, b) == pytest.approx(TRUTH, rel=1e-8)


def test_without_the_scale_solve_gives_ratio_and_effective_wheelbase():
    # E_s = 1.005 is invisible in the squares; what is recovered is E_d and b_true / E_s (within the 0.5 %
    # the unknown scale shrinks the offsets by: the deviations from 1 are then good to ~0.5 % of themselves)
    side = 1.0
    cw = wheels_oracle(*TRUTH, square_plan(side, "cw"))[:2]
    ccw = wheels_oracle(*TRUTH, square_plan(side, "ccw"))[:2]
    sol = umbmark.solve(cw, ccw, side, B)
    truth = errors_of(*TRUTH)
    assert sol.errors.e_s == 1.0
    assert sol.errors.e_d - 1 == pytest.approx(truth.e_d - 1, rel=0.01)
    assert sol.errors.e_b - 1 == pytest.approx(truth.e_b - 1, rel=0.01)
    rl, rr, b = umbmark.corrected_geometry(R, R, B, sol.errors)
    assert (rl + rr) / 2 == pytest.approx(R, rel=1e-12)  # the paper's correction keeps the mean radius
    assert rr / rl == pytest.approx(TRUTH[1] / TRUTH[0], rel=1e-4)


def test_solve_is_exact_when_the_mean_radius_is_right():
    truth = (0.1005, 0.0995, 0.508)  # mean radius = configured: the squares hold everything
    cw = wheels_oracle(*truth, square_plan(4.0, "cw"))[:2]
    ccw = wheels_oracle(*truth, square_plan(4.0, "ccw"))[:2]
    sol = umbmark.solve(cw, ccw, 4.0, B)
    assert umbmark.corrected_geometry(R, R, B, sol.errors) == pytest.approx(truth, rel=1e-8)
    # the paper's first-order formulas land close, not exactly (β ≈ 1.8° per 4 m leg here)
    assert sol.first.e_d == pytest.approx(truth[1] / truth[0], abs=5e-4)
    assert sol.first.e_b == pytest.approx(truth[2] / B, abs=2e-3)


def test_hand_worked_turn_error_only():
    # α = 1° per corner, no curvature (β = 0), L = 4 m. Leg by leg (CCW): heading 0, 90−α, 180−2α, 270−3α:
    # (L, 0) + (Lα, L) + (−L, 2Lα) + (−3Lα, −L) = (−2Lα, 2Lα); CW mirrors to (−2Lα, −2Lα).
    # 2Lα = 8 × 0.0174533 = 0.139626 m.
    a = math.radians(1.0)
    d = 2 * 4.0 * a
    f = umbmark.first_order((-d, -d), (-d, d), 4.0, B)
    assert d == pytest.approx(0.139626, abs=1e-6)
    assert f.alpha == pytest.approx(a, abs=1e-12)
    assert f.beta == pytest.approx(0.0, abs=1e-12)
    assert f.e_d == 1.0
    assert f.e_b == pytest.approx(90 / 89, abs=1e-12)  # E_b = 90°/(90° − α) = 1.011236


def test_hand_worked_curvature_only():
    # β = 0.5° per leg, no turn error. CCW: headings β/2, 90+3β/2, 180+5β/2, 270+7β/2 give
    # x = L(7β/2 − 3β/2) = 2Lβ, y = L(β/2 − 5β/2) = −2Lβ; CW: x = −2Lβ, y = −2Lβ.
    # R = (L/2)/sin(β/2) = 2/sin(0.25°) = 458.37 m, E_d = (R + 0.25)/(R − 0.25) = 1.0010914
    b = math.radians(0.5)
    d = 2 * 4.0 * b
    f = umbmark.first_order((-d, -d), (d, -d), 4.0, B)
    assert f.alpha == pytest.approx(0.0, abs=1e-12)
    assert f.beta == pytest.approx(b, abs=1e-12)
    assert f.e_d == pytest.approx(1.0010914, abs=1e-7)
    assert f.e_b == 1.0


def test_signs_follow_the_physics():
    # a wider true wheelbase under-turns every corner: CCW ends behind and left of the start (x < 0, y > 0)
    x, y, _ = umbmark.square_return(DriveErrors(1.0, 1.02), 4.0, B, Direction.CCW)
    assert x < 0 < y
    # a larger right wheel curves every leg to the left (β > 0): E_d > 1 comes back from its offsets
    e = DriveErrors(1.01, 1.0)
    cw = umbmark.square_return(e, 4.0, B, Direction.CW)[:2]
    ccw = umbmark.square_return(e, 4.0, B, Direction.CCW)[:2]
    assert umbmark.first_order(cw, ccw, 4.0, B).beta > 0
    assert umbmark.solve(cw, ccw, 4.0, B).errors.e_d == pytest.approx(1.01, abs=1e-10)


def test_centre_of_gravity_and_e_max():
    assert umbmark.centre_of_gravity([(0.1, -0.2), (0.3, 0.0)]) == pytest.approx((0.2, -0.1))
    assert umbmark.e_max_syst((0.03, 0.04), (0.0, -0.01)) == pytest.approx(0.05)  # max(5 cm, 1 cm)
    with pytest.raises(ValueError):
        umbmark.centre_of_gravity([])


@pytest.mark.parametrize("side, sep", [(0.0, B), (-1.0, B), (math.nan, B), (4.0, 0.0), (4.0, math.inf)])
def test_bad_geometry_is_refused(side, sep):
    with pytest.raises(ValueError, match="must be a finite length"):
        umbmark.first_order((0.0, 0.0), (0.0, 0.0), side, sep)


def test_offsets_no_systematic_error_can_make_are_refused():
    with pytest.raises(ValueError, match="not a systematic odometry error"):
        umbmark.solve((-50.0, -50.0), (-50.0, 50.0), 4.0, B)


# ---------------------------------------------------------------------------------------------- CLI
def run(capsys, *argv):
    code = main(["calibrate", "umbmark", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def oracle_flags(side: float) -> list[str]:
    cw = wheels_oracle(*TRUTH, square_plan(side, "cw"))
    ccw = wheels_oracle(*TRUTH, square_plan(side, "ccw"))
    sx, sy, _ = wheels_oracle(*TRUTH, [(side / R, side / R)])
    # two identical runs per direction: their centre of gravity is the same point
    return [f"--cw={cw[0]},{cw[1]}", f"--cw={cw[0]},{cw[1]}", f"--ccw={ccw[0]},{ccw[1]}",
            f"--ccw={ccw[0]},{ccw[1]}", f"--straight={sx - side},{sy}", "--side", str(side)]


def test_cli_scripted_prints_and_writes_the_corrected_geometry(capsys, tmp_path):
    out_yaml = tmp_path / "drive.yaml"
    code, out, err = run(capsys, *oracle_flags(4.0), "--yaml", str(out_yaml))
    assert code == 0, err
    report = json.loads(out)
    assert report["runs"] == {"cw": 2, "ccw": 2}
    assert report["corrected"]["radius"] == pytest.approx({"left": TRUTH[0], "right": TRUTH[1]}, rel=1e-8)
    assert report["corrected"]["wheel_separation"] == pytest.approx(TRUTH[2], rel=1e-8)
    assert report["e_max_syst_before"] > 0.5  # metres, for this robot over 4 m
    assert report["e_max_syst_after"] < 1e-8
    # the YAML is a drive: section the loader takes, and builds the true robot
    drive = yaml.safe_load(out_yaml.read_text())["drive"]
    model = load_config_text(yaml.safe_dump({"drive": drive})).drive.model
    assert [w.radius for w in model.wheels] == pytest.approx([TRUTH[0], TRUTH[1]], rel=1e-8)
    assert model.wheels[0].l * 2 == pytest.approx(TRUTH[2], rel=1e-8)


def test_cli_skid_steer_corrects_both_wheels_of_a_side(capsys):
    code, out, err = run(capsys, "-c", str(ROOT / "config" / "skid_steer.yaml"), "--side", "4",
                         "--cw=-0.2,-0.1", "--ccw=0.05,0.3")
    assert code == 0, err
    r = json.loads(out)["corrected"]["radius"]
    assert r["front_left"] == pytest.approx(r["rear_left"]) and r["front_right"] == pytest.approx(r["rear_right"])
    assert r["front_left"] != pytest.approx(r["front_right"])


@pytest.mark.parametrize("argv, message", [
    (["--cw=0,0"], "give both --cw and --ccw"),
    (["--cw=0,0", "--ccw=0,0", "--with-straight"], "--with-straight drives a run"),
    (["--cw=0,0,1", "--ccw=0,0"], "expected X,Y"),
    (["--cw=nan,0", "--ccw=0,0"], "not a finite number"),
    (["--cw=0,0", "--ccw=0,0", "--side", "0"], "must be > 0"),
    (["--cw=-50,-50", "--ccw=-50,50"], "not a systematic odometry error"),
    (["-c", str(ROOT / "config" / "mecanum.yaml"), "--cw=0,0", "--ccw=0,0"], "needs a differential or skid_steer"),
])
def test_cli_errors_are_one_line_exit_2(capsys, argv, message):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert message in err and err.count("\n") == 1


def test_prompted_measurement_asks_again_after_garbage(monkeypatch, capsys):
    import io

    from amrbridge.cli.calibrate_cmd import prompt_measured

    monkeypatch.setattr("sys.stdin", io.StringIO("one,two\n0.01,-0.02\n"))
    assert prompt_measured("cw run 1/5", (0.0, 0.001, 0.0)) == (0.01, -0.02)
    err = capsys.readouterr().err
    assert "not a number" in err and err.count("measured position") == 2


def test_no_answer_on_stdin_is_a_usage_error(monkeypatch):
    import io

    from amrbridge.cli import UsageError
    from amrbridge.cli.calibrate_cmd import prompt_ready

    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    with pytest.raises(UsageError, match="no answer on stdin"):
        prompt_ready("cw run 1/5")


# ---------------------------------------------------------------------------------------------- guided, abuse
class FakeSession:
    """Just enough of a Declared Zenoh session: publishers record, subscribers keep their callback."""

    def __init__(self):
        self.session = self
        self.sent: list[dict] = []
        self.subscribers = {}

    def keep(self, entity):
        return entity

    def declare_publisher(self, key, **kw):
        outer = self

        class Pub:
            def put(self, payload):
                outer.sent.append(json.loads(payload))

        return Pub()

    def declare_subscriber(self, key, cb):
        self.subscribers[key] = cb
        return object()


async def test_a_stale_pose_stream_stops_the_robot():
    import asyncio

    from amrbridge.cli.calibrate_cmd import RobotLink
    from amrbridge.errors import LinkError

    fake = FakeSession()
    robot = RobotLink(fake, "amr/r1", asyncio.get_running_loop())
    robot.on_pose(b'{"x":0,"y":0,"theta":0,"vx":0,"vy":0,"wz":0}', "application/json", False)
    with pytest.raises(LinkError, match="no pose"):
        await robot.leg((0.0, 0.0, 0.0), 1.0, 0.5)  # the odometry never moves on: after 0.5 s it gives up
    moving = [c for c in fake.sent if c["vx"] or c["wz"]]
    assert moving and fake.sent[-3:] == [{"vx": 0.0, "vy": 0.0, "wz": 0.0}] * 3


async def test_garbage_poses_do_not_count_as_fresh():
    import asyncio

    from amrbridge.cli.calibrate_cmd import RobotLink

    robot = RobotLink(FakeSession(), "amr/r1", asyncio.get_running_loop())
    for data in (b"not json", b'{"x": 1}', b'{"x":NaN,"y":0,"theta":0,"vx":0,"vy":0,"wz":0}', b"[]"):
        robot.on_pose(data, "application/json", False)
    assert robot.pose == (0.0, 0.0, 0.0) and not robot.has_pose
