"""Issue 10's measured cases, one named test each (item 6, the slip ``stop`` latch, is tested with the bridge
core). Expected values come from geometry or the seed's closed forms, worked out in the comments."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from amrbridge.can.protocol import compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config
from amrbridge.kinematics import closed_forms as cf
from amrbridge.kinematics import drives
from amrbridge.kinematics.angles import wrap_angle
from amrbridge.kinematics.model import Coupling, DriveModel, SteeringGroup
from amrbridge.kinematics.wheels import Wheel, WheelType
from amrbridge.safety import CommandGate, Limits, Safety
from amrbridge.safety.config import SteeringLimits
from amrbridge.sim.plant import Plant, PlantParams
from tests.helpers import without_limits

CONFIG = Path(__file__).resolve().parents[1] / "config"
DT = 0.02
R = 0.1  # CROMSCI wheel radius of drives.steered(0.1, 0.4)


def cromsci_gate(lo=None, hi=None, rate=None, start=0.0):
    g = CommandGate(drives.steered(R, 0.4), Limits(steering=SteeringLimits(min_angle=lo, max_angle=hi,
                                                                           max_rate=rate)), Safety())
    g.headings = np.full(3, start)
    return g


def ground_angles(out, needed):
    """Angle [rad] between each wheel's ground velocity (speed·r along its heading) and the one it needs."""
    res = []
    for speed, h in zip(out.wheel_speeds, out.steering, strict=True):
        u = speed * R * np.array([math.cos(h), math.sin(h)])
        res.append(None if np.hypot(*u) < 1e-12 else math.acos(np.clip(u @ needed / (np.hypot(*u) * np.hypot(
            *needed)), -1.0, 1.0)))
    return res


@pytest.mark.parametrize(("lo", "hi", "start", "vx", "vy"), [
    (-2.5, 2.5, 2.3, 0.5 * math.cos(2.8), 0.5 * math.sin(2.8)),  # heading 2.8 outside: its flip −0.342
    (-2.5, 0.5, 0.0, 0.27, 0.42),  # heading atan2(0.42, 0.27) = 0.999 outside: its flip −2.142
])
def test_issue10_1_after_a_flip_the_ground_velocity_follows_the_command(lo, hi, start, vx, vy):
    g = cromsci_gate(lo, hi, rate=3.0, start=start)
    needed = np.array([vx, vy])  # a translation: every contact point needs the body's velocity
    flipped = wrap_angle(math.atan2(vy, vx) + math.pi)
    for k in range(120):  # 3 rad/s · 0.02 s per step: any turn of < 7.2 rad is done
        out = g.step(np.array([vx, vy, 0.0]), DT)
        assert out.refused is None
        assert np.all((lo - 1e-12 <= out.steering) & (out.steering <= hi + 1e-12))
        # never against the command: the wheels wait (speed 0) while more than 90° from where they turn to
        assert all(a is None or a < math.pi / 2 for a in ground_angles(out, needed)), k
    np.testing.assert_allclose(out.steering, flipped, atol=1e-12)
    assert all(a < math.radians(1) for a in ground_angles(out, needed))
    np.testing.assert_allclose(out.wheel_speeds, -np.hypot(vx, vy) / R, atol=1e-9)  # reversed, full speed


def test_issue10_2_rate_limit_stays_inside_the_limits_and_flips_instead_of_crossing_pi():
    # ±2.5 rad, a wheel at 2.4 asked to roll at −2.4: the short way (through ±π) leaves the limits, the
    # long way inside them is 4.8 rad; the flip 0.742 is 1.66 rad away and rolls the same line backwards
    g = cromsci_gate(-2.5, 2.5, rate=3.0, start=2.4)
    v = 0.5
    cmd = np.array([v * math.cos(-2.4), v * math.sin(-2.4), 0.0])
    seen = []
    for _ in range(60):
        out = g.step(cmd, DT)
        seen.append(out.steering.copy())
    seen = np.array(seen)
    assert seen.max() <= 2.5 and seen.min() >= -2.5  # before: 3.12 and finally 3.88 rad
    assert np.all(np.abs(np.diff(seen, axis=0)) <= 3.0 * DT + 1e-12)  # rate limited, no jump
    np.testing.assert_allclose(out.steering, -2.4 + math.pi, atol=1e-12)
    np.testing.assert_allclose(out.wheel_speeds, -v / R, atol=1e-9)


