"""The seed's closed-form solutions of each named drive, in REP-103 axes, kept beside the generic model.

Every function here is tested against :class:`~amrbridge.kinematics.model.DriveModel` built by
:mod:`amrbridge.kinematics.drives` to 1e-9 over random parameters (tests/test_drives.py). Where the seed's
formula is wrong or uses other axes, the line says so and the derived form is used.

Speeds called ``v…`` are surface speeds [m/s]; wheel angular speeds ψ̇ = v / r [rad/s].
"""

from __future__ import annotations

import math


# ---------------------------------------------------------------- differential
def differential_forward(psi_left: float, psi_right: float, r: float, d: float) -> tuple[float, float, float]:
    """Seed: ξ̇_R = ( r(ψ̇_l+ψ̇_r)/2, 0, r(ψ̇_r−ψ̇_l)/(2d) ), d = half the wheel separation."""
    return r * (psi_left + psi_right) / 2, 0.0, r * (psi_right - psi_left) / (2 * d)


def differential_inverse(vx: float, wz: float, r: float, d: float) -> tuple[float, float]:
    """(ψ̇_l, ψ̇_r) = ((ẋ − d·θ̇)/r, (ẋ + d·θ̇)/r), from the seed's ẋ − dθ̇ = rψ̇_l, ẋ + dθ̇ = rψ̇_r."""
    return (vx - d * wz) / r, (vx + d * wz) / r


# ---------------------------------------------------------------- mecanum (PRIAMOS layout)
def mecanum_inverse(vx: float, vy: float, wz: float, r: float, lx: float, ly: float) -> tuple[float, ...]:
    """ψ̇ of wheels 1..4 = front-left, rear-left, rear-right, front-right (the seed's order), rollers
    γ = −45°, +45°, −45°, +45°; wheels at (±lx, ±ly).

    Derived from the Swedish rolling row; the seed's four equations all carry ``−dθ̇`` and drop the
    factor cos(β+γ), so its θ̇ row is wrong (see :func:`mecanum_forward`).
    """
    k = lx + ly
    return ((vx - vy - k * wz) / r, (vx + vy - k * wz) / r, (vx - vy + k * wz) / r, (vx + vy + k * wz) / r)


def mecanum_forward(psi: tuple[float, float, float, float], r: float, lx: float, ly: float
                    ) -> tuple[float, float, float]:
    """Least-squares inverse of :func:`mecanum_inverse`.

    ẋ = r/4 (ψ̇1+ψ̇2+ψ̇3+ψ̇4), ẏ = r/4 (−ψ̇1+ψ̇2−ψ̇3+ψ̇4) as in the seed, but
    θ̇ = r/(4(lx+ly)) (−ψ̇1−ψ̇2+ψ̇3+ψ̇4): the seed's r/(d√2)(ψ̇1−ψ̇2−ψ̇3+ψ̇4) has the wrong signs (it
    would turn the robot when the front wheels spin forward and the rear backward) and a factor 4 off
    (with lx = ly = d/√2, lx+ly = √2·d). No-slip condition: ψ̇1 + ψ̇4 = ψ̇2 + ψ̇3 (seed: ψ̇4 = ψ̇1+ψ̇2−ψ̇3).
    """
    p1, p2, p3, p4 = psi
    return (r / 4 * (p1 + p2 + p3 + p4), r / 4 * (-p1 + p2 - p3 + p4),
            r / (4 * (lx + ly)) * (-p1 - p2 + p3 + p4))


def mecanum_consistency(psi: tuple[float, float, float, float]) -> float:
    """ψ̇1 + ψ̇4 − ψ̇2 − ψ̇3: zero without slip [rad/s]."""
    p1, p2, p3, p4 = psi
    return p1 + p4 - p2 - p3


# ---------------------------------------------------------------- steerable standard wheels (CROMSCI)
def steered_wheel(alpha: float, l: float, r: float, vx: float, vy: float, wz: float) -> tuple[float, float]:
    """Seed: β = atan2(cα·ẋ + sα·ẏ, sα·ẋ − cα·ẏ − d·θ̇), ψ̇ = (s(α+β)ẋ − c(α+β)ẏ − d·cβ·θ̇)/r.

    Returns (heading, ψ̇) with heading = α + β − π/2 (rolling direction from x_R), ψ̇ ≥ 0.
    """
    beta = math.atan2(math.cos(alpha) * vx + math.sin(alpha) * vy,
                      math.sin(alpha) * vx - math.cos(alpha) * vy - l * wz)
    psi = (math.sin(alpha + beta) * vx - math.cos(alpha + beta) * vy - l * math.cos(beta) * wz) / r
    return math.remainder(alpha + beta - math.pi / 2, 2 * math.pi), psi


# ---------------------------------------------------------------- omni (N Swedish 90° wheels)
def omni_inverse(alpha: float, l: float, r: float, vx: float, vy: float, wz: float) -> float:
    """Swedish 90° wheel (γ = 0) rolling tangentially counter-clockwise (β = π, heading α + π/2):
    ψ̇ = (−sin α·ẋ + cos α·ẏ + l·θ̇)/r."""
    return (-math.sin(alpha) * vx + math.cos(alpha) * vy + l * wz) / r


# ---------------------------------------------------------------- tricycle
def tricycle(delta: float, v: float, l: float, d: float) -> tuple[float, float, float, float]:
    """Seed: r = l·cot δ, v' = v/cos δ, and the rear wheels at (r ± d)/r · v.

    δ: front steering angle [rad], v: speed of the rear axle centre [m/s], l: wheelbase, d: half the rear
    track. Returns (v_front, v_left, v_right, wz). REP-103: δ > 0 turns left, so the left wheel is the
    inner one: v_l = v(ϱ − d)/ϱ, v_r = v(ϱ + d)/ϱ (the seed's slide has them the other way round: its
    positive δ turns right). Written with tan δ so that δ → 0 has no singularity.
    """
    t = math.tan(delta)
    return v / math.cos(delta), v * (1 - d * t / l), v * (1 + d * t / l), v * t / l


