"""The generic drive model: stack every wheel's constraint rows, solve forward and inverse kinematics.

Forward kinematics (wheel speeds ψ̇, measured steering → body twist ξ̇_R) solves the stacked system

    [ J_measured(β) ]            [ r·cos γ · ψ̇ ]
    [ C_fixed+steer(β) ] ξ̇_R  =  [      0      ]

in the least-squares sense. The residual ‖A·ξ̇ − b‖ says how inconsistent the wheels are (m/s): zero for
slip-free feedback, the raw material of the slip checks. Castor and spherical wheels are passive and
add no rows; skid wheels add their rolling rows only (their sliding is by design).

Where the rows cannot see the whole twist (rank < 3: a wheel weighted 0, too few encoders) the solve takes
the least-norm twist in (ẋ, ẏ, L·θ̇), L the robot's size (RMS distance of the wheel mounts from P): every
unknown in m/s, so the answer does not depend on the unit of length (a plain least-norm in (ẋ, ẏ, θ̇) mixes
m/s with rad/s, and the same robot in mm gave another twist). Feasibility projections use the same metric.

Inverse kinematics (ξ̇_R → each wheel) is per wheel: the rolling row gives ψ̇, a steerable wheel's β comes
from its sliding row (the seed's atan2 formula) and the flip rule (:mod:`amrbridge.kinematics.angles`),
a castor's β̇ from its sliding row.

Parallel steering groups (synchro): the wheels share one heading, so every wheel's contact velocity
v + θ̇·(−y_i, x_i) must be parallel to it. With θ̇ ≠ 0, v_i − v_j = θ̇·J(p_i − p_j) must be parallel too, which
needs the mounts on one line (direction e); then the common heading is normal to e and the one constraint is
"no velocity along e" for points of that line: [e_x, e_y, e_y·x_0 − e_x·y_0]·ξ̇ = 0 (rotation about a point
on the line). So the feasible set is {θ̇ = 0} for a group not on one line, and {θ̇ = 0} ∪ {that row} for a
group on one line: a union of two planes, not a subspace. :meth:`DriveModel.infeasibility` and
:meth:`DriveModel.project_feasible` take the nearer branch.

Degrees (seed, "Maneuverability of AMRs"), with S the sliding rows of fixed and steerable wheels:
    mobility       f_m = 3 − rank(S(β*))
    steerability   f_s = rank(S'(β*)), S' = the steerable wheels' rows, at most the number of
                   independent steering inputs (a coupled pair, as in Ackermann or synchro, is one)
    maneuverability f_M = f_m + f_s
β* is a generic steering configuration that allows motion (some twist satisfies every constraint), as
the theory assumes: rank(S) is evaluated there, not at an arbitrary, self-locking β.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from amrbridge.kinematics.angles import FULL_CIRCLE, HeadingRange, flip
from amrbridge.kinematics.wheels import (
    CONSTRAINING,
    EPS,
    Wheel,
    WheelType,
    beta_from_heading,
    contact_velocity,
    heading_from_beta,
    rolling_gain,
    rolling_row,
    sliding_row,
)


class Coupling(Enum):
    """How a group of steerable wheels is linked mechanically (one steering input for the group)."""

    #: Linkage keeps each wheel normal to the line to one ICR (Ackermann): no extra body constraint.
    ACKERMANN = "ackermann"
    #: All wheels turn together and stay parallel (synchro drive): the body cannot rotate, unless the
    #: wheels stand on one line (then it may rotate about a point of that line; module docstring).
    PARALLEL = "parallel"


@dataclass(frozen=True)
class SteeringGroup:
    coupling: Coupling
    wheels: tuple[str, ...]


@dataclass(frozen=True)
class Degrees:
    mobility: int
    steerability: int
    maneuverability: int


@dataclass(frozen=True)
class ForwardResult:
    """Body twist from wheel feedback.

    Attributes:
        twist: (vx, vy, wz) [m/s, m/s, rad/s] in the robot frame.
        residual: ‖W^½(A·ξ̇ − b)‖ over all rows [m/s] (W = the weights, 1 without); 0 for consistent feedback.
        wheel_residuals: per wheel, the norm of its rows' residuals [m/s] (which wheel disagrees).
        rank: rank of the stacked system; < 3 means part of the twist is unobservable (the least-norm
            twist in (vx, vy, L·wz) is taken, module docstring).
    """

    twist: np.ndarray
    residual: float
    wheel_residuals: np.ndarray
    rank: int


@dataclass(frozen=True)
class InverseResult:
    """Wheel commands for a body twist.

    Attributes:
        wheel_speeds: ψ̇ per wheel, in wheel order [rad/s].
        steering: heading per steerable wheel, in order [rad] (after the flip rule).
        castor_rates: β̇ per castor wheel, in order [rad/s].
        sliding_residual: ‖C_fixed·ξ̇‖ plus coupling violations [m/s, rad/s]: > 0 means the twist breaks
            a sliding constraint of this drive (infeasible: the wheels would slip).
        unreachable: indices (into ``steering``) of moving wheels for which neither heading nor its flip
            lies inside the steering range given; their headings ignore the range.
    """

    wheel_speeds: np.ndarray
    steering: np.ndarray
    castor_rates: np.ndarray
    sliding_residual: float
    unreachable: tuple[int, ...] = ()


def _rank(m: np.ndarray) -> int:
    """Rank of rows of length 3 whose columns are all in one unit (scaled by :attr:`DriveModel._scale`)."""
    if m.size == 0:
        return 0
    return int(np.linalg.matrix_rank(m, tol=1e-7))


def _null_space(m: np.ndarray) -> np.ndarray:
    """Orthonormal basis (3×k) of the null space of m (rows of length 3, scaled columns)."""
    if m.size == 0:
        return np.eye(3)
    _, s, vt = np.linalg.svd(m)
    rank = int((s > 1e-7).sum())
    return vt[rank:].T


def _parallel_branches(wheels: Sequence[Wheel], scale: float) -> list[np.ndarray]:
    """The feasible set of one parallel steering group as alternative constraint rows (module docstring):
    [] when nothing is constrained (one wheel, or all on one spot), [θ̇ = 0] for a group not on one line,
    [θ̇ = 0, the row of its line] for a group on one line."""
    if len(wheels) < 2:
        return []
    pts = np.array([w.position for w in wheels])
    centred = pts - pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred)
    no_rotation = np.array([0.0, 0.0, 1.0])
    if sv[0] < EPS * scale:
        return []  # every wheel on one spot: their contact velocities are one and the same
    if sv[1] > EPS * scale:
        return [no_rotation]
    (ex, ey), (x0, y0) = vt[0], pts[0]
    return [no_rotation, np.array([ex, ey, ey * x0 - ex * y0])]


@dataclass(frozen=True)
class DriveModel:
    """A drive as a list of wheels plus steering couplings. Geometry is fixed at construction.

    Wheel order is the order of ``wheels`` everywhere (speed arrays, CAN mapping, status). Steering
    arrays list the steerable wheels only, in that same order; castor arrays the castors.
    """

    wheels: tuple[Wheel, ...]
    groups: tuple[SteeringGroup, ...] = ()
    name: str = "generic"
    # Precomputed at construction (derived state, not parameters).
    _steer_idx: tuple[int, ...] = field(init=False, repr=False)
    _castor_idx: tuple[int, ...] = field(init=False, repr=False)
    _fixed_pinv: np.ndarray | None = field(init=False, repr=False)
    _fixed_a: np.ndarray | None = field(init=False, repr=False)
    _fixed_rows: tuple[tuple[int, int], ...] = field(init=False, repr=False)
    _fixed_rank: int = field(init=False, repr=False)
    _fk_gain: tuple[tuple[float, ...], ...] | None = field(init=False, repr=False)
    _fk_res: tuple[tuple[float, ...], ...] = field(init=False, repr=False)  # () unless fixed geometry
    _scale: np.ndarray = field(init=False, repr=False)
    _branches: tuple[tuple[np.ndarray, np.ndarray], ...] = field(init=False, repr=False)
    _flip_sets: tuple[tuple[tuple[int, ...], bool], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.wheels:
            raise ValueError("a drive needs at least one wheel")
        names = [w.name for w in self.wheels]
        if len(set(names)) != len(names):
            raise ValueError(f"wheel names must be unique, got {names}")
        by_name = {w.name: w for w in self.wheels}
        seen: set[str] = set()
        for g in self.groups:
            for n in g.wheels:
                if n not in by_name:
                    raise ValueError(f"steering group names unknown wheel {n!r}")
                if by_name[n].type is not WheelType.STEERABLE:
                    raise ValueError(f"steering group wheel {n!r} is not steerable")
                if n in seen:
                    raise ValueError(f"wheel {n!r} is in two steering groups")
                seen.add(n)
        set_ = object.__setattr__
        set_(self, "_steer_idx", tuple(i for i, w in enumerate(self.wheels) if w.type is WheelType.STEERABLE))
        set_(self, "_castor_idx", tuple(i for i, w in enumerate(self.wheels) if w.type is WheelType.CASTOR))
        # (ẋ, ẏ, θ̇) = S·(ẋ, ẏ, L·θ̇): solves and projections in one unit (module docstring)
        size = math.sqrt(sum(w.l * w.l for w in self.wheels) / len(self.wheels))
        set_(self, "_scale", np.array([1.0, 1.0, 1.0 / size if size > EPS else 1.0]))
        # Body constraints that no steering can meet: fixed wheels' sliding rows, plus per parallel group
        # one of its alternatives; each combination is a branch (constraint rows, projector onto its plane).
        fixed = [_model_sliding_row(w) for w in self.wheels if w.type is WheelType.FIXED]
        combos: list[list[np.ndarray]] = [fixed]
        for g in self.groups:
            if g.coupling is Coupling.PARALLEL:
                alts = _parallel_branches([by_name[n] for n in g.wheels], 1.0 / self._scale[2])
                if alts:
                    combos = [rows + [alt] for rows in combos for alt in alts]
        branches = []
        for rows in combos:
            constraint = np.array(rows).reshape(-1, 3)
            basis = _null_space(constraint * self._scale)
            branches.append((constraint, (self._scale[:, None] * (basis @ basis.T)) / self._scale))
        set_(self, "_branches", tuple(branches))
        # wheels that flip together: one set per coupled group (parallel: one heading), one per other wheel
        slot = {self.wheels[i].name: k for k, i in enumerate(self._steer_idx)}
        grouped = [(tuple(slot[n] for n in g.wheels), g.coupling is Coupling.PARALLEL) for g in self.groups]
        free = [((k,), False) for n, k in slot.items() if all(n not in g.wheels for g in self.groups)]
        set_(self, "_flip_sets", tuple(grouped + free))
        if self._steer_idx or any(w.type is WheelType.CASTOR and w.measured for w in self.wheels):
            set_(self, "_fixed_a", None)
            set_(self, "_fixed_pinv", None)
            set_(self, "_fixed_rows", ())
            set_(self, "_fixed_rank", 0)
            set_(self, "_fk_gain", None)
            set_(self, "_fk_res", ())
        else:
            a, owners = self._stack(np.zeros(0))
            set_(self, "_fixed_a", a)
            pinv = self._pinv(a)
            set_(self, "_fixed_pinv", pinv)
            set_(self, "_fixed_rows", owners)
            set_(self, "_fixed_rank", _rank(a * self._scale))
            # twist = K·ψ̇ and residual = ‖M·ψ̇‖ with K = P·B, M = (A·P − I)·B, B mapping wheel speeds to the
            # right-hand side (gain on each wheel's rolling row): the per-frame path in plain floats
            b_map = np.zeros((len(owners), self.n_wheels))
            for r, (i, kind) in enumerate(owners):
                if kind == 0:
                    b_map[r, i] = rolling_gain(self.wheels[i])
            k_mat = pinv @ b_map
            m_mat = (a @ pinv - np.eye(len(owners))) @ b_map
            m_mat[np.abs(m_mat) < 1e-12] = 0.0
            res_rows = tuple(tuple(float(v) for v in row) for row in m_mat if np.any(row))
            set_(self, "_fk_gain", tuple(tuple(float(v) for v in row) for row in k_mat))
            set_(self, "_fk_res", res_rows)

    def _pinv(self, a: np.ndarray) -> np.ndarray:
        """Least-squares, least-norm solver of ``a·ξ̇ = b`` in the scaled unknowns (module docstring)."""
        return self._scale[:, None] * np.linalg.pinv(a * self._scale, rcond=1e-9)

    # ------------------------------------------------------------------ structure

    @property
    def length_scale(self) -> float:
        """L [m]: the robot's size, RMS distance of the wheel mounts from P (1 if every wheel is at P)."""
        return float(1.0 / self._scale[2])

    @property
    def n_wheels(self) -> int:
        return len(self.wheels)

    @property
    def steerable(self) -> tuple[Wheel, ...]:
        return tuple(self.wheels[i] for i in self._steer_idx)

    @property
    def steer_indices(self) -> tuple[int, ...]:
        """Indices (in wheel order) of the steerable wheels."""
        return self._steer_idx

    @property
    def castors(self) -> tuple[Wheel, ...]:
        return tuple(self.wheels[i] for i in self._castor_idx)

    @property
    def wheel_names(self) -> tuple[str, ...]:
        return tuple(w.name for w in self.wheels)

    def default_steering(self) -> np.ndarray:
        """Headings of the steerable wheels at their configured β [rad]."""
        return np.array([w.heading for w in self.steerable])

    def _betas(self, steering: np.ndarray | None) -> list[float]:
        """β per wheel: steerable wheels from the given headings, the rest as configured."""
        betas = [w.beta for w in self.wheels]
        if steering is not None and len(self._steer_idx):
            for k, i in enumerate(self._steer_idx):
                betas[i] = beta_from_heading(self.wheels[i].alpha, float(steering[k]))
        return betas

    def _stack(self, steering: np.ndarray | None, castor_betas: np.ndarray | None = None):
        """Rows of the forward system and, per row, (wheel index, 0 = rolling | 1 = sliding)."""
        betas = self._betas(steering)
        if castor_betas is not None:
            for k, i in enumerate(self._castor_idx):
                betas[i] = float(castor_betas[k])
        rows: list[np.ndarray] = []
        owners: list[tuple[int, int]] = []
        for i, w in enumerate(self.wheels):
            if w.type is WheelType.SPHERICAL:
                continue
            if w.measured and (w.type is not WheelType.CASTOR or castor_betas is not None):
                rows.append(rolling_row(w, betas[i]))
                owners.append((i, 0))
            if w.type in CONSTRAINING:
                rows.append(_model_sliding_row(w, betas[i]))
                owners.append((i, 1))
        return np.array(rows).reshape(-1, 3), tuple(owners)

    # ------------------------------------------------------------------ forward

    def forward(self, wheel_speeds: Sequence[float] | np.ndarray,
                steering: Sequence[float] | np.ndarray | None = None,
                weights: Sequence[float] | np.ndarray | None = None,
                castor_angles: Sequence[float] | np.ndarray | None = None) -> ForwardResult:
        """Body twist from wheel speeds ψ̇ [rad/s] (one per wheel; unmeasured wheels are ignored) and the
        measured headings of the steerable wheels [rad]. ``weights`` (one per wheel, ≥ 0) down-weights
        wheels, e.g. one flagged as slipping. ``castor_angles`` (β of each castor) lets measured castors
        contribute their rolling rows.

        Raises:
            ValueError: wrong array lengths.
        """
        speeds = np.asarray(wheel_speeds, dtype=float)
        if speeds.shape != (self.n_wheels,):
            raise ValueError(f"expected {self.n_wheels} wheel speeds, got shape {speeds.shape}")
        steer = None
        if self._steer_idx:
            steer = self.default_steering() if steering is None else np.asarray(steering, dtype=float)
            if steer.shape != (len(self._steer_idx),):
                raise ValueError(f"expected {len(self._steer_idx)} steering angles, got shape {steer.shape}")
        cb = None if castor_angles is None else np.asarray(castor_angles, dtype=float)
        if self._fixed_a is not None and weights is None and cb is None:
            a, pinv, owners = self._fixed_a, self._fixed_pinv, self._fixed_rows
        else:
            a, owners = self._stack(steer, cb)
            pinv = None
        b = np.array([rolling_gain(self.wheels[i]) * speeds[i] if kind == 0 else 0.0 for i, kind in owners])
        if weights is not None:
            wts = np.asarray(weights, dtype=float)
            if wts.shape != (self.n_wheels,) or (wts < 0).any():
                raise ValueError(f"expected {self.n_wheels} non-negative weights, got {weights!r}")
            sw = np.sqrt(np.array([wts[i] for i, _ in owners]))
            aw, bw = a * sw[:, None], b * sw
            twist = self._pinv(aw) @ bw
        elif pinv is not None:
            sw, aw = None, a
            twist = pinv @ b
        else:
            sw, aw = None, a
            twist = self._pinv(a) @ b
        res = a @ twist - b
        per_wheel = np.zeros(self.n_wheels)
        for (i, _), r in zip(owners, res, strict=True):
            per_wheel[i] += r * r
        # the residual of the weighted problem (a wheel weighted 0 does not count); per wheel: unweighted
        res_w = res if sw is None else res * sw
        rank = self._fixed_rank if pinv is not None else _rank(aw * self._scale)  # the SVD: most of the cost
        return ForwardResult(twist=twist, residual=float(np.sqrt(res_w @ res_w)),
                             wheel_residuals=np.sqrt(per_wheel), rank=rank)

    @property
    def fixed_geometry(self) -> bool:
        """No steering enters forward kinematics: :meth:`forward_fixed` applies."""
        return self._fk_gain is not None

    def forward_fixed(self, wheel_speeds: Sequence[float]) -> tuple[float, float, float, float]:
        """(vx, vy, wz, residual) of :meth:`forward` for a fixed-geometry drive without weights, in plain
        floats from matrices precomputed at construction (about 1 µs; ``forward`` builds numpy arrays).

        Raises:
            ValueError: the drive has steerable or measured castor wheels (use :meth:`forward`).
        """
        k = self._fk_gain
        if k is None:
            raise ValueError(f"{self.name}: forward_fixed needs a drive without steering")
        kx, ky, kw = k
        vx = vy = wz = 0.0
        for i, s in enumerate(wheel_speeds):
            vx += kx[i] * s
            vy += ky[i] * s
            wz += kw[i] * s
        res = 0.0
        for row in self._fk_res:  # empty when the wheels carry no redundancy
            r = 0.0
            for i, s in enumerate(wheel_speeds):
                r += row[i] * s
            res += r * r
        return vx, vy, wz, math.sqrt(res)

    # ------------------------------------------------------------------ inverse

    def inverse(self, twist: Sequence[float] | np.ndarray, steering: Sequence[float] | np.ndarray | None = None,
                castor_angles: Sequence[float] | np.ndarray | None = None, *,
                limits: HeadingRange | None = None) -> InverseResult:
        """Wheel speeds, steering headings and castor rates for a body twist (vx, vy, wz).

        ``steering`` holds the current headings of the steerable wheels (None: not known). Each steerable
        wheel takes its rolling direction (the seed's atan2 angle) or the same + π with the speed reversed,
        by the flip rule of :mod:`amrbridge.kinematics.angles` within ``limits`` (default: the whole
        circle): nearest the current heading, or in [−π/2, π/2] when there is none. A coupled group flips
        as one; a parallel group keeps one heading (a wheel moving the other way along it rolls backwards).
        A wheel whose mount point does not move keeps its current heading (brought inside
        ``limits``), or without one its configured heading in [−π/2, π/2]. ``castor_angles`` is the
        current β of each castor (default: as configured).
        """
        xi = np.asarray(twist, dtype=float)
        if xi.shape != (3,):
            raise ValueError(f"twist must be (vx, vy, wz), got shape {xi.shape}")
        current = None if steering is None else np.asarray(steering, dtype=float)
        if current is not None and current.shape != (len(self._steer_idx),):
            raise ValueError(f"expected {len(self._steer_idx)} steering angles, got shape {current.shape}")
        rng = FULL_CIRCLE if limits is None else limits
        cb = (np.array([w.beta for w in self.castors]) if castor_angles is None
              else np.asarray(castor_angles, dtype=float))
        headings = [0.0] * len(self._steer_idx)
        cur = None if current is None else current.tolist()
        unreachable: list[int] = []
        for members, parallel in self._flip_sets:
            moving, wanted = [], []
            for k in members:
                w = self.wheels[self._steer_idx[k]]
                h = rolling_direction(w, xi)
                if h is not None:
                    moving.append(k)
                    wanted.append(h)
                elif cur is not None:
                    headings[k] = rng.clamp(cur[k])
                else:
                    rest = flip([w.heading], None, rng)
                    headings[k] = rest.headings[0] if rest.inside else rng.clamp(w.heading)
            if moving:
                if parallel:  # one heading for all: a wheel moving the other way along it rolls backwards
                    wanted = [h if math.cos(h - wanted[0]) >= 0 else h + math.pi for h in wanted]
                choice = flip(wanted, None if cur is None else [cur[k] for k in moving], rng)
                for k, h in zip(moving, choice.headings, strict=True):
                    headings[k] = h
                if not choice.inside:
                    unreachable += moving
        speeds = np.zeros(self.n_wheels)
        rates = np.zeros(len(self._castor_idx))
        k_s = k_c = 0
        for i, w in enumerate(self.wheels):
            if w.type is WheelType.STEERABLE:
                beta = beta_from_heading(w.alpha, headings[k_s])
                speeds[i] = float(rolling_row(w, beta) @ xi) / w.radius
                k_s += 1
            elif w.type is WheelType.CASTOR:
                beta = float(cb[k_c])
                speeds[i] = float(rolling_row(w, beta) @ xi) / w.radius
                rates[k_c] = -float(sliding_row(w, beta) @ xi) / w.offset
                k_c += 1
            elif w.type is WheelType.SPHERICAL:
                vx, vy = contact_velocity(w, xi)
                speeds[i] = math.hypot(vx, vy) / w.radius
            else:  # fixed, swedish
                speeds[i] = float(rolling_row(w) @ xi) / rolling_gain(w)
        return InverseResult(wheel_speeds=speeds, steering=np.array(headings), castor_rates=rates,
                             sliding_residual=self.infeasibility(xi), unreachable=tuple(sorted(unreachable)))

    # ------------------------------------------------------------------ feasibility

    def infeasibility(self, twist: Sequence[float] | np.ndarray) -> float:
        """How far a twist breaks the drive's sliding constraints: ‖C·ξ̇‖, C the rows no steering can
        satisfy (fixed wheels, a parallel steering group's; the nearer branch of a group on one line).
        0 for a feasible twist."""
        xi = np.asarray(twist, dtype=float)
        best = math.inf
        for constraint, _ in self._branches:
            if constraint.size == 0:
                return 0.0
            r = constraint @ xi
            best = min(best, float(np.sqrt(r @ r)))
        return best

    def project_feasible(self, twist: Sequence[float] | np.ndarray) -> np.ndarray:
        """The nearest twist (Euclidean in (vx, vy, L·wz), module docstring) that meets every sliding
        constraint."""
        xi = np.asarray(twist, dtype=float)
        best, dist = xi, math.inf
        for _, projector in self._branches:
            p = projector @ xi
            d = float(np.linalg.norm((p - xi) / self._scale))
            if d < dist - 1e-15:
                best, dist = p, d
        return best

    # ------------------------------------------------------------------ degrees

    def steering_inputs(self) -> int:
        """Independent steering inputs: one per coupled group, one per other steerable wheel."""
        grouped = {n for g in self.groups for n in g.wheels}
        free = sum(1 for w in self.steerable if w.name not in grouped)
        return free + len(self.groups)

    def degrees(self) -> Degrees:
        """f_m, f_s, f_M at a generic steering configuration that allows motion (module docstring).

        Uses the true geometry of every wheel, skid wheels included: a skid-steer robot really has
        f_m = 1 (it can only roll straight without skidding), whatever its odometry model assumes.
        """
        sc = self._scale
        s_fixed = np.array([sliding_row(w) for w in self.wheels if w.type is WheelType.FIXED]).reshape(-1, 3)
        if not self._steer_idx:
            return _degrees(s_fixed * sc, np.zeros((0, 3)), 0)
        best: Degrees | None = None
        for constraint, _ in self._branches:  # each way the body may move (one, or two for a group on a line)
            motion = np.vstack([s_fixed, constraint[len(s_fixed):]])  # the true fixed rows + the group's
            basis = _null_space(motion * sc)
            if basis.shape[1] == 0:  # the fixed wheels alone lock the body: steering changes nothing
                d = _degrees(s_fixed * sc, np.zeros((0, 3)), 0)
                best = d if best is None or d.maneuverability > best.maneuverability else best
                continue
            rng = np.random.default_rng(20260)
            for _ in range(5):  # a few generic twists guard against an unlucky draw (ICR on a wheel)
                xi = sc * (basis @ rng.normal(size=basis.shape[1]))
                betas = self._betas(self.inverse(xi, steering=np.zeros(len(self._steer_idx))).steering)
                s_steer = np.array([sliding_row(self.wheels[i], betas[i]) for i in self._steer_idx])
                d = _degrees(np.vstack([s_fixed, s_steer]) * sc, s_steer * sc, self.steering_inputs())
                if best is None or d.maneuverability > best.maneuverability:
                    best = d
        return best  # type: ignore[return-value]


