"""``amrbridge calibrate``: the drive geometry from measurements.

``calibrate umbmark`` — Borenstein & Feng's UMBmark (:mod:`amrbridge.calibration.umbmark`) for differential
and skid-steer drives. Without offsets on the command line it guides the runs through the running bridge
(commands on ``…/cmd_vel``, the odometry from ``…/pose``, as ``amrbridge cmd`` / ``amrbridge pose``): for
each run, place the robot on the start mark and press Enter; it drives a square of ``--side`` under its
own odometry (``--runs`` clockwise, then as many counter-clockwise) and asks where it really stopped. With
``--cw X,Y`` / ``--ccw X,Y`` (each repeatable: return offsets, true minus odometric end, start frame,
x forward, y left) it only computes. ``--straight X,Y`` (or ``--with-straight`` when guided) adds a
straight run that fixes the common scale of the wheels as well. One JSON line on stdout; ``--yaml FILE``
writes the corrected ``drive:`` section.

``calibrate fit --log LOG --truth POSES.csv`` — least squares of the geometry parameters
(:mod:`amrbridge.calibration.geometry`) so that the odometry of the recorded CAN log, replayed through the
daemon's own feedback path, matches reference poses (``t,x,y,theta`` per line, the log's clock; header
optional). One JSON line with the fit, its standard deviations, the residual before and after.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import math
import sys
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from amrbridge.cli.common import add_config_argument, config_of, float_list, positive_float, print_json

Pose = tuple[float, float, float]
DEFAULT_SIDE = 4.0  # m, the paper's square
DEFAULT_RUNS = 5  # per direction, the paper's
CONTROL_PERIOD = 0.02  # s between commands of the guided runs
AT_REST = 1e-3  # m/s, rad/s: the odometry's twist below this for REST_SAMPLES poses is "stopped"
REST_SAMPLES = 5
STALE_POSE = 0.5  # s: no pose for this long while driving → zero command, the run is aborted


def point(text: str) -> tuple[float, float]:
    """argparse type: ``X,Y`` in metres."""
    values = float_list(text)
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y (two numbers in m), got {text!r}")
    return values[0], values[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from amrbridge.cli.zenoh_client import add_session_arguments

    sub = p.add_subparsers(dest="action", required=True, metavar="{umbmark,fit}")
    u = sub.add_parser("umbmark", help="UMBmark square runs: wheel-diameter ratio and wheelbase (differential, "
                                       "skid steer)", description=__doc__.split("\n\n")[1])
    add_config_argument(u)
    add_session_arguments(u)
    u.add_argument("--side", type=positive_float, default=DEFAULT_SIDE, metavar="M",
                   help=f"side of the square [m] (default {DEFAULT_SIDE:g}, the paper's)")
    u.add_argument("--runs", type=_runs, default=DEFAULT_RUNS, metavar="N",
                   help=f"guided runs per direction (default {DEFAULT_RUNS})")
    u.add_argument("--speed", type=positive_float, default=0.3, metavar="V", help="guided: speed [m/s] (0.3)")
    u.add_argument("--turn-rate", type=positive_float, default=0.5, metavar="W",
                   help="guided: turn rate [rad/s] (0.5)")
    u.add_argument("--cw", type=point, action="append", metavar="X,Y",
                   help="return offset of a clockwise run [m] (repeatable); with --ccw: no driving")
    u.add_argument("--ccw", type=point, action="append", metavar="X,Y",
                   help="return offset of a counter-clockwise run [m] (repeatable)")
    u.add_argument("--straight", type=point, default=None, metavar="X,Y",
                   help="return offset of a straight run of --side [m]: measures the wheels' common scale too")
    u.add_argument("--with-straight", action="store_true", help="guided: also drive the straight run")
    u.add_argument("--yaml", metavar="FILE", default=None, help="write the corrected drive: section as YAML")

    f = sub.add_parser("fit", help="least squares of the drive geometry against reference poses",
                       description=__doc__.split("\n\n")[2])
    add_config_argument(f)
    f.add_argument("--log", required=True, metavar="LOG", help="recorded CAN log (candump .log, .asc, .blf)")
    f.add_argument("--truth", required=True, metavar="POSES.csv", help="reference poses: t,x,y,theta [s, m, rad]")
    f.add_argument("--time-offset", type=_finite, default=0.0, metavar="S",
                   help="added to the reference times to put them on the log's clock [s] (default 0)")
    f.add_argument("--params", default=None, metavar="NAME,…",
                   help="fit only these parameters (default: all of the drive's, see the output's names)")
    f.add_argument("--sigma-position", type=positive_float, default=0.01, metavar="M",
                   help="reference position noise [m], weighs position against heading (0.01)")
    f.add_argument("--sigma-heading", type=positive_float, default=0.01, metavar="RAD",
                   help="reference heading noise [rad] (0.01)")
    f.add_argument("--yaml", metavar="FILE", default=None, help="write the fitted drive: section as YAML")


def _runs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= n <= 100:
        raise argparse.ArgumentTypeError(f"must be within 1…100, got {n}")
    return n


def _finite(text: str) -> float:
    from amrbridge.cli.common import finite_float

    return finite_float(text)


def main(args: argparse.Namespace) -> int:
    return umbmark_main(args) if args.action == "umbmark" else fit_main(args)


# ---------------------------------------------------------------------------------------------- UMBmark
@dataclass(frozen=True)
class Sides:
    """The left and right wheel sets of a differential or skid-steer drive, and their configured separation."""

    left: tuple[str, ...]
    right: tuple[str, ...]
    separation: float


def sides_of(model: Any) -> Sides:
    from amrbridge.cli import UsageError

    left, right, y_left, y_right = [], [], [], []
    for w in model.wheels:
        y = w.l * math.sin(w.alpha)
        if y > 1e-9:
            left.append(w.name)
            y_left.append(y)
        elif y < -1e-9:
            right.append(w.name)
            y_right.append(y)
    if not left or not right:
        raise UsageError("UMBmark needs wheels on both sides of the robot")
    return Sides(tuple(left), tuple(right), sum(y_left) / len(y_left) - sum(y_right) / len(y_right))


def umbmark_main(args: argparse.Namespace) -> int:
    from amrbridge.calibration.geometry import Geometry
    from amrbridge.cli import UsageError
    from amrbridge.kinematics.drives import DriveType

    cfg = config_of(args)
    if cfg.drive.type not in (DriveType.DIFFERENTIAL, DriveType.SKID_STEER):
        raise UsageError(f"calibrate umbmark: needs a differential or skid_steer drive, {cfg.source} has "
                         f"{cfg.drive.type.value} (use calibrate fit)")
    sides = sides_of(cfg.drive.model)
    given = args.cw is not None or args.ccw is not None
    if given and (args.cw is None or args.ccw is None):
        raise UsageError("calibrate umbmark: give both --cw and --ccw offsets (or neither, to drive the runs)")
    if given and args.with_straight:
        raise UsageError("calibrate umbmark: --with-straight drives a run; with given offsets use --straight X,Y")
    if given:
        cw, ccw, straight, straight_side = list(args.cw), list(args.ccw), args.straight, None
        runs: list[dict[str, Any]] = []
    else:
        guided = asyncio.run(guided_runs(args, prompt_ready, prompt_measured))
        cw, ccw, straight, runs = guided.cw, guided.ccw, guided.straight, guided.runs
        straight_side = guided.straight_side
    report = umbmark_report(cfg, sides, cw, ccw, straight, args.side, runs, straight_side)
    if args.yaml:
        geometry = Geometry(cfg)
        corrected = report["corrected"]
        values = [corrected["wheel_separation"] if p.wheel is None else corrected["radius"][p.wheel]
                  for p in geometry.parameters]
        write_yaml(args.yaml, geometry.drive_section(values), f"UMBmark, {len(cw)} + {len(ccw)} runs of "
                                                              f"{args.side:g} m")
        report["yaml"] = args.yaml
    print_json(report)
    return 0


def umbmark_report(cfg: Any, sides: Sides, cw: list, ccw: list, straight: Any, side: float,
                   runs: list[dict[str, Any]], straight_side: float | None = None) -> dict[str, Any]:
    """Everything ``calibrate umbmark`` prints: the offsets' centres of gravity, E_max,syst before and as
    expected after, α, β, E_d, E_b (first order and exact), E_s with a straight run, the corrected geometry."""
    from amrbridge.calibration import umbmark
    from amrbridge.cli import UsageError

    cg_cw, cg_ccw = umbmark.centre_of_gravity(cw), umbmark.centre_of_gravity(ccw)
    try:
        sol = umbmark.solve(cg_cw, cg_ccw, side, sides.separation, straight=straight, straight_side=straight_side)
    except ValueError as exc:
        raise UsageError(f"calibrate umbmark: {exc}") from None
    e = sol.errors
    # after the correction the odometry explains what the model explains: what is left is the misfit
    errors_after = [_sub(cg_cw, umbmark.square_return(e, side, sides.separation, umbmark.Direction.CW)),
                    _sub(cg_ccw, umbmark.square_return(e, side, sides.separation, umbmark.Direction.CCW))]
    radii = {w.name: w.radius for w in cfg.drive.model.wheels}
    corrected = {"radius": {n: radii[n] * e.c_left for n in sides.left} | {n: radii[n] * e.c_right
                                                                            for n in sides.right},
                 "wheel_separation": sides.separation * e.e_b * e.e_s}
    f = sol.first
    return {
        "side": side, "separation": sides.separation, "runs": {"cw": len(cw), "ccw": len(ccw)},
        "cg_cw": list(cg_cw), "cg_ccw": list(cg_ccw),
        "e_max_syst_before": umbmark.e_max_syst(cg_cw, cg_ccw),
        "e_max_syst_after": umbmark.e_max_syst(*errors_after),
        "first_order": {"alpha": f.alpha, "beta": f.beta, "e_d": f.e_d, "e_b": f.e_b},
        "e_d": e.e_d, "e_b": e.e_b, "e_s": e.e_s if straight is not None else None,
        "corrected": corrected,
        "configured": {"radius": {n: radii[n] for n in (*sides.left, *sides.right)},
                       "wheel_separation": sides.separation},
        "measured": runs,
    }


def _sub(a: tuple[float, float], b: tuple[float, ...]) -> tuple[float, float]:
    return a[0] - b[0], a[1] - b[1]


# ---------------------------------------------------------------------------------------------- guided runs
@dataclass
class Guided:
    cw: list[tuple[float, float]]
    ccw: list[tuple[float, float]]
    straight: tuple[float, float] | None
    runs: list[dict[str, Any]]
    straight_side: float | None = None  # how far the odometry says the straight run went [m]


def prompt_ready(name: str) -> None:
    _ask(f"{name}: put the robot on the start mark, facing along the first side; Enter to drive (Ctrl-C aborts) ")


def prompt_measured(name: str, odometry: Pose) -> tuple[float, float]:
    print(f"{name}: the odometry says it stopped at x={odometry[0]:+.4f} y={odometry[1]:+.4f} m "
          f"(start frame: x forward, y left)", file=sys.stderr, flush=True)
    while True:
        text = _ask(f"{name}: measured position of the robot relative to the start mark, X,Y [m]: ")
        try:
            return point(text)
        except argparse.ArgumentTypeError as exc:
            print(f"  {exc}", file=sys.stderr, flush=True)


def _ask(prompt: str) -> str:
    print(prompt, end="", file=sys.stderr, flush=True)
    line = sys.stdin.readline()
    if not line:
        from amrbridge.cli import UsageError

        raise UsageError("calibrate umbmark: no answer on stdin (give the offsets as --cw / --ccw for scripted use)")
    return line.strip()


async def guided_runs(args: argparse.Namespace, ready: Callable[[str], Any],
                      measured: Callable[[str, Pose], Any]) -> Guided:
    """Drive the runs through the bridge; ``ready(name)`` before each run, ``measured(name, odometric end in
    the start frame)`` after it returns where the robot really is (start frame). Either may be a coroutine."""
    from amrbridge.cli.zenoh_client import Declared, open_client, prefix_of

    out = Guided([], [], None, [])
    plan = [("cw", k) for k in range(args.runs)] + [("ccw", k) for k in range(args.runs)]
    if args.with_straight:
        plan.append(("straight", 0))
    loop = asyncio.get_running_loop()
    session = Declared(await asyncio.to_thread(open_client, args))
    robot = None
    try:
        robot = RobotLink(session, prefix_of(args), loop)
        for kind, k in plan:
            name = kind if kind == "straight" else f"{kind} run {k + 1}/{args.runs}"
            await _maybe(ready(name))
            await robot.first_pose()
            start = robot.pose
            if kind == "straight":
                await robot.straight(start, args.side, args.speed)
            else:
                await robot.square(start, args.side, 1 if kind == "ccw" else -1, args.speed, args.turn_rate)
            end = relative(start, robot.pose)
            true_end = await _maybe(measured(name, end))
            offset = (true_end[0] - end[0], true_end[1] - end[1])
            out.runs.append({"run": name, "odometry": list(end), "measured": list(true_end), "offset": list(offset)})
            if kind == "straight":
                out.straight, out.straight_side = offset, end[0]
            else:
                (out.cw if kind == "cw" else out.ccw).append(offset)
    finally:
        if robot is not None:  # whatever ended the runs (an error, Ctrl-C): the last command is a zero
            robot.halt()
        session.close()
    return out


async def _maybe(value: Any) -> Any:
    return await value if isinstance(value, Awaitable) else value


def relative(a: Pose, b: Pose) -> Pose:
    """Pose b in the frame of pose a (a⁻¹ · b)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return c * dx + s * dy, -s * dx + c * dy, _wrap(b[2] - a[2])


