"""The simulator's plant: wheel dynamics, steering, firmware rules and ground truth (pure, explicit dt)."""

import math
from pathlib import Path

import numpy as np
import pytest

from amrbridge.can.protocol import FeedbackStatus
from amrbridge.config import load_config
from amrbridge.kinematics import closed_forms as cf
from amrbridge.kinematics import drives
from amrbridge.kinematics.model import DriveModel
from amrbridge.odometry import Integration, Pose2D, Twist2D, integrate
from amrbridge.sim.plant import DriveState, EstopRelease, Faults, Plant, PlantParams

CONFIG = Path(__file__).resolve().parents[1] / "config"
INSTANT = PlantParams(time_constant=0.0, max_acceleration=math.inf, max_steering_rate=math.inf,
                      setpoint_timeout=math.inf, start_enabled=True)


def model(name: str):
    return load_config(CONFIG / f"{name}.yaml").drive.model


@pytest.fixture(scope="module")
def diff():
    return model("differential")  # r = 0.1 m, wheel separation 2d = 0.5 m


def run(plant: Plant, seconds: float, dt: float, speeds=None) -> None:
    """Step ``seconds`` in steps of ``dt``, re-sending ``speeds`` every step (a host at the step rate)."""
    for _ in range(round(seconds / dt)):
        if speeds is not None:
            for i, s in enumerate(speeds):
                plant.command(i, s)
        plant.step(dt)


def pose_close(a: Pose2D, b: Pose2D, tol: float = 1e-9) -> bool:
    return abs(a.x - b.x) < tol and abs(a.y - b.y) < tol and abs(math.remainder(a.theta - b.theta, math.tau)) < tol


# ---------------------------------------------------------------------------------------------- wheel dynamics
@pytest.mark.parametrize("dt", [0.003, 0.01, 0.05])
def test_first_order_lag_is_exact_at_any_step(diff, dt):
    # u = 10 rad/s, τ = 0.1 s, no acceleration limit: ψ̇(t) = u(1 − e^(−t/τ)), ψ(t) = u(t − τ(1 − e^(−t/τ)))
    plant = Plant(diff, PlantParams(time_constant=0.1, max_acceleration=math.inf, setpoint_timeout=math.inf,
                                    start_enabled=True))
    run(plant, 0.3, dt, speeds=[10.0, 10.0])
    e = math.exp(-0.3 / 0.1)
    assert plant.speeds[0] == pytest.approx(10.0 * (1 - e), abs=1e-9)
    assert plant.angles[0] == pytest.approx(10.0 * (0.3 - 0.1 * (1 - e)), abs=1e-9)


def test_acceleration_limit_ramps_then_holds(diff):
    # τ = 0, a = 20 rad/s², u = 10 rad/s: ψ̇ = 20 t until t_r = 0.5 s, then 10.
    # ψ(0.3) = ½·20·0.3² = 0.9; ψ(0.99) = ½·20·0.5² + 10·(0.99 − 0.5) = 2.5 + 4.9 = 7.4
    # dt = 0.03 does not divide 0.5: the step that reaches u mid-step must be integrated exactly too.
    plant = Plant(diff, PlantParams(time_constant=0.0, max_acceleration=20.0, setpoint_timeout=math.inf,
                                    start_enabled=True))
    run(plant, 0.3, 0.03, speeds=[10.0, 10.0])
    assert plant.speeds[0] == pytest.approx(6.0, abs=1e-9)
    assert plant.angles[0] == pytest.approx(0.9, abs=1e-9)
    run(plant, 0.69, 0.03, speeds=[10.0, 10.0])
    assert plant.speeds[0] == pytest.approx(10.0, abs=1e-12)
    assert plant.angles[0] == pytest.approx(7.4, abs=1e-9)
    # braking obeys the same limit: 0.2 s at −20 rad/s² from 10 → 6
    run(plant, 0.21, 0.03, speeds=[0.0, 0.0])
    assert plant.speeds[0] == pytest.approx(10.0 - 20.0 * 0.21, abs=1e-9)


