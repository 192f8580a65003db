"""calibrate fit: the Levenberg–Marquardt core on problems with a known answer, the pose residuals, the
geometry parameters per drive, and the whole fit on logs made by the simulator's plant (any drive)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from amrbridge.calibration.fit import levenberg_marquardt, pose_residuals, relative_poses
from amrbridge.calibration.geometry import Geometry
from amrbridge.can.protocol import compile_protocol
from amrbridge.cli import main
from amrbridge.config import load_config, load_config_text
from amrbridge.sim.plant import Plant, PlantParams
from tests.helpers import ROOT


# ---------------------------------------------------------------------------------------------- the solver
def test_linear_problem_gives_least_squares_and_its_textbook_covariance():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(200, 3))
    u_true = np.array([0.02, -0.01, 0.005])
    b = a @ u_true + rng.normal(scale=1e-3, size=200)
    lm = levenberg_marquardt(lambda u: a @ u - b, 3)
    u_ls, *_ = np.linalg.lstsq(a, b, rcond=None)
    assert lm.converged and lm.rank == 3 and lm.null_space.shape == (0, 3)
    assert lm.u == pytest.approx(u_ls, abs=1e-9)
    resid = a @ u_ls - b
    sigma2 = resid @ resid / (200 - 3)  # s² = RSS / (m − n), Cov = s² (AᵀA)⁻¹
    assert lm.sigma2 == pytest.approx(sigma2, rel=1e-6)
    assert lm.covariance == pytest.approx(sigma2 * np.linalg.inv(a.T @ a), rel=1e-5)
    assert np.abs(lm.u - u_true).max() < 5 * math.sqrt(np.diag(lm.covariance).max())


def test_nonlinear_problem_converges_to_the_known_minimum():
    t = np.linspace(0, 2, 50)
    y = 1.3 * np.exp(-0.7 * t)

    def fun(u):  # parameters 1·(1+u0), 1·(1+u1) → amplitude, rate
        return (1 + u[0]) * np.exp(-(1 + u[1]) * t) - y

    lm = levenberg_marquardt(fun, 2)
    assert lm.converged
    assert 1 + lm.u == pytest.approx([1.3, 0.7], abs=1e-7)


def test_unobservable_direction_is_reported_and_never_moved():
    # r depends on u0 + u1 only: the difference is not observable, the minimum-norm answer splits evenly
    x = np.linspace(-1, 1, 30)
    lm = levenberg_marquardt(lambda u: (u[0] + u[1]) * x - 0.04 * x + 0 * u[2] * x, 3)
    assert lm.rank == 1
    assert lm.u == pytest.approx([0.02, 0.02, 0.0], abs=1e-9)
    # in echelon form: u0 − u1 (the split) and u2 (no effect at all)
    assert {tuple(np.round(v, 9)) for v in lm.null_space} == {(1.0, -1.0, 0.0), (0.0, 0.0, 1.0)}


def test_too_few_residuals_is_an_error():
    with pytest.raises(ValueError, match="cannot fix"):
        levenberg_marquardt(lambda u: np.array([u[0], u[1]]), 2)


# ---------------------------------------------------------------------------------------------- residuals
def test_pose_residuals_do_not_depend_on_the_reference_frame():
    t = np.linspace(0, 10, 101)
    x, y, th = np.cos(t) + t, np.sin(t), 0.3 * t  # any motion
    # the same motion seen from a world frame rotated by 1 rad and shifted: T_w · T(t)
    c, s = math.cos(1.0), math.sin(1.0)
    ref = np.column_stack((t, 5 + c * x - s * y, -2 + s * x + c * y, th + 1.0))
    r = pose_residuals(t, x, y, th, ref[::5])
    assert np.abs(r).max() < 1e-12
    # a 1 cm shift of the reference after the anchor shows as exactly 1 cm / σ
    ref2 = ref.copy()
    ref2[5:, 1] += 0.01 * c
    ref2[5:, 2] += 0.01 * s
    r2 = pose_residuals(t, x, y, th, ref2, sigma_position=0.01).reshape(-1, 3)
    assert r2[5:, 0] == pytest.approx(-1.0) and r2[5:, 1] == pytest.approx(0.0, abs=1e-9)


def test_relative_poses_are_in_the_first_pose_frame():
    rel = relative_poses(np.array([1.0, 1.0]), np.array([2.0, 3.0]), np.array([math.pi / 2, math.pi / 2]))
    assert rel[1] == pytest.approx([1.0, 0.0, 0.0])  # 1 m "up" in the world is straight ahead


def test_reference_outside_the_log_is_refused():
    t = np.linspace(0, 1, 11)
    ref = np.column_stack((t + 100, t, t, t))
    with pytest.raises(ValueError, match="same clock"):
        pose_residuals(t, t, t, t, ref)


# ---------------------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("drive, names", [
    ("differential", ["wheel_separation", "radius[left]", "radius[right]"]),
    ("skid_steer", ["wheel_separation", "wheelbase", "radius[front_left]", "radius[rear_left]",
                    "radius[rear_right]", "radius[front_right]"]),
    ("mecanum", ["wheelbase", "track_width", "radius[front_left]", "radius[rear_left]", "radius[rear_right]",
                 "radius[front_right]"]),
    ("omni", ["wheel_distance", "radius[w1]", "radius[w2]", "radius[w3]"]),
])
def test_geometry_parameters_follow_the_drive_type(drive, names):
    cfg = load_config(ROOT / "config" / f"{drive}.yaml")
    g = Geometry(cfg)
    assert list(g.names) == names
    # the model for new values is what the loader builds from the YAML with those values
    values = [v * (1.01 + 0.001 * i) for i, v in enumerate(g.values)]
    model = g.build(values)
    for p, v in zip(g.parameters, values, strict=True):
        if p.wheel is not None:
            assert next(w for w in model.wheels if w.name == p.wheel).radius == pytest.approx(v)
        else:
            assert g.drive_section(values)[p.key] == v


def test_generic_drive_fits_radius_and_mount_distance():
    g = Geometry(load_config(ROOT / "config" / "generic.yaml"))
    assert any(n.startswith("l[") for n in g.names) and any(n.startswith("radius[") for n in g.names)
    values = [v * 1.02 for v in g.values]
    model = g.build(values)
    for p, v in zip(g.parameters, values, strict=True):
        w = next(w for w in model.wheels if w.name == p.wheel)
        assert getattr(w, p.key) == pytest.approx(v)


def test_existing_wheel_overrides_are_kept():
    cfg = load_config_text("drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5, "
                           "wheels: [{name: right, radius: 0.102}]}")
    g = Geometry(cfg)
    assert g.values == (0.5, 0.1, 0.102)
    section = g.drive_section([0.5, 0.099, 0.103])
    assert section["wheels"] == [{"name": "right", "radius": 0.103}, {"name": "left", "radius": 0.099}]


# ---------------------------------------------------------------------------------------------- plant logs
PLAN = [((0.5, 0.0, 0.0), 3.0), ((0.0, 0.0, 1.2), 2.0), ((0.4, 0.0, 0.6), 3.0), ((0.4, 0.0, -0.8), 3.0),
        ((0.3, 0.2, 0.0), 2.0), ((0.0, 0.0, -1.0), 1.5)]


def plant_log(cfg, truth_model, tmp_path, dt=0.01):
    """A candump log and truth CSV from the simulator's plant with the true geometry, driven by the wheel
    speeds the configured model asks for (what the bridge sends): no bus, no clock, exact stamps."""
    import can

    proto = compile_protocol(cfg.protocol)
    model = cfg.drive.model
    plant = Plant(truth_model, PlantParams(time_constant=0.03, max_acceleration=30.0, setpoint_timeout=math.inf,
                                           start_enabled=True))
    log, truth = tmp_path / "run.log", tmp_path / "truth.csv"
    counters = [0] * model.n_wheels
    t = 1_700_000_000.0
    rows = [(t, 0.0, 0.0, 0.0)]
    writer = can.Logger(log)
    try:
        for twist, seconds in PLAN:
            if model.infeasibility(twist) > 1e-9:
                twist = (twist[0], 0.0, twist[2])
            speeds = model.inverse(twist).wheel_speeds
            for i, s in enumerate(speeds):
                plant.command(i, float(s))
            for _ in range(int(round(seconds / dt))):
                plant.step(dt)
                t += dt
                for i in range(model.n_wheels):
                    pos, vel = plant.encoder(i)
                    for m in proto.encode_feedback(i, pos, vel, status=plant.status(i), counter=counters[i],
                                                   timestamp=t):
                        writer(m)
                    counters[i] += 1
                p = plant.truth_pose
                rows.append((t, p.x, p.y, p.theta))
    finally:
        writer.stop()
    truth.write_text("t,x,y,theta\n" + "".join(f"{r[0]:.6f},{r[1]:.12g},{r[2]:.12g},{r[3]:.12g}\n"
                                               for r in rows[::3]))
    return log, truth


def fit(capsys, *argv):
    code = main(["calibrate", "fit", *argv])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def test_fit_recovers_a_differential_drive(capsys, tmp_path):
    cfg = load_config()  # r = 0.1, b = 0.5
    truth = load_config_text("drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.51, "
                             "wheels: [{name: left, radius: 0.101}]}").drive.model
    log, csv = plant_log(cfg, truth, tmp_path)
    out_yaml = tmp_path / "fit.yaml"
    r = fit(capsys, "--log", str(log), "--truth", str(csv), "--yaml", str(out_yaml))
    p = r["parameters"]
    assert p["radius[left]"]["fitted"] == pytest.approx(0.101, rel=1e-4)
    assert p["radius[right]"]["fitted"] == pytest.approx(0.100, rel=1e-4)
    assert p["wheel_separation"]["fitted"] == pytest.approx(0.51, rel=1e-4)
    assert r["converged"] and r["unobservable"] == []
    assert r["rms_position"] < 1e-3 < r["initial_rms_position"]
    assert all(0 < v["std"] < 1e-3 for v in p.values())
    assert "wheel_separation: 0.51" in out_yaml.read_text()


def test_fit_skid_steer_reports_what_it_cannot_see(capsys, tmp_path):
    cfg = load_config(ROOT / "config" / "skid_steer.yaml")  # r = 0.12, b = 0.55, wheelbase 0.45
    truth = load_config_text("drive: {type: skid_steer, wheel_radius: 0.12, wheel_separation: 0.56, "
                             "wheelbase: 0.45, wheels: [{name: front_left, radius: 0.1212}, "
                             "{name: rear_left, radius: 0.1212}]}").drive.model
    log, csv = plant_log(cfg, truth, tmp_path)
    r = fit(capsys, "-c", str(ROOT / "config" / "skid_steer.yaml"), "--log", str(log), "--truth", str(csv))
    p = r["parameters"]
    # the wheels of a side turn together: only their mean is seen, the split stays as configured (equal)
    assert p["radius[front_left]"]["fitted"] == pytest.approx(0.1212, rel=1e-4)
    assert p["radius[rear_left]"]["fitted"] == pytest.approx(0.1212, rel=1e-4)
    assert p["radius[front_right]"]["fitted"] == pytest.approx(0.12, rel=1e-4)
    assert p["wheel_separation"]["fitted"] == pytest.approx(0.56, rel=1e-4)
    assert p["wheelbase"]["observable"] is False and p["wheelbase"]["fitted"] == pytest.approx(0.45, abs=1e-9)
    assert not p["radius[front_left]"]["observable"]
    assert sorted(r["unobservable"], key=str) == sorted([
        {"wheelbase": 1.0}, {"radius[front_left]": 1.0, "radius[rear_left]": -1.0},
        {"radius[rear_right]": 1.0, "radius[front_right]": -1.0}], key=str)


def test_fit_mecanum_with_a_parameter_subset(capsys, tmp_path):
    path = ROOT / "config" / "mecanum.yaml"
    cfg = load_config(path)
    truth = load_config_text("drive: {type: mecanum, wheel_radius: 0.0768, wheelbase: 0.5, track_width: 0.51}")
    log, csv = plant_log(cfg, truth.drive.model, tmp_path)
    names = "radius[front_left],radius[rear_left],radius[rear_right],radius[front_right],track_width"
    r = fit(capsys, "-c", str(path), "--log", str(log), "--truth", str(csv), "--params", names)
    p = r["parameters"]
    assert set(p) == set(names.split(","))
    for w in ("front_left", "rear_left", "rear_right", "front_right"):
        assert p[f"radius[{w}]"]["fitted"] == pytest.approx(0.0768, rel=1e-4)
    assert p["track_width"]["fitted"] == pytest.approx(0.51, rel=1e-3)


@pytest.mark.parametrize("truth_text, argv, message", [
    ("t,x,y,theta\n1,0,0,0\n2,0,0,0\n", [], "need at least 3"),
    ("t,x,y,theta\n1,0,0,0\n2,0,0\n3,0,0,0\n", [], "truth.csv:3: expected four finite numbers"),
    ("1,0,0,0\n2,0,0,nan\n3,0,0,0\n", [], "truth.csv:2: expected four finite numbers"),
    ("1,0,0,0\n0.5,0,0,0\n3,0,0,0\n", [], "truth.csv:2: time 0.5 does not increase"),
    ("1,0,0,0\n2,x,0,0\n3,0,0,0\n", [], "truth.csv:2: expected t,x,y,theta numbers"),
    ("1,0,0,0\n2,0,0,0\n3,0,0,0\n", [], "same clock"),
    ("1,0,0,0\n2,0,0,0\n3,0,0,0\n", ["--params", "wheelbase"], "unknown parameter 'wheelbase'"),
])
def test_fit_errors_name_what_and_where(capsys, tmp_path, truth_text, argv, message):
    cfg = load_config()
    log, _ = plant_log(cfg, cfg.drive.model, tmp_path)
    csv = tmp_path / "truth.csv"
    csv.write_text(truth_text)
    code = main(["calibrate", "fit", "--log", str(log), "--truth", str(csv), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1


def test_fit_unreadable_log(capsys, tmp_path):
    csv = tmp_path / "truth.csv"
    csv.write_text("1,0,0,0\n2,0,0,0\n3,0,0,0\n")
    for name, content, message in (("missing.log", None, "no such file"),
                                   ("run.xyz", "x", "cannot read the log"),
                                   ("empty.log", "", "no CAN frames")):
        path = tmp_path / name
        if content is not None:
            path.write_text(content)
        code = main(["calibrate", "fit", "--log", str(path), "--truth", str(csv)])
        err = capsys.readouterr().err
        assert code == 2 and message in err, err