def compose(a: Pose, b: Pose) -> Pose:
    """a · b."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], _wrap(a[2] + b[2])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class RobotLink:
    """The bridge seen from a Zenoh client: the latest odometric pose and twist, and velocity commands.

    The guided runs close the loop on the odometry itself (that is what UMBmark measures): each leg drives
    to where the odometry puts the next corner of the ideal square (speed ∝ √(remaining distance), a small
    heading and cross-track correction), each corner turns on the spot to the ideal heading, and the robot
    is brought to rest (odometry twist ≈ 0) before the next segment."""

    DECEL, DECEL_TURN = 0.5, 2.0  # m/s², rad/s² planned for the approach (the bridge's limits still apply)
    V_MIN, W_MIN = 0.01, 0.02  # m/s, rad/s: creeping speed at the end of a segment
    K_HEADING, K_CROSS, W_CORR = 2.0, 2.0, 0.3

    def __init__(self, session: Any, prefix: str, loop: asyncio.AbstractEventLoop) -> None:
        import zenoh

        from amrbridge.cli.zenoh_client import to_loop

        self.pose: Pose = (0.0, 0.0, 0.0)
        self.twist = (0.0, 0.0, 0.0)
        self._loop = loop
        self._rx = -math.inf  # loop time of the last valid pose
        self._have_pose = asyncio.Event()
        self._pub = session.keep(session.session.declare_publisher(
            f"{prefix}/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON))
        session.keep(session.session.declare_subscriber(f"{prefix}/pose", to_loop(loop, self.on_pose)))
        self.prefix = prefix

    @property
    def has_pose(self) -> bool:
        return self._have_pose.is_set()

    def on_pose(self, data: bytes, encoding: str, delete: bool) -> None:
        """A ``…/pose`` sample (on the loop): kept if it is the bridge's JSON with finite numbers."""
        from amrbridge.cli.pose_cmd import parse_json

        value = None if delete else parse_json(data, encoding, dict)
        try:
            pose = tuple(float(value[k]) for k in ("x", "y", "theta"))  # type: ignore[index]
            twist = tuple(float(value[k]) for k in ("vx", "vy", "wz"))  # type: ignore[index]
        except (TypeError, KeyError, ValueError):
            return
        if all(map(math.isfinite, pose + twist)):
            self.pose, self.twist = pose, twist  # type: ignore[assignment]
            self._rx = self._loop.time()
            self._have_pose.set()

    async def first_pose(self, timeout: float = 10.0) -> None:
        from amrbridge.errors import LinkError

        try:
            await asyncio.wait_for(self._have_pose.wait(), timeout)
        except TimeoutError:
            raise LinkError(f"no pose on {self.prefix}/pose within {timeout:g} s: is the bridge running?") from None

    def command(self, vx: float, wz: float) -> None:
        """Publish a command, but only a zero one unless the odometry is fresh (a stale pose stream would
        leave the robot driving on a command nobody checks any more).

        Raises:
            LinkError: no pose for :data:`STALE_POSE` s (after sending a zero command).
        """
        if (vx or wz) and self._loop.time() - self._rx > STALE_POSE:
            self.halt()
            from amrbridge.errors import LinkError

            raise LinkError(f"no pose on {self.prefix}/pose for {STALE_POSE:g} s while driving: run aborted, "
                            "robot stopped")
        self._pub.put(json.dumps({"vx": vx, "vy": 0.0, "wz": wz}))

    def halt(self) -> None:
        """Zero commands (three: one lost sample does not keep the robot moving until the bridge's timeout)."""
        for _ in range(3):
            self._pub.put(json.dumps({"vx": 0.0, "vy": 0.0, "wz": 0.0}))

    async def rest(self, timeout: float = 10.0) -> None:
        """Zero commands until the odometry's twist has been ≈ 0 for a few poses."""
        still = 0
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while still < REST_SAMPLES and loop.time() < end:
            self.command(0.0, 0.0)
            await asyncio.sleep(CONTROL_PERIOD)
            still = still + 1 if max(map(abs, self.twist)) < AT_REST else 0

    def _deadline(self, nominal: float):
        """A check that raises (after a zero command) once a segment took 3× its nominal time + 10 s: a robot
        that does not get there (blocked, e-stopped) is not pushed on for ever."""
        end = self._loop.time() + 3.0 * nominal + 10.0

        def check() -> None:
            if self._loop.time() > end:
                self.halt()
                from amrbridge.errors import LinkError

                raise LinkError("the robot did not reach the end of a segment in time (blocked? e-stop?): run "
                                "aborted, robot stopped")

        return check

    async def leg(self, frame: Pose, length: float, speed: float) -> None:
        """Drive along the x axis of ``frame`` (odometric) until x = length."""
        late = self._deadline(length / speed)
        while True:
            late()
            x, y, th = relative(frame, self.pose)
            remaining = length - x
            if remaining <= 0:
                break
            v = min(speed, max(self.V_MIN, math.sqrt(2 * self.DECEL * remaining)))
            w = max(-self.W_CORR, min(self.W_CORR, -self.K_HEADING * th - self.K_CROSS * y))
            self.command(v, w)
            await asyncio.sleep(CONTROL_PERIOD)
        await self.rest()

    async def turn(self, heading: float, sign: int, rate: float) -> None:
        """Turn on the spot (direction ``sign``) to the odometric ``heading``."""
        late = self._deadline((math.pi / 2) / rate)
        while True:
            late()
            remaining = sign * _wrap(heading - self.pose[2])
            if remaining <= 0:
                break
            w = min(rate, max(self.W_MIN, math.sqrt(2 * self.DECEL_TURN * remaining)))
            self.command(0.0, sign * w)
            await asyncio.sleep(CONTROL_PERIOD)
        await self.rest()

    async def square(self, start: Pose, side: float, sign: int, speed: float, rate: float) -> None:
        corner = start
        for _ in range(4):
            await self.leg(corner, side, speed)
            corner = compose(corner, (side, 0.0, sign * math.pi / 2))
            await self.turn(corner[2], sign, rate)

    async def straight(self, start: Pose, side: float, speed: float) -> None:
        await self.leg(start, side, speed)