def test_lag_with_acceleration_limit_never_exceeds_the_limit(diff):
    plant = Plant(diff, PlantParams(time_constant=0.05, max_acceleration=20.0, setpoint_timeout=math.inf,
                                    start_enabled=True))
    previous = 0.0
    for _ in range(300):
        plant.command(0, 10.0)
        plant.step(0.01)
        assert plant.speeds[0] - previous <= 20.0 * 0.01 + 1e-12
        previous = plant.speeds[0]
    assert plant.speeds[0] == pytest.approx(10.0, abs=1e-6)


def test_steering_follows_under_its_rate_limit_the_short_way():
    steered = model("steered")
    plant = Plant(steered, PlantParams(max_steering_rate=4.0, setpoint_timeout=math.inf, start_enabled=True))
    h0 = plant.headings[0]
    plant.command(0, 0.0, h0 + 1.0)
    run(plant, 0.1, 0.01)
    assert plant.headings[0] == pytest.approx(h0 + 0.4, abs=1e-9)  # 4 rad/s · 0.1 s
    assert plant.steering(0)[1] == pytest.approx(4.0)
    run(plant, 0.2, 0.01)
    assert plant.headings[0] == pytest.approx(h0 + 1.0, abs=1e-9)  # arrived after 0.25 s, then holds
    assert plant.steering(0)[1] == 0.0
    # from 3.0 to −3.0 rad the short way is +0.283 rad across ±π, not −6 rad through 0
    plant.command(0, 0.0, 3.0)
    run(plant, 2.0, 0.01)
    plant.command(0, 0.0, -3.0)
    seen = []
    for _ in range(10):
        plant.step(0.01)
        seen.append(plant.headings[0])
    assert all(abs(h) > 2.9 for h in seen)
    assert plant.headings[0] == pytest.approx(-3.0, abs=1e-9)


# ---------------------------------------------------------------------------------------------- firmware rules
def test_setpoint_timeout_stops_the_wheel_until_setpoints_return(diff):
    plant = Plant(diff, PlantParams(time_constant=0.0, max_acceleration=math.inf, setpoint_timeout=0.05,
                                    start_enabled=True))
    plant.command(0, 5.0)
    run(plant, 0.04, 0.02)  # setpoint 0.04 s old: still driving
    assert plant.state(0) is DriveState.ENABLED
    assert plant.speeds[0] == 5.0
    plant.step(0.02)  # 0.06 s > 0.05 s: stop
    assert plant.state(0) is DriveState.TIMEOUT
    assert plant.speeds[0] == 0.0
    assert plant.commanded_speeds[0] == 5.0  # the command is kept, only the target is 0
    plant.command(0, 5.0)
    plant.step(0.02)
    assert plant.state(0) is DriveState.ENABLED and plant.speeds[0] == 5.0


def test_host_heartbeat_watchdog(diff):
    plant = Plant(diff, PlantParams(time_constant=0.0, max_acceleration=math.inf, setpoint_timeout=0.05,
                                    host_timeout=0.5))
    run(plant, 0.1, 0.01, speeds=[3.0, 3.0])
    assert plant.state(0) is DriveState.DISABLED  # never enabled
    for i in range(2):
        plant.command(i, 3.0, enabled=True)
    plant.step(0.01)
    assert plant.state(0) is DriveState.TIMEOUT and plant.speeds[0] == 0.0  # no host heartbeat yet
    plant.host_heartbeat(True)
    run(plant, 0.1, 0.01, speeds=[3.0, 3.0])
    assert plant.state(0) is DriveState.ENABLED and plant.speeds[0] == 3.0
    run(plant, 0.45, 0.01, speeds=[3.0, 3.0])  # heartbeat 0.55 s old
    assert plant.state(0) is DriveState.TIMEOUT
    plant.host_heartbeat(False)  # STANDBY: not OPERATIONAL
    run(plant, 0.02, 0.01, speeds=[3.0, 3.0])
    assert plant.state(0) is DriveState.TIMEOUT
    plant.command(0, 3.0, enabled=False)  # ControlMode DISABLED
    assert plant.state(0) is DriveState.DISABLED


