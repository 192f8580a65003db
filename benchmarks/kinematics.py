"""Kinematics: forward / inverse samples per second for several drives, scalar loop vs vectorised numpy.

- ``forward.scalar``: ``DriveModel.forward(speeds, steering)`` once per sample (what the bridge does per step).
- ``forward.vectorised`` (fixed-geometry drives: no steerable wheel, no measured castor): FK is linear, so the
  3 × n matrix M whose columns are ``forward(e_i).twist`` (unit wheel speeds) gives all N twists as one product
  ``S @ M.T`` — M is the model's pseudo-inverse with the rolling gains folded in, built from the public API.
- ``inverse.scalar``: ``DriveModel.inverse(twist)`` per sample; ``inverse.vectorised`` (fixed geometry): the
  stacked rolling rows K (row i = rolling_row(w_i) / rolling_gain(w_i)) give all wheel speeds as ``T @ K.T``.
Steerable drives have no vectorised figure: their FK matrix depends on each sample's steering angles.
Each vectorised result is checked against the scalar one (max abs difference reported).
"""

from __future__ import annotations

import time

import common
from common import Reporter

DRIVES = ("differential", "skid_steer", "mecanum", "omni", "steered", "ackermann")


def fixed_geometry(model) -> bool:
    from amrbridge.kinematics.wheels import WheelType

    return not model.steer_indices and not any(w.type is WheelType.CASTOR and w.measured for w in model.wheels) \
        and not any(w.type is WheelType.SPHERICAL for w in model.wheels)


def bench_drive(name: str, args, rep: Reporter) -> None:
    import numpy as np

    from amrbridge.config import load_config
    from amrbridge.kinematics.wheels import rolling_gain, rolling_row

    model = load_config(common.config_path(name)).drive.model
    n = model.n_wheels
    rng = np.random.default_rng(7)
    ns, nv = args.scalar_samples, args.vector_samples
    speeds = rng.uniform(-10, 10, size=(max(ns, nv), n))
    twists = np.array([model.project_feasible(t) for t in rng.uniform(-1, 1, size=(ns, 3))])
    steer = None
    if model.steer_indices:
        steer = model.default_steering() + rng.uniform(-0.3, 0.3, size=(ns, len(model.steer_indices)))
    fixed = fixed_geometry(model)
    out: dict[str, list[float]] = {}
    diff_f = diff_i = None
    for _ in range(args.runs):
        fwd = model.forward
        t = time.perf_counter()
        if steer is None:
            scalar_tw = [fwd(speeds[i]).twist for i in range(ns)]
        else:
            scalar_tw = [fwd(speeds[i], steer[i]).twist for i in range(ns)]
        out.setdefault("forward.scalar", []).append(ns / (time.perf_counter() - t))
        inv = model.inverse
        t = time.perf_counter()
        if steer is None:
            scalar_ws = [inv(twists[i]).wheel_speeds for i in range(ns)]
        else:
            scalar_ws = [inv(twists[i], steer[i]).wheel_speeds for i in range(ns)]
        out.setdefault("inverse.scalar", []).append(ns / (time.perf_counter() - t))
        if fixed:
            t = time.perf_counter()
            M = np.column_stack([fwd(e).twist for e in np.eye(n)])  # 3 × n
            tw = speeds[:nv] @ M.T
            out.setdefault("forward.vectorised", []).append(nv / (time.perf_counter() - t))
            diff_f = float(np.max(np.abs(tw[:ns] - np.array(scalar_tw))))
            t = time.perf_counter()
            K = np.array([rolling_row(w) / rolling_gain(w) for w in model.wheels])  # n × 3
            big = np.resize(twists, (nv, 3))
            ws = big @ K.T
            out.setdefault("inverse.vectorised", []).append(nv / (time.perf_counter() - t))
            diff_i = float(np.max(np.abs(ws[:ns] - np.array(scalar_ws))))
    extra = {"drive": name, "wheels": n, "fixed_geometry": fixed}
    for key, vals in out.items():
        note = ""
        if key == "forward.vectorised":
            note = f"max |diff| vs scalar {diff_f:.1e}"
        elif key == "inverse.vectorised":
            note = f"max |diff| vs scalar {diff_i:.1e}"
        kind = key.split(".")[1]
        rep.figure(f"{name}.{key}", vals, "samples/s", **extra,
                   samples=nv if kind == "vectorised" else ns, note=note,
                   max_abs_diff=diff_f if key == "forward.vectorised" else diff_i if key == "inverse.vectorised"
                   else None)
    for d in ("forward", "inverse"):
        if f"{d}.vectorised" in out:
            ratio = [v / s for v, s in zip(out[f"{d}.vectorised"], out[f"{d}.scalar"], strict=True)]
            rep.figure(f"{name}.{d}.speedup", ratio, "x", **extra, note="vectorised / scalar, same run")
    per_call = [1e6 / v for v in out["forward.scalar"]]
    rep.figure(f"{name}.forward.scalar_us", per_call, "us", **extra, note="per call")


def main(argv: list[str] | None = None) -> int:
    p = common.base_parser(__doc__.splitlines()[0], blas_threads=1)
    p.add_argument("--drives", default=",".join(DRIVES))
    p.add_argument("--scalar-samples", type=int, default=None)
    p.add_argument("--vector-samples", type=int, default=None)
    args = p.parse_args(argv)
    common.limit_blas_threads(args.blas_threads or None)
    if args.quick:
        args.runs = args.runs or 1
        args.scalar_samples = args.scalar_samples or 300
        args.vector_samples = args.vector_samples or 3000
    args.runs = args.runs or 5
    args.scalar_samples = args.scalar_samples or 20000
    args.vector_samples = args.vector_samples or 1_000_000
    rep = Reporter("kinematics", args.out)
    for name in args.drives.split(","):
        bench_drive(name, args, rep)
    rep.table("kinematics: samples/s, scalar model calls vs vectorised numpy")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