def _degrees(s_full: np.ndarray, s_steer: np.ndarray, inputs: int) -> Degrees:
    """Degrees from scaled sliding rows (S and S')."""
    f_m = 3 - _rank(s_full)
    f_s = min(_rank(s_steer), inputs)
    return Degrees(mobility=f_m, steerability=f_s, maneuverability=f_m + f_s)


def _model_sliding_row(w: Wheel, beta: float | None = None) -> np.ndarray:
    """Sliding row as forward kinematics and feasibility use it. A skid wheel slides sideways whenever the
    robot turns, so it stands in as if mounted on the y axis through P: the usual skid-steer model with
    the ICR on that axis (no lateral velocity at P, rotation unconstrained)."""
    row = sliding_row(w, beta)
    if w.skid:
        row[2] = 0.0
    return row


def rolling_direction(w: Wheel, twist: np.ndarray) -> float | None:
    """The heading steerable wheel ``w`` needs under ``twist``: the direction its mount point moves, from
    the seed's

        β = atan2( cos α·ẋ + sin α·ẏ,  sin α·ẋ − cos α·ẏ − l·θ̇ )

    (sliding constraint = 0, rolling speed ≥ 0), or None when the mount point does not move. Whether the
    wheel takes it or its flip is the flip rule's choice (:func:`amrbridge.kinematics.angles.flip`).
    """
    xd, yd, td = float(twist[0]), float(twist[1]), float(twist[2])
    ca, sa = math.cos(w.alpha), math.sin(w.alpha)
    num = ca * xd + sa * yd
    den = sa * xd - ca * yd - w.l * td
    if math.hypot(num, den) < EPS:
        return None
    return heading_from_beta(w.alpha, math.atan2(num, den))