def test_estop_released_by_host_heartbeat_after_the_estop_frames_stop(diff):
    params = PlantParams(time_constant=0.0, max_acceleration=math.inf, setpoint_timeout=0.05, host_timeout=0.5,
                         estop_release=EstopRelease.HOST_HEARTBEAT, estop_quiet=0.05)
    plant = Plant(diff, params)
    plant.host_heartbeat(True)
    run(plant, 0.05, 0.01, speeds=[3.0, 3.0])
    for i in range(2):
        plant.command(i, 3.0, enabled=True)
    plant.step(0.01)
    plant.estop()
    plant.host_heartbeat(True)  # right after the e-stop frame: not released
    run(plant, 0.03, 0.01, speeds=[3.0, 3.0])
    assert plant.state(0) is DriveState.ESTOP and plant.speeds == (0.0, 0.0)
    plant.host_heartbeat(True)  # 0.03 s after the last e-stop frame: still latched
    plant.step(0.01)
    assert plant.state(1) is DriveState.ESTOP
    run(plant, 0.03, 0.01, speeds=[3.0, 3.0])
    plant.host_heartbeat(True)  # quiet for 0.06 s ≥ 0.05 s: released
    plant.step(0.01)
    assert plant.state(0) is DriveState.ENABLED and plant.speeds == (3.0, 3.0)


def test_estop_released_by_enable_starts_from_zero(diff):
    plant = Plant(diff, PlantParams(time_constant=0.0, max_acceleration=math.inf, estop_release=EstopRelease.ENABLE))
    plant.enable(0, True)
    plant.command(0, 3.0)
    plant.step(0.01)
    assert plant.speeds[0] == 3.0
    plant.estop([0])
    assert plant.state(1) is DriveState.DISABLED  # only wheel 0 was e-stopped (and 1 never enabled)
    plant.command(0, 3.0)
    plant.step(0.01)
    assert plant.state(0) is DriveState.ESTOP and plant.speeds[0] == 0.0
    plant.enable(0, True)  # the ODrive is re-armed at target 0, not at the stale setpoint
    plant.step(0.01)
    assert plant.state(0) is DriveState.ENABLED and plant.speeds[0] == 0.0
    plant.command(0, 2.0)
    plant.step(0.01)
    assert plant.speeds[0] == 2.0


def test_estop_released_by_the_next_setpoint(diff):
    plant = Plant(diff, PlantParams(time_constant=0.0, max_acceleration=math.inf, start_enabled=True,
                                    estop_release=EstopRelease.SETPOINT))
    plant.command(0, 3.0)
    plant.estop([0])
    plant.step(0.01)
    assert plant.state(0) is DriveState.ESTOP and plant.speeds[0] == 0.0
    plant.command(0, 3.0)  # VESC: the last command wins
    plant.step(0.01)
    assert plant.speeds[0] == 3.0


def test_params_are_validated():
    with pytest.raises(ValueError, match="time_constant"):
        PlantParams(time_constant=-0.1)
    with pytest.raises(ValueError, match="max_acceleration"):
        PlantParams(max_acceleration=math.nan)
    with pytest.raises(ValueError, match="slip_scale"):
        Faults(slip_scale=-1.0)
    with pytest.raises(ValueError, match="lock_wheel"):
        Plant(model("differential"), faults=Faults(lock_wheel=5))
    with pytest.raises(ValueError, match="dt"):
        Plant(model("differential")).step(0.0)


# ---------------------------------------------------------------------------------------------- ground truth
TWISTS = {
    "differential": [(0.5, 0.0, 0.0), (0.4, 0.0, 0.8), (0.0, 0.0, -1.0)],
    "mecanum": [(0.5, 0.0, 0.0), (0.3, 0.0, 0.6), (0.2, 0.3, 0.5), (0.0, -0.4, 0.0)],
    "steered": [(0.5, 0.0, 0.0), (0.3, 0.0, 0.6), (0.2, 0.3, -0.4)],
    "ackermann": [(0.6, 0.0, 0.3)],
}


