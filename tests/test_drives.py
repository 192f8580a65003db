"""Each named drive: the seed's closed form (as corrected in closed_forms.py) against the generic model,
to 1e-9 over random parameters and inputs."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from amrbridge.kinematics import closed_forms as cf
from amrbridge.kinematics import drives
from amrbridge.kinematics.angles import wrap_angle

radius = st.floats(0.03, 0.5)
length = st.floats(0.1, 2.0)
speed = st.floats(-3.0, 3.0)
rate = st.floats(-3.0, 3.0)
TOL = 1e-9
SETTINGS = settings(max_examples=150, deadline=None)


def assert_angles(actual, expected, atol=TOL):
    """Angles equal modulo 2π (π and −π are the same heading)."""
    diff = np.vectorize(wrap_angle)(np.asarray(actual, dtype=float) - np.asarray(expected, dtype=float))
    np.testing.assert_allclose(diff, 0.0, atol=atol)


@SETTINGS
@given(r=radius, sep=length, pl=rate, pr=rate)
def test_differential(r, sep, pl, pr):
    model = drives.differential(r, sep)
    np.testing.assert_allclose(model.forward([pl, pr]).twist, cf.differential_forward(pl, pr, r, sep / 2),
                               atol=TOL)
    vx, _, wz = cf.differential_forward(pl, pr, r, sep / 2)
    np.testing.assert_allclose(model.inverse([vx, 0.0, wz]).wheel_speeds,
                               cf.differential_inverse(vx, wz, r, sep / 2), atol=TOL)


@SETTINGS
@given(r=radius, base=length, track=length, vx=speed, vy=speed, wz=rate)
def test_mecanum(r, base, track, vx, vy, wz):
    model = drives.mecanum(r, base, track)
    psi = cf.mecanum_inverse(vx, vy, wz, r, base / 2, track / 2)
    np.testing.assert_allclose(model.inverse([vx, vy, wz]).wheel_speeds, psi, atol=TOL)
    np.testing.assert_allclose(model.forward(psi).twist, cf.mecanum_forward(psi, r, base / 2, track / 2),
                               atol=TOL)
    np.testing.assert_allclose(cf.mecanum_forward(psi, r, base / 2, track / 2), [vx, vy, wz], atol=TOL)
    assert abs(cf.mecanum_consistency(psi)) < 1e-9


def test_mecanum_priamos_parameters_and_seed_sign_error():
    # PRIAMOS: α = 45°, 135°, −135°, −45°; β = 45°, −45°, 225°, 135°; γ = −45°, 45°, −45°, 45°.
    model = drives.mecanum(0.1, 1.0, 1.0)
    deg = [tuple(round(math.degrees(wrap_angle(a))) for a in (w.alpha, w.beta, w.gamma))
           for w in model.wheels]
    assert deg == [(45, 45, -45), (135, -45, 45), (-135, -135, -45), (-45, 135, 45)]  # 225° ≡ −135°
    # Right wheels forward, left wheels backward must turn the robot counter-clockwise (θ̇ > 0).
    fk = model.forward([-1.0, -1.0, 1.0, 1.0]).twist
    assert fk[2] > 0 and abs(fk[0]) < 1e-12
    # The seed's θ̇ = r/(d√2)(ψ̇1 − ψ̇2 − ψ̇3 + ψ̇4) gives 0 for this motion: the slide's signs are wrong.
    p = (-1.0, -1.0, 1.0, 1.0)
    assert p[0] - p[1] - p[2] + p[3] == 0


@SETTINGS
@given(r=radius, d=length, vx=speed, vy=speed, wz=rate)
def test_steered_cromsci(r, d, vx, vy, wz):
    model = drives.steered(r, d)
    expected = [cf.steered_wheel(w.alpha, d, r, vx, vy, wz) for w in model.wheels]
    assume(all(abs(p) > 1e-6 for _, p in expected))  # a wheel at the ICR has no defined heading
    inv = model.inverse([vx, vy, wz], steering=[h for h, _ in expected])
    assert_angles(inv.steering, [h for h, _ in expected])
    np.testing.assert_allclose(inv.wheel_speeds, [p for _, p in expected], atol=TOL)


@SETTINGS
@given(r=radius, d=length, n=st.integers(3, 6), vx=speed, vy=speed, wz=rate)
def test_omni(r, d, n, vx, vy, wz):
    model = drives.omni(r, d, n)
    expected = [cf.omni_inverse(w.alpha, d, r, vx, vy, wz) for w in model.wheels]
    np.testing.assert_allclose(model.inverse([vx, vy, wz]).wheel_speeds, expected, atol=TOL)
    np.testing.assert_allclose(model.forward(expected).twist, [vx, vy, wz], atol=TOL)


@SETTINGS
@given(r=radius, base=length, sep=length, v=speed, delta=st.floats(-1.3, 1.3))
def test_tricycle(r, base, sep, v, delta):
    model = drives.tricycle(r, base, sep)
    v_front, v_l, v_r, wz = cf.tricycle(delta, v, base, sep / 2)
    inv = model.inverse([v, 0.0, wz], steering=[delta])
    if abs(v) > 1e-6:
        assert_angles(inv.steering, [delta])
    np.testing.assert_allclose(inv.wheel_speeds * r, [v_front, v_l, v_r], atol=TOL)
    fk = model.forward(inv.wheel_speeds, [delta])
    np.testing.assert_allclose(fk.twist, [v, 0.0, wz], atol=TOL)


def test_tricycle_left_turn_slows_the_left_wheel():
    _, v_l, v_r, wz = cf.tricycle(0.3, 1.0, 1.0, 0.25)
    assert wz > 0 and v_l < 1.0 < v_r


@SETTINGS
@given(r=radius, d=length, n=st.integers(3, 5), vx=speed, vy=speed)
def test_synchro(r, d, n, vx, vy):
    assume(math.hypot(vx, vy) > 1e-6)
    model = drives.synchro(r, d, n)
    heading, psi = cf.synchro(vx, vy, r)
    inv = model.inverse([vx, vy, 0.0], steering=[heading] * n)
    assert_angles(inv.steering, heading)
    np.testing.assert_allclose(inv.wheel_speeds, psi, atol=TOL)
    assert model.infeasibility([vx, vy, 0.0]) == 0.0


@SETTINGS
@given(r=radius, base=length, track=length, v=speed, delta=st.floats(-0.9, 0.9))
def test_ackermann(r, base, track, v, delta):
    # The closed form holds while the ICR lies outside the track (inner wheel steers < 90°).
    assume(abs(math.tan(delta)) * track / 2 < 0.9 * base)
    model = drives.ackermann(r, base, track)
    v_lr, v_rr, v_lf, v_rf, d_l, d_r = cf.ackermann(v, delta, base, track)
    wz = v * math.tan(delta) / base
    inv = model.inverse([v, 0.0, wz], steering=[d_l, d_r])
    # wheel order: rear_left, rear_right, front_left, front_right
    np.testing.assert_allclose(inv.wheel_speeds * r, [v_lr, v_rr, v_lf, v_rf], atol=TOL)
    if abs(v) > 1e-6:
        assert_angles(inv.steering, [d_l, d_r])
    fk = model.forward(inv.wheel_speeds, [d_l, d_r])
    np.testing.assert_allclose(fk.twist, [v, 0.0, wz], atol=TOL)
    assert fk.residual < TOL


def test_ackermann_seed_typo_in_right_front_speed():
    # With the seed's √(ϱ² + l²) the right-front speed would equal the virtual centre wheel's; the model says
    # the right (outer, δ > 0) front wheel is faster than that.
    v, delta, l, d = 1.0, 0.4, 1.0, 0.6
    *_, v_rf, _, _ = cf.ackermann(v, delta, l, d)
    rho = l / math.tan(delta)
    seed = math.sqrt(rho ** 2 + l ** 2) * abs(math.tan(delta)) / l * v
    assert v_rf > seed + 0.05


@SETTINGS
@given(r=radius, d=st.floats(0.1, 1.0), rho=st.floats(0.3, 5.0), phi=st.floats(-1.2, 1.2), v=speed)
def test_omnidrive(r, d, rho, phi, v):
    sol = cf.omnidrive(rho, phi, v, d)
    assume(abs(sol["v1"]) > 1e-6 and abs(sol["v2"]) > 1e-6)
    model = drives.omnidrive(r, d)
    twist = [sol["vx"], sol["vy"], sol["wz"]]
    inv = model.inverse(twist, steering=[sol["heading1"], sol["heading2"]])
    # For v < 0 the wheels roll backwards along the same headings.
    assert_angles(inv.steering, [sol["heading1"], sol["heading2"]])
    np.testing.assert_allclose(inv.wheel_speeds * r, [sol["v1"], sol["v2"]], atol=TOL)


@SETTINGS
@given(r=radius, lf=length, lr=length, df=st.floats(-1.0, 1.0), dr=st.floats(-1.0, 1.0), v=speed,
       theta=st.floats(-math.pi, math.pi))
def test_bicycle(r, lf, lr, df, dr, v, theta):
    sol = cf.bicycle(df, dr, lf, lr, v, theta)
    model = drives.bicycle(r, lf, lr)
    twist = [sol["vx"], sol["vy"], sol["wz"]]
    # forward: wheel speeds and the measured steering → the closed-form body twist
    fk = model.forward([sol["v_front"] / r, sol["v_rear"] / r], [df, dr])
    np.testing.assert_allclose(fk.twist, twist, atol=TOL)
    assert fk.residual < TOL
    # world rates: Ẋ = v cos(θ + δ_v), Ẏ = v sin(θ + δ_v)
    c, s = math.cos(theta), math.sin(theta)
    np.testing.assert_allclose([c * twist[0] - s * twist[1], s * twist[0] + c * twist[1]],
                               [sol["x_dot"], sol["y_dot"]], atol=TOL)
    if abs(v) > 1e-6:
        inv = model.inverse(twist, steering=[df, dr])
        assert_angles(inv.steering, [df, dr])


@given(v=speed, delta=st.floats(-1.0, 1.0), l=length)
def test_ackermann_is_the_bicycle_with_rear_steering_zero(v, delta, l):
    # Seed: δ_r = 0, l_r = 0, l_f = l → δ_v = 0, θ̇ = v tan δ_f / l.
    sol = cf.bicycle(delta, 0.0, l, 0.0, v)
    assert sol["slip_angle"] == pytest.approx(0.0, abs=1e-12)
    assert sol["wz"] == pytest.approx(v * math.tan(delta) / l, abs=1e-12)