def test_issue10_2_with_only_a_rate_limit_a_wheel_turns_through_pi_and_every_heading_encodes():
    # no angle limits: from 3.0 to −3.0 the short way is +0.283 rad through ±π. Each commanded heading is
    # wrapped to (−π, π] (before: 3.15 rad, which SteerAngleCmd ≤ 3.1416 refuses, and zero from then on)
    cfg = load_config(CONFIG / "steered.yaml")
    protocol = compile_protocol(cfg.protocol)
    g = CommandGate(cfg.drive.model, Limits(steering=SteeringLimits(max_rate=3.0)), Safety())
    g.headings = np.full(3, 3.0)
    v = 0.5
    cmd = np.array([v * math.cos(-3.0), v * math.sin(-3.0), 0.0])
    seen = []
    for _ in range(10):
        out = g.step(cmd, DT)
        seen.append(float(out.steering[0]))
        for i in range(3):
            (frame,) = protocol.encode_setpoint(i, float(out.wheel_speeds[i]), float(out.steering[i]))
            _, _, heading = protocol.decode_setpoint(frame)
            assert abs(wrap_angle(heading - out.steering[i])) < 1e-4  # what the drive reads back
    assert all(-math.pi < h <= math.pi for h in seen)
    assert seen[0] == pytest.approx(3.06) and seen[2] == pytest.approx(3.18 - 2 * math.pi)  # crossed ±π
    assert seen[-1] == pytest.approx(-3.0)
    np.testing.assert_allclose(out.wheel_speeds, v / R, atol=1e-9)  # forward along −3.0, not flipped


def test_issue10_3_kinematics_inverse_without_steering_gives_headings_in_half_circle(tmp_path, capsys):
    # a bicycle as generic steerable wheels with beta 0 (heading ∓π/2 as configured): front (1.2, 0),
    # rear (−1.6, 0), r 0.3; the twist of front steering 0.1 rad, rear 0, from the seed's closed form
    cfg = tmp_path / "bike.yaml"
    cfg.write_text("drive:\n  type: generic\n  wheels:\n"
                   "    - {name: front, type: steerable, alpha: 0.0, l: 1.2, radius: 0.3, beta: 0.0}\n"
                   f"    - {{name: rear, type: steerable, alpha: {math.pi!r}, l: 1.6, radius: 0.3, beta: 0.0}}\n")
    for v in (1.0, -1.0):
        sol = cf.bicycle(0.1, 0.0, 1.2, 1.6, v)
        code = main(["kinematics", "--config", str(cfg), "inverse", f"--vx={sol['vx']!r}", f"--vy={sol['vy']!r}",
                     f"--wz={sol['wz']!r}"])
        out = json.loads(capsys.readouterr().out)
        assert code == 0
        assert out["steering"] == pytest.approx([0.1, 0.0], abs=1e-9)  # before: [−3.04, 0.0]
        assert out["wheel_speeds"] == pytest.approx([sol["v_front"] / 0.3, sol["v_rear"] / 0.3], abs=1e-9)
        assert out["unreachable"] == []


def _pair(*points):
    """Steerable wheels at the given points, heading 0, in one parallel group."""
    wheels = tuple(Wheel(f"w{k}", WheelType.STEERABLE, alpha=math.atan2(y, x), l=math.hypot(x, y), radius=0.1,
                         beta=math.pi / 2 - math.atan2(y, x)) for k, (x, y) in enumerate(points))
    return DriveModel(wheels=wheels, groups=(SteeringGroup(Coupling.PARALLEL, tuple(w.name for w in wheels)),))


@pytest.mark.parametrize("points, icr", [
    (((0.0, 0.2), (0.0, -0.2)), (0.0, 0.5)),  # outside the pair
    (((0.0, 0.2), (0.0, -0.2)), (0.0, 0.0)),  # between them: one rolls forward, one back
    (((0.3, 0.1), (0.3, -0.4), (0.3, -0.7)), (0.3, 1.2)),  # three on the line x = 0.3, not through P
])
def test_issue10_4_a_parallel_group_on_one_line_may_rotate_about_a_point_of_that_line(points, icr):
    model = _pair(*points)
    wz = 0.8
    # rotation about c: v(p) = wz·(−(p_y − c_y), p_x − c_x) for every point p, so v(P) = wz·(c_y, −c_x)
    twist = np.array([wz * icr[1], -wz * icr[0], wz])
    assert model.infeasibility(twist) == pytest.approx(0.0, abs=1e-12)  # before: 0.8 (rad/s of "no rotation")
    inv = model.inverse(twist, steering=np.zeros(len(points)))
    # each contact moves normal to the line, i.e. along ±x: every wheel at heading 0, speeds ± |v|/r
    np.testing.assert_allclose(inv.steering, 0.0, atol=1e-12)
    for (_, y), s in zip(points, inv.wheel_speeds, strict=True):
        assert s == pytest.approx(-wz * (y - icr[1]) / 0.1)
    fk = model.forward(inv.wheel_speeds, inv.steering)
    np.testing.assert_allclose(fk.twist, twist, atol=1e-9)
    # rotation about a point off the line is not possible, translation in any direction is
    off = np.array([wz * icr[1], -wz * (icr[0] + 0.5), wz])
    assert model.infeasibility(off) > 0.1
    assert model.infeasibility([0.3, -0.4, 0.0]) == 0.0
    d = model.degrees()  # at the common heading normal to the line the sliding rows coincide: f_m = 2
    assert (d.mobility, d.steerability, d.maneuverability) == (2, 1, 3)