@pytest.mark.parametrize(("drive", "twist"), [(d, t) for d, ts in TWISTS.items() for t in ts])
def test_truth_of_a_held_twist_is_the_integrated_twist(drive, twist):
    # instant wheels: after IK of ξ held for T, the truth is exp(T·ξ), the exact SE(2) step
    m = model(drive)
    plant = Plant(m, INSTANT)
    inv = m.inverse(np.array(twist))
    k = 0
    for i, w in enumerate(m.wheels):  # steer first, standing still, as a bridge would
        if w.type.value == "steerable":
            plant.command(i, 0.0, float(inv.steering[k]))
            k += 1
    plant.step(0.01)
    assert plant.truth_pose == Pose2D()
    run(plant, 2.0, 0.01, speeds=[float(s) for s in inv.wheel_speeds])
    expected = integrate(Pose2D(), Twist2D(*twist), 2.0, Integration.EXACT)
    assert pose_close(plant.truth_pose, expected, 1e-9)
    assert (plant.truth_twist.vx, plant.truth_twist.vy, plant.truth_twist.wz) == pytest.approx(twist, abs=1e-12)


def test_truth_follows_the_lagging_wheels(diff):
    # straight at u = 5 rad/s with τ = 0.1 s: x(T) = r·ψ(T) = 0.1·5·(T − τ(1 − e^(−T/τ)))
    plant = Plant(diff, PlantParams(time_constant=0.1, max_acceleration=math.inf, setpoint_timeout=math.inf,
                                    start_enabled=True))
    run(plant, 1.0, 0.01, speeds=[5.0, 5.0])
    assert plant.truth_pose.x == pytest.approx(0.5 * (1.0 - 0.1 * (1 - math.exp(-10))), abs=1e-9)
    assert plant.truth_pose.y == pytest.approx(0.0, abs=1e-12)


def straight(plant: Plant) -> Plant:
    run(plant, 1.0, 0.01, speeds=[5.0] * plant.model.n_wheels)
    return plant


def test_slip_changes_the_truth_not_the_encoders(diff):
    clean = straight(Plant(diff, INSTANT))
    slip = straight(Plant(diff, INSTANT, Faults(slip_wheel=0, slip_scale=0.5)))
    assert [slip.encoder(i) for i in range(2)] == [clean.encoder(i) for i in range(2)]
    assert pose_close(clean.truth_pose, Pose2D(0.5, 0.0, 0.0))
    # left ground speed r·2.5 = 0.25 m/s, right 0.5 m/s: vx = 0.375 m/s, wz = (0.5 − 0.25)/0.5 = 0.5 rad/s
    assert pose_close(slip.truth_pose, integrate(Pose2D(), Twist2D(0.375, 0.0, 0.5), 1.0), 1e-9)


def test_a_locked_wheel_holds_its_contact_and_the_robot_pivots_about_it(diff):
    clean = straight(Plant(diff, INSTANT))
    locked = straight(Plant(diff, INSTANT, Faults(lock_wheel=0)))
    assert locked.encoder(0) == (0.0, 0.0)  # the locked wheel's encoder does not turn
    assert locked.encoder(1) == clean.encoder(1)
    assert locked.status(0) & FeedbackStatus.OVERCURRENT  # asked to turn, it sits in its current limit
    assert not clean.status(0) & FeedbackStatus.OVERCURRENT
    # the left contact stands still, the right one moves at r·ψ̇ = 0.5 m/s, 2d = 0.5 m away: the robot pivots
    # about the left wheel at wz = 0.5 / 0.5 = 1 rad/s, and P (d = 0.25 m from the pivot) moves at 0.25 m/s
    twist = Twist2D(0.25, 0.0, 1.0)
    assert pose_close(locked.truth_pose, integrate(Pose2D(), twist, 1.0), 1e-9)


