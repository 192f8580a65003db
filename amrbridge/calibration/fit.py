r"""Least squares of geometry parameters against reference poses: a small Levenberg–Marquardt in numpy.

The model is a black box ``residuals(u) -> r`` of relative parameter changes u (parameter i is
p0_i · (1 + u_i), so every parameter is on the same dimensionless scale); ``amrbridge calibrate fit`` makes
it by replaying the recorded CAN log through the daemon's own feedback path with the drive model for
those parameters and comparing the odometry with the reference (:func:`pose_residuals`).

Method. The Jacobian J = ∂r/∂u by forward differences (one model evaluation per parameter). Each step
solves the damped normal equations in the SVD basis of J = U S Vᵀ,

    δu = −V · diag(s_i / (s_i² + λ)) · Uᵀ r,

over the singular values above ``rcond · s_max`` only. Directions below that are not observable from the
data (e.g. the two left wheels of a skid steer, which always turn together, only show their mean): u never
moves along them, so such parameters keep their configured split and are reported as not observable.
λ is Marquardt's: ÷10 after a step that lowers the cost, ×10 (and the step retried) otherwise.

Uncertainty. With m residuals and k observable directions, σ̂² = ‖r‖² / (m − k) and
Cov(u) = σ̂² · V_k diag(1/s_i²) V_kᵀ (the Gauss–Newton covariance (JᵀJ)⁻¹ σ̂² on the observable subspace);
Cov(p) = diag(p0) Cov(u) diag(p0). It assumes independent residuals: odometry errors are correlated along
a run, so read it as a lower bound.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["FitResult", "LMResult", "levenberg_marquardt", "pose_residuals", "relative_poses"]


@dataclass(frozen=True)
class LMResult:
    """``u`` the solution, ``residuals`` there, ``jacobian`` at it, ``covariance`` of u, ``rank`` the number of
    observable directions, ``null_space`` (k × n) the unobservable directions of u (rows)."""

    u: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray
    covariance: np.ndarray
    sigma2: float
    rank: int
    null_space: np.ndarray
    iterations: int
    evaluations: int
    converged: bool


def levenberg_marquardt(fun: Callable[[np.ndarray], np.ndarray], n: int, *, step: float = 1e-6,
                        rcond: float = 1e-7, xtol: float = 1e-10, ftol: float = 1e-14,
                        max_iterations: int = 50) -> LMResult:
    """Minimise ‖fun(u)‖² over u ∈ ℝⁿ from u = 0 (see the module docstring)."""
    u = np.zeros(n)
    r = np.asarray(fun(u), dtype=float)
    evaluations = 1
    if not np.isfinite(r).all():
        raise ValueError("the residuals at the start are not finite")
    m = r.size
    if m <= n:
        raise ValueError(f"{m} residuals cannot fix {n} parameters")
    cost = float(r @ r)
    lam = None
    converged = False
    iterations = 0
    jac = _jacobian(fun, u, r, step)
    evaluations += n
    for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported
        uu, s, vt = np.linalg.svd(jac, full_matrices=False)
        keep = s > rcond * (s[0] if s.size and s[0] > 0 else 1.0)
        if not keep.any():
            break
        uu, s, vt = uu[:, keep], s[keep], vt[keep]
        g = uu.T @ r
        if lam is None:
            lam = 1e-3 * float(s[0]) ** 2
        while True:
            du = -vt.T @ (s / (s * s + lam) * g)
            trial = u + du
            r_new = np.asarray(fun(trial), dtype=float)
            evaluations += 1
            cost_new = float(r_new @ r_new) if np.isfinite(r_new).all() else math.inf
            if cost_new < cost:
                break
            lam *= 10.0
            if lam > 1e12 * float(s[0]) ** 2:  # no step lowers the cost: at the minimum within rounding
                du = None
                break
        if du is None:
            converged = True
            break
        done = float(np.max(np.abs(du))) < xtol or (cost - cost_new) <= ftol * max(cost, 1e-300)
        u, r, cost = trial, r_new, cost_new
        lam = max(lam / 10.0, 1e-15 * float(s[0]) ** 2)
        jac = _jacobian(fun, u, r, step)
        evaluations += n
        if done:
            converged = True
            break
    _, s, vt = np.linalg.svd(jac, full_matrices=False)  # m > n: s has n values, vt is n × n
    keep = s > rcond * (s[0] if s[0] > 0 else 1.0)
    k = int(keep.sum())
    sigma2 = cost / (m - k)
    vk = vt[keep].T
    cov = sigma2 * (vk / s[keep] ** 2) @ vk.T
    return LMResult(u, r, jac, cov, sigma2, k, _echelon(vt[~keep]), iterations, evaluations, converged)


def _echelon(rows: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """The same subspace in reduced row echelon form (each row led by a 1 of its own parameter), so that
    an unobservable direction reads as a plain combination: ``u_wheelbase`` alone, ``u_fl − u_rl``."""
    a = rows.copy()
    lead = 0
    for i in range(a.shape[0]):
        while lead < a.shape[1] and np.abs(a[i:, lead]).max() < tol:
            lead += 1
        if lead == a.shape[1]:
            break
        j = i + int(np.argmax(np.abs(a[i:, lead])))
        a[[i, j]] = a[[j, i]]
        a[i] /= a[i, lead]
        for k in range(a.shape[0]):
            if k != i:
                a[k] -= a[k, lead] * a[i]
        lead += 1
    a[np.abs(a) < tol] = 0.0
    return a


def _jacobian(fun: Callable[[np.ndarray], np.ndarray], u: np.ndarray, r: np.ndarray, step: float) -> np.ndarray:
    jac = np.empty((r.size, u.size))
    for j in range(u.size):
        q = u.copy()
        q[j] += step
        rj = np.asarray(fun(q), dtype=float)
        if rj.shape != r.shape:
            raise ValueError(f"the model gave {rj.size} residuals instead of {r.size} for parameter {j}")
        jac[:, j] = (rj - r) / step
    return jac


@dataclass(frozen=True)
class FitResult:
    """A fit in the parameters' own units: ``values`` and ``std`` [m], ``covariance`` (n × n),
    ``observable[i]`` False where parameter i has a share in an unobservable direction (kept as
    configured there), ``rms_position`` [m] and ``rms_heading`` [rad] of the final residuals."""

    names: tuple[str, ...]
    initial: tuple[float, ...]
    values: tuple[float, ...]
    std: tuple[float, ...]
    covariance: np.ndarray
    observable: tuple[bool, ...]
    rms_position: float
    rms_heading: float
    initial_rms_position: float
    initial_rms_heading: float
    samples: int
    lm: LMResult

    @staticmethod
    def from_lm(names: Sequence[str], initial: Sequence[float] | np.ndarray, lm: LMResult,
                split: Callable[[np.ndarray], tuple], initial_residuals: np.ndarray, samples: int) -> FitResult:
        p0 = np.asarray(initial, dtype=float)
        values = p0 * (1.0 + lm.u)
        cov = lm.covariance * np.outer(p0, p0)
        share = np.abs(lm.null_space).max(axis=0) if lm.null_space.size else np.zeros(len(p0))
        pos, head = split(lm.residuals)
        pos0, head0 = split(initial_residuals)
        return FitResult(tuple(names), tuple(map(float, p0)), tuple(map(float, values)),
                         tuple(float(math.sqrt(max(c, 0.0))) for c in np.diag(cov)), cov,
                         tuple(bool(v < 1e-6) for v in share), pos, head, pos0, head0, samples, lm)


# ---------------------------------------------------------------------------------------------- poses
def _wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


def relative_poses(x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Each pose expressed in the frame of the first one: T_0⁻¹ · T_i, as (n × 3) (x, y, θ unwrapped)."""
    dx, dy = x - x[0], y - y[0]
    c, s = math.cos(theta[0]), math.sin(theta[0])
    return np.column_stack((c * dx + s * dy, -s * dx + c * dy, theta - theta[0]))