# ---------------------------------------------------------------------------------------------- fit
def read_truth(path: str | Path, time_offset: float = 0.0) -> Any:
    """Reference poses from a CSV file (``t,x,y,theta`` per row, an optional header): an (n × 4) array,
    times + ``time_offset``, sorted check included.

    Raises:
        UsageError: unreadable file, a row that is not four finite numbers (names file:line), times not
        increasing, fewer than 3 rows.
    """
    import numpy as np

    from amrbridge.cli import UsageError

    rows: list[list[float]] = []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            for line_no, row in enumerate(csv.reader(f), 1):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    values = [float(v) for v in row]
                except ValueError:
                    if not rows and line_no == 1:
                        continue  # a header
                    raise UsageError(f"{path}:{line_no}: expected t,x,y,theta numbers, got {','.join(row)!r}") from None
                if len(values) != 4 or not all(map(math.isfinite, values)):
                    raise UsageError(f"{path}:{line_no}: expected four finite numbers t,x,y,theta, got "
                                     f"{','.join(row)!r}")
                if rows and values[0] <= rows[-1][0]:
                    raise UsageError(f"{path}:{line_no}: time {values[0]} does not increase")
                rows.append(values)
    except OSError as exc:
        raise UsageError(f"--truth {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"--truth {path}: not a text file") from None
    if len(rows) < 3:
        raise UsageError(f"{path}: {len(rows)} reference poses; need at least 3")
    a = np.array(rows)
    a[:, 0] += time_offset
    return a


def read_log(path: Path) -> list:
    """Every frame of a CAN log (python-can's ``LogReader``: format by suffix, ``.gz`` allowed)."""
    import can

    from amrbridge.cli import UsageError

    if not path.is_file():
        raise UsageError(f"--log {path}: no such file")
    try:
        with can.LogReader(path) as reader:
            return list(reader)
    except Exception as exc:  # unknown suffix (ValueError), OSError, whatever a reader's parser hits
        raise UsageError(f"--log {path}: cannot read the log ({type(exc).__name__}: {exc})") from None


def replay_trajectory(frames: list, protocol: Any, cfg: Any, model: Any) -> tuple:
    """(t, x, y, θ) of the odometry of ``frames`` for ``model``: the daemon's feedback path
    (:func:`amrbridge.replay.replay`). The fit's only dependency on the replay."""
    from amrbridge.replay import replay

    r = replay(frames, protocol, model, cfg.drive.odometry.integration, max_speed=cfg.control.max_feedback_speed)
    return r.t, r.x, r.y, r.theta


def fit_main(args: argparse.Namespace) -> int:
    import numpy as np

    from amrbridge.calibration.fit import FitResult, levenberg_marquardt, pose_residuals
    from amrbridge.calibration.geometry import Geometry
    from amrbridge.can.protocol import compile_protocol
    from amrbridge.cli import UsageError
    from amrbridge.errors import ConfigError

    cfg = config_of(args)
    geometry = Geometry(cfg)
    names = list(geometry.names)
    chosen = names if args.params is None else [n.strip() for n in args.params.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in names]
    if unknown or not chosen:
        raise UsageError(f"--params: unknown parameter {unknown[0] if unknown else '(none)'!r} "
                         f"(this drive's: {', '.join(names)})")
    index = [names.index(n) for n in chosen]
    truth = read_truth(args.truth, args.time_offset)
    path = Path(args.log)
    frames = read_log(path)
    if not frames:
        raise UsageError(f"{path}: no CAN frames in the log")
    protocol = compile_protocol(cfg.protocol)
    p0 = np.array(geometry.values)

    def values_of(u: np.ndarray) -> np.ndarray:
        v = p0.copy()
        v[index] *= 1.0 + u
        return v

    def residuals(u: np.ndarray) -> np.ndarray:
        try:
            model = geometry.build(values_of(u))
        except ConfigError:  # e.g. a negative radius tried by a wild step: no valid drive there
            return np.full(3 * len(truth), np.inf)
        t, x, y, th = replay_trajectory(frames, protocol, cfg, model)
        return pose_residuals(t, x, y, th, truth, sigma_position=args.sigma_position,
                              sigma_heading=args.sigma_heading)

    try:
        r0 = residuals(np.zeros(len(index)))
        lm = levenberg_marquardt(residuals, len(index))
    except ValueError as exc:
        raise UsageError(f"calibrate fit: {exc}") from None
    sp, sh = args.sigma_position, args.sigma_heading

    def split(r: np.ndarray) -> tuple[float, float]:
        r = r.reshape(-1, 3)
        return float(np.sqrt(np.mean(r[:, :2] ** 2) * 2) * sp), float(np.sqrt(np.mean(r[:, 2] ** 2)) * sh)

    result = FitResult.from_lm(chosen, p0[index], lm, split, r0, len(r0) // 3)
    report = fit_report(result)
    if args.yaml:
        write_yaml(args.yaml, geometry.drive_section(values_of(lm.u)), f"calibrate fit on {path.name}")
        report["yaml"] = args.yaml
    print_json(report)
    return 0


def fit_report(result: Any) -> dict[str, Any]:
    lm = result.lm
    params = {}
    for i, name in enumerate(result.names):
        p0, v = result.initial[i], result.values[i]
        params[name] = {"configured": p0, "fitted": v, "std": result.std[i], "change": v / p0 - 1.0,
                        "observable": result.observable[i]}
    unobservable = [{n: round(float(c), 6) for n, c in zip(result.names, row, strict=True) if abs(c) > 1e-6}
                    for row in lm.null_space]
    return {"parameters": params, "rms_position": result.rms_position, "rms_heading": result.rms_heading,
            "initial_rms_position": result.initial_rms_position, "initial_rms_heading": result.initial_rms_heading,
            "samples": result.samples, "chi2_dof": lm.sigma2, "iterations": lm.iterations,
            "evaluations": lm.evaluations, "converged": lm.converged, "unobservable": unobservable,
            "covariance": [[float(c) for c in row] for row in result.covariance]}


# ---------------------------------------------------------------------------------------------- output
def write_yaml(path: str, drive: dict[str, Any], what: str) -> None:
    """``drive:`` as a YAML document to merge into the robot's file."""
    import yaml

    from amrbridge.cli import UsageError

    text = f"# amrbridge calibrate: {what}\n" + yaml.safe_dump({"drive": drive}, sort_keys=False)
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"--yaml {path}: {exc.strerror or exc}") from None