def test_slip_on_a_redundant_drive_gives_the_compromise_motion():
    mec = model("mecanum")
    clean = straight(Plant(mec, INSTANT))
    slip = straight(Plant(mec, INSTANT, Faults(slip_wheel=0, slip_scale=0.0)))  # front left spins in place
    assert [slip.encoder(i) for i in range(4)] == [clean.encoder(i) for i in range(4)]
    assert 0.0 < slip.truth_pose.x < clean.truth_pose.x  # slower, and off the straight line
    assert not pose_close(slip.truth_pose, Pose2D(clean.truth_pose.x, 0.0, 0.0), 1e-3)


def test_stuck_encoder_freezes_the_reading_only(diff):
    clean = straight(Plant(diff, INSTANT))
    stuck = straight(Plant(diff, INSTANT, Faults(stuck_encoder=1), initial_angles=[0.0, 7.0]))
    assert stuck.encoder(1) == (7.0, 0.0)  # frozen at its power-up angle, velocity reads 0
    assert stuck.angles[1] == pytest.approx(7.0 + clean.angles[1])  # the wheel itself turned
    assert stuck.encoder(0) == clean.encoder(0)
    assert pose_close(stuck.truth_pose, clean.truth_pose)


def test_faults_can_change_while_running(diff):
    plant = Plant(diff, INSTANT)
    run(plant, 0.5, 0.01, speeds=[5.0, 5.0])
    angle = plant.angles[0]
    plant.faults = Faults(stuck_encoder=0)  # freezes where it is now
    run(plant, 0.5, 0.01, speeds=[5.0, 5.0])
    assert plant.encoder(0) == (angle, 0.0)
    assert [w.name for w in plant.wheels()] == ["left", "right"]
    assert plant.wheel(0).commanded_speed == 5.0 and plant.wheel(0).state is DriveState.ENABLED


# ---------------------------------------------------------------------------------------------- truth vs closed forms
# The truth comes from the contact points' motion (amrbridge/sim/ground.py), not from DriveModel.forward: here it
# is held against the seed's closed form of every drive (amrbridge/kinematics/closed_forms.py), with
# DriveModel.forward made to fail, so a bug in the bridge's kinematics cannot hide in the truth.
def _closed_form_cases():
    r = 0.1
    cases = []
    vx, wz = 0.4, 0.8
    cases.append(("differential", drives.differential(r, 0.5), cf.differential_inverse(vx, wz, r, 0.25), None,
                  (vx, 0.0, wz)))
    pl, pr = cf.differential_inverse(vx, wz, r, 0.25)  # skid steer: each side as one differential wheel
    cases.append(("skid_steer", drives.skid_steer(r, 0.5, 0.4), (pl, pl, pr, pr), None,
                  cf.differential_forward(pl, pr, r, 0.25)))
    cases.append(("mecanum", drives.mecanum(0.05, 0.5, 0.4), cf.mecanum_inverse(0.2, 0.3, 0.5, 0.05, 0.25, 0.2),
                  None, (0.2, 0.3, 0.5)))
    om = drives.omni(0.05, 0.3, 3)
    cases.append(("omni", om, [cf.omni_inverse(w.alpha, 0.3, 0.05, 0.3, -0.2, 0.7) for w in om.wheels], None,
                  (0.3, -0.2, 0.7)))
    st_ = drives.steered(r, 0.4)
    sol = [cf.steered_wheel(w.alpha, 0.4, r, 0.3, 0.2, -0.5) for w in st_.wheels]
    cases.append(("steered", st_, [p for _, p in sol], [h for h, _ in sol], (0.3, 0.2, -0.5)))
    v_f, v_l, v_r, w_t = cf.tricycle(0.3, 0.5, 0.8, 0.25)
    cases.append(("tricycle", drives.tricycle(r, 0.8, 0.5), (v_f / r, v_l / r, v_r / r), [0.3], (0.5, 0.0, w_t)))
    h_s, p_s = cf.synchro(0.3, -0.2, r)
    cases.append(("synchro", drives.synchro(r, 0.3, 3), (p_s,) * 3, [h_s] * 3, (0.3, -0.2, 0.0)))
    v_lr, v_rr, v_lf, v_rf, d_l, d_r = cf.ackermann(0.6, 0.3, 1.0, 0.7)
    cases.append(("ackermann", drives.ackermann(0.15, 1.0, 0.7),
                  tuple(v / 0.15 for v in (v_lr, v_rr, v_lf, v_rf)), [d_l, d_r], (0.6, 0.0, 0.6 * math.tan(0.3))))
    od = cf.omnidrive(1.5, 0.4, 0.5, 0.5)
    cases.append(("omnidrive", drives.omnidrive(r, 0.5), (od["v1"] / r, od["v2"] / r),
                  [od["heading1"], od["heading2"]], (od["vx"], od["vy"], od["wz"])))
    bk = cf.bicycle(0.2, -0.1, 0.6, 0.5, 0.8)
    cases.append(("bicycle", drives.bicycle(0.3, 0.6, 0.5), (bk["v_front"] / 0.3, bk["v_rear"] / 0.3), [0.2, -0.1],
                  (bk["vx"], bk["vy"], bk["wz"])))
    gen = model("generic")  # omni-steer: a steerable wheel at (0.3, 0) and two tangential Swedish 90° wheels
    twist = (0.2, -0.3, 0.6)
    h_g, p_g = cf.steered_wheel(0.0, 0.3, 0.1, *twist)
    cases.append(("generic", gen, (p_g, *(cf.omni_inverse(w.alpha, w.l, w.radius, *twist) for w in gen.wheels[1:])),
                  [h_g], twist))
    return cases