def pose_residuals(t: np.ndarray, x: np.ndarray, y: np.ndarray, theta: np.ndarray, reference: np.ndarray, *,
                   sigma_position: float = 0.01, sigma_heading: float = 0.01) -> np.ndarray:
    """Residuals of a trajectory (odometry steps: stamps ``t`` [s], poses) against ``reference`` poses
    (n × 4: t, x, y, θ) at the reference's times within the trajectory's span: both taken relative to their
    pose at the first such time (their frames differ), the trajectory linearly interpolated (θ unwrapped);
    [Δx/σ_p, Δy/σ_p, Δθ/σ_θ] per reference sample, flattened.

    Raises:
        ValueError: fewer than two reference samples inside the trajectory's time span.
    """
    ref = np.asarray(reference, dtype=float)
    if t.size < 2:
        raise ValueError("the trajectory has fewer than two odometry steps")
    inside = (ref[:, 0] >= t[0]) & (ref[:, 0] <= t[-1])
    ref = ref[inside]
    if ref.shape[0] < 2:
        raise ValueError(f"fewer than two reference poses inside the log's time span [{t[0]:.3f}, {t[-1]:.3f}] s "
                         "(same clock? see --time-offset)")
    th = np.unwrap(theta)
    ox, oy, oth = (np.interp(ref[:, 0], t, v) for v in (x, y, th))
    odo = relative_poses(ox, oy, oth)
    tru = relative_poses(ref[:, 1], ref[:, 2], np.unwrap(ref[:, 3]))
    d = odo - tru
    d[:, 2] = _wrap(d[:, 2])
    return np.column_stack((d[:, 0] / sigma_position, d[:, 1] / sigma_position, d[:, 2] / sigma_heading)).ravel()