def test_issue10_4_a_parallel_group_not_on_one_line_still_cannot_rotate():
    syn = drives.synchro(0.1, 0.3, 3)
    assert syn.infeasibility([0.1, 0.0, 0.5]) == pytest.approx(0.5)
    np.testing.assert_allclose(syn.project_feasible([0.1, 0.05, 0.5]), [0.1, 0.05, 0.0], atol=1e-12)
    d = syn.degrees()
    assert (d.mobility, d.steerability, d.maneuverability) == (1, 1, 2)


def test_issue10_5_rank_deficient_forward_kinematics_is_unit_independent():
    # differential, r·ψ̇_right = 1 m/s, left wheel weighted 0, d = 0.25 m: only vx + d·wz = 1 and vy = 0
    # are known. Least-norm in (vx, vy, L·wz) with L = d: vx = d·wz = 0.5 → (0.5, 0, 2.0), in m and in mm
    # (before: (0.94, 0, 0.24) in m, (0, 0, 4.0) in mm) — the robot pivoting about the unseen wheel.
    in_m = drives.differential(0.1, 0.5).forward([0.0, 10.0], weights=[0.0, 1.0])
    in_mm = drives.differential(100.0, 500.0).forward([0.0, 10.0], weights=[0.0, 1.0])
    np.testing.assert_allclose(in_m.twist, [0.5, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(in_mm.twist, [500.0, 0.0, 2.0], atol=1e-9)
    assert in_m.rank == in_mm.rank == 2


def test_issue10_7_a_kinematics_bug_in_drive_model_forward_shows_against_the_truth(monkeypatch):
    # A forward kinematics that turns 5 % too fast: the simulator's truth does not use it, so odometry
    # from the encoders (what the bridge computes) now disagrees with the truth, as an e2e test must see.
    model = drives.differential(0.1, 0.5)
    real = DriveModel.forward

    def buggy(self, *a, **k):
        fk = real(self, *a, **k)
        return type(fk)(fk.twist * np.array([1.0, 1.0, 1.05]), fk.residual, fk.wheel_residuals, fk.rank)

    monkeypatch.setattr(DriveModel, "forward", buggy)
    plant = Plant(model, PlantParams(time_constant=0.0, max_acceleration=math.inf, setpoint_timeout=math.inf,
                                     start_enabled=True))
    speeds = cf.differential_inverse(0.4, 0.8, 0.1, 0.25)
    for _ in range(10):
        for i, s in enumerate(speeds):
            plant.command(i, s)
        plant.step(0.01)
    assert plant.truth_twist.wz == pytest.approx(0.8, abs=1e-12)  # the closed form
    odometry = model.forward([plant.encoder(i)[1] for i in range(2)]).twist
    assert odometry[2] == pytest.approx(0.84) and abs(odometry[2] - plant.truth_twist.wz) > 0.03


def test_issue10_3_kinematics_inverse_uses_the_current_headings_and_the_configured_limits(tmp_path, capsys):
    def inverse(limits, *argv):
        cfg = tmp_path / "cromsci.yaml"
        cfg.write_text(without_limits(CONFIG / "steered.yaml") + f"limits: {{steering: {limits}}}\n")
        code = main(["kinematics", "--config", str(cfg), "inverse", *argv])
        out, err = capsys.readouterr()
        return code, (json.loads(out) if code == 0 else err)

    # straight ahead (heading 0) from wheels at 3.0: the flip π is 0.14 away, 0 is 3.0 away → π, rolling back
    _, out = inverse("{}", "--vx", "0.3", "--steering=3.0,3.0,3.0")
    assert out["steering"] == pytest.approx([math.pi] * 3) and out["wheel_speeds"] == pytest.approx([-3.0] * 3)
    # sideways right (heading −π/2) with limits [−0.5, 3.1]: only its flip π/2 fits
    _, out = inverse("{min_angle: -0.5, max_angle: 3.1}", "--vy=-0.3")
    assert out["steering"] == pytest.approx([math.pi / 2] * 3) and out["unreachable"] == []
    assert out["wheel_speeds"] == pytest.approx([-3.0] * 3)
    # straight ahead with limits [0.2, 0.4]: neither 0 nor π fits, every wheel is named
    _, out = inverse("{min_angle: 0.2, max_angle: 0.4}", "--vx", "0.3")
    assert out["unreachable"] == ["w1", "w2", "w3"]
    code, err = inverse("{}", "--vx", "0.3", "--steering=0,0")
    assert code == 2 and "expected 3 values" in err