# ---------------------------------------------------------------- synchro
def synchro(vx: float, vy: float, r: float) -> tuple[float, float]:
    """Seed: Δs = √(Δx² + Δy²), δ = arctan(Δy/Δx). Per unit time: (heading δ, ψ̇ = |v|/r). atan2 keeps
    the quadrant that the seed's arctan loses. A synchro drive cannot rotate (θ̇ = 0 always)."""
    return math.atan2(vy, vx), math.hypot(vx, vy) / r


# ---------------------------------------------------------------- Ackermann
def ackermann(v_d: float, delta: float, l: float, d: float) -> tuple[float, ...]:
    """Seed: ϱ = l/tan δ; v_lr = (ϱ − d/2)/ϱ·v_D; v_rr = (ϱ + d/2)/ϱ·v_D;
    v_lf = √((ϱ − d/2)² + l²)·|tan δ|/l·v_D; v_rf = √((ϱ + d/2)² + l²)·|tan δ|/l·v_D.

    The seed's v_rf reads √(ϱ² + l²): that is the virtual centre wheel's distance, a typo; the right
    front wheel sits at lateral distance ϱ + d/2 from the ICR. d is the full track width here, v_D the
    speed of the rear axle centre, δ the bicycle-equivalent steering angle (δ > 0 turns left).
    Returns (v_lr, v_rr, v_lf, v_rf, δ_l, δ_r): the inner (left, for δ > 0) wheel steers more,
    tan δ_l = l/(ϱ − d/2), tan δ_r = l/(ϱ + d/2). Written with tan δ for the δ → 0 limit.
    """
    t = math.tan(delta)
    h = d / 2
    v_lr = v_d * (1 - h * t / l)
    v_rr = v_d * (1 + h * t / l)
    # √((ϱ ∓ h)² + l²)·|t|/l = √((1 ∓ h·t/l)² + t²)
    v_lf = v_d * math.hypot(1 - h * t / l, t)
    v_rf = v_d * math.hypot(1 + h * t / l, t)
    delta_l = math.atan2(l * t, l - h * t)
    delta_r = math.atan2(l * t, l + h * t)
    return v_lr, v_rr, v_lf, v_rf, delta_l, delta_r


# ---------------------------------------------------------------- omnidrive (two steerable wheels)
def omnidrive(rho: float, phi: float, v: float, d: float) -> dict[str, float]:
    """Seed: Δx = ϱ cos φ, Δy = ϱ sin φ (turning point), φ_1 = arctan((Δy − d)/Δx),
    ϱ_1 = ϱ cos φ / cos φ_1, v_1 = v·ϱ_1/ϱ, and the same with +d for wheel 2.

    The seed's x is lateral and its y forward here, so in REP-103 the turning point (ICR) is at
    (x_c, y_c) = (ϱ sin φ, ϱ cos φ), wheel 1 at (+d, 0) (front), wheel 2 at (−d, 0) (rear), and
    φ_i is the angle of the ray wheel → ICR from the lateral axis. The wheel rolls normal to that ray:
    its heading is −φ_i. v: speed of the kinematic centre, turning counter-clockwise about the ICR
    (needs y_c > 0, i.e. |φ| < π/2).
    Returns the body twist and per wheel heading and surface speed.
    """
    x_c, y_c = rho * math.sin(phi), rho * math.cos(phi)
    phi1 = math.atan((x_c - d) / y_c)
    phi2 = math.atan((x_c + d) / y_c)
    rho1 = rho * math.cos(phi) / math.cos(phi1)
    rho2 = rho * math.cos(phi) / math.cos(phi2)
    w = v / rho
    return {"vx": w * y_c, "vy": -w * x_c, "wz": w,
            "heading1": -phi1, "heading2": -phi2, "v1": v * rho1 / rho, "v2": v * rho2 / rho}


# ---------------------------------------------------------------- bicycle model
def bicycle(delta_f: float, delta_r: float, l_f: float, l_r: float, v: float, theta: float = 0.0
            ) -> dict[str, float]:
    """Seed (correct as written): slip angle δ_v = atan((l_f·tan δ_r + l_r·tan δ_f)/(l_f + l_r)),
    θ̇ = v·cos δ_v·(tan δ_f − tan δ_r)/(l_f + l_r), Ẋ = v cos(θ + δ_v), Ẏ = v sin(θ + δ_v).

    v is the speed of the reference point C (l_f behind the front axle, l_r ahead of the rear).
    Returns the slip angle, the body twist (v cos δ_v, v sin δ_v, θ̇), the world rates and the front and
    rear wheel surface speeds (each wheel moves along its heading: v_f = v cos δ_v / cos δ_f).
    """
    dv = math.atan((l_f * math.tan(delta_r) + l_r * math.tan(delta_f)) / (l_f + l_r))
    wz = v * math.cos(dv) * (math.tan(delta_f) - math.tan(delta_r)) / (l_f + l_r)
    vx = v * math.cos(dv)
    return {"slip_angle": dv, "vx": vx, "vy": v * math.sin(dv), "wz": wz,
            "x_dot": v * math.cos(theta + dv), "y_dot": v * math.sin(theta + dv),
            "v_front": vx / math.cos(delta_f), "v_rear": vx / math.cos(delta_r)}