def _held_truth(m, speeds, headings) -> Twist2D:
    plant = Plant(m, INSTANT)
    k = 0
    for i, w in enumerate(m.wheels):  # steer first, standing still
        if w.type.value == "steerable":
            plant.command(i, 0.0, float(headings[k]))
            k += 1
    plant.step(0.01)
    run(plant, 0.5, 0.01, speeds=[float(s) for s in speeds])
    return plant.truth_twist


@pytest.mark.parametrize(("name", "m", "speeds", "headings", "twist"),
                         [pytest.param(*c, id=c[0]) for c in _closed_form_cases()])
def test_truth_matches_the_closed_form_without_drive_model_forward(name, m, speeds, headings, twist, monkeypatch):
    def forward(*_a, **_k):
        raise AssertionError("the simulator's truth must not use DriveModel.forward")

    monkeypatch.setattr(DriveModel, "forward", forward)
    truth = _held_truth(m, speeds, headings)
    assert (truth.vx, truth.vy, truth.wz) == pytest.approx(twist, abs=1e-9)


def test_truth_is_the_same_in_millimetres():
    # the same robot with every length × 1000 and the same wheel speeds: v × 1000, ω the same, a locked wheel too
    m_m, m_mm = drives.steered(0.1, 0.4), drives.steered(100.0, 400.0)
    sol = [cf.steered_wheel(w.alpha, 0.4, 0.1, 0.3, 0.2, -0.5) for w in m_m.wheels]
    out = []
    for m in (m_m, m_mm):
        plant = Plant(m, INSTANT, Faults(lock_wheel=1))
        for i, (h, _) in enumerate(sol):
            plant.command(i, 0.0, h)
        plant.step(0.01)
        run(plant, 0.1, 0.01, speeds=[p for _, p in sol])
        out.append(plant.truth_twist)
    assert out[0].wz != pytest.approx(-0.5, abs=1e-3)  # the locked wheel changed the motion
    assert (out[1].vx, out[1].vy, out[1].wz) == pytest.approx((1000 * out[0].vx, 1000 * out[0].vy, out[0].wz),
                                                               rel=1e-9, abs=1e-9)
