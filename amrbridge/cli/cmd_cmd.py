"""``amrbridge cmd``: publish a velocity command on ``<prefix>/cmd_vel`` for a while, then one zero command.

::

    amrbridge cmd --vx 0.2 --wz 0.5 --for 2 --rate 20     # 40 samples over 2 s, then {"vx":0,"vy":0,"wz":0}
    amrbridge cmd --vx 0.2 --cdr                          # geometry_msgs/msg/Twist CDR, application/cdr
    amrbridge cmd --estop | --clear-estop                 # one sample on <prefix>/estop

Samples go out on a fixed grid ``start + k/rate`` (loop.time(), no drift), ``ceil(rate × for)`` of them;
the zero follows at ``start + for``. Ctrl-C (SIGINT) or SIGTERM stops early: the zero is still sent, exit 0.
One JSON line on stdout summarizes what was sent and the bridge's verdict, read from its ``…/status``
counters before and after (:class:`amrbridge.client.Verdict`): ``accepted`` (exit 0), ``refused`` by reason,
``bad``, ``estop`` (exit 1 with one line on stderr saying why), ``unmatched`` (nobody subscribed: a warning,
exit 1, or 0 with ``--allow-unmatched``), ``unknown`` (nothing answers ``…/status``: a warning, exit 0).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from typing import TYPE_CHECKING, Any

from amrbridge.cli.common import finite_float, positive_float, print_json
from amrbridge.cli.zenoh_client import add_session_arguments, prefix_of, run, stop_on_signals

if TYPE_CHECKING:
    from amrbridge.client import Verdict

DEFAULT_RATE = 20.0
DEFAULT_FOR = 1.0
MAX_RATE = 1000.0
ESTOP_PAYLOAD = {"estop": True}  # any sample engages the bridge's latched e-stop
CLEAR_PAYLOAD = {"clear": True}  # the only payload that clears it
MATCH_WAIT = 0.5  # s: how long to wait to learn whether anything subscribes
VERDICT_WAIT = 1.0  # s: how long the bridge's status may take to show the e-stop (or its clearing)
STATUS_WAIT = 1.0  # s: the …/status query before the first command


def rate_hz(text: str) -> float:
    v = positive_float(text)
    if v > MAX_RATE:
        raise argparse.ArgumentTypeError(f"must be <= {MAX_RATE:g} Hz: {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--vx", type=finite_float, default=None, metavar="V", help="forward speed [m/s] (default 0)")
    p.add_argument("--vy", type=finite_float, default=None, metavar="V", help="lateral speed [m/s] (default 0)")
    p.add_argument("--wz", type=finite_float, default=None, metavar="W", help="yaw rate [rad/s] (default 0)")
    p.add_argument("--for", dest="duration", type=positive_float, default=None, metavar="S",
                   help=f"how long to publish [s], > 0 (default {DEFAULT_FOR:g})")
    p.add_argument("--rate", type=rate_hz, default=None, metavar="HZ",
                   help=f"samples per second, 0 < HZ <= {MAX_RATE:g} (default {DEFAULT_RATE:g})")
    p.add_argument("--cdr", action="store_true",
                   help="send geometry_msgs/msg/Twist CDR (application/cdr) instead of JSON")
    p.add_argument("--allow-unmatched", action="store_true",
                   help="exit 0 even when nothing subscribes (default: exit 1)")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--estop", action="store_true", help="publish one e-stop sample and exit")
    stop.add_argument("--clear-estop", action="store_true", help='publish {"clear": true} on …/estop and exit')


def main(args: argparse.Namespace) -> int:
    from amrbridge.cli import UsageError

    if args.estop or args.clear_estop:
        given = [flag for flag, value in (("--vx", args.vx), ("--vy", args.vy), ("--wz", args.wz),
                                          ("--for", args.duration), ("--rate", args.rate),
                                          ("--cdr", args.cdr or None)) if value is not None]
        if given:
            raise UsageError(f"{'--estop' if args.estop else '--clear-estop'} cannot be combined with "
                             f"{', '.join(given)}")
        return run(_estop(args))
    return run(_stream(args))


def _client(args: argparse.Namespace) -> Any:
    from amrbridge.client import RobotClient

    return RobotClient(list(args.connect or ()), prefix=prefix_of(args), zenoh_config=args.zenoh_config,
                       warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True))


def _report(summary: dict[str, Any], verdict: Verdict, args: argparse.Namespace, key: str) -> int:
    """The summary line, the verdict on stderr when it is not a plain success; exit 1 when nothing was
    accepted or nobody subscribed (unless --allow-unmatched)."""
    print_json({**summary, "matched": verdict.outcome != "unmatched", "verdict": verdict.as_dict()})
    if verdict.outcome == "unmatched":
        print(f"warning: nothing subscribes to {key} (bridge not running, another prefix, or an ACL hides it)",
              file=sys.stderr, flush=True)
        return 0 if args.allow_unmatched else 1
    if verdict.outcome == "unknown":
        print(f"warning: {verdict.describe()}", file=sys.stderr, flush=True)
        return 0
    if not verdict.ok:
        print(f"error: {verdict.describe()}", file=sys.stderr, flush=True)
        return 1
    return 0


def _estopped(status: dict[str, Any] | None) -> bool:
    return bool(status and ((status.get("checks") or {}).get("estop") or status.get("state") == "estop"))


async def _estop(args: argparse.Namespace) -> int:
    from amrbridge.client import Verdict

    body = ESTOP_PAYLOAD if args.estop else CLEAR_PAYLOAD
    async with _client(args) as robot:
        key = robot.key("estop")
        await (robot.estop() if args.estop else robot.clear_estop())  # first, without waiting for anything
        matched = await robot.matched("estop", MATCH_WAIT)
        after = await robot.status() if matched else None
        deadline = asyncio.get_running_loop().time() + VERDICT_WAIT
        while after is not None and _estopped(after) != bool(args.estop) \
                and asyncio.get_running_loop().time() < deadline:  # the snapshot is the loop's: it may lag
            await asyncio.sleep(0.05)
            after = await robot.status()
    summary = {"key": key, "encoding": "application/json", "payload": body}
    if not matched:
        return _report(summary, Verdict.between(None, None, 0, matched=False), args, key)
    estopped = _estopped(after)
    state = None if after is None else after.get("state")
    outcome = "unknown" if after is None else ("estop" if estopped else "accepted")
    verdict = Verdict(outcome, 0, state=state, state_reason=None if after is None else after.get("state_reason"))
    print_json({**summary, "matched": True, "verdict": verdict.as_dict()})
    if after is None:
        print(f"warning: {verdict.describe()}", file=sys.stderr, flush=True)
    elif estopped != bool(args.estop):  # e-stop did not latch, or the clear did not release it
        print(f"error: the bridge is {state} after the sample", file=sys.stderr, flush=True)
        return 1
    return 0


async def _stream(args: argparse.Namespace) -> int:
    from amrbridge.messages import encode_json, encode_twist_cdr

    vx, vy, wz = (float(v or 0.0) for v in (args.vx, args.vy, args.wz))
    rate = args.rate or DEFAULT_RATE
    duration = args.duration or DEFAULT_FOR
    if args.cdr:
        enc_name = "application/cdr"
        payload, zero = encode_twist_cdr(vx, vy, wz), encode_twist_cdr(0.0, 0.0, 0.0)
    else:
        enc_name = "application/json"
        payload = encode_json({"vx": vx, "vy": vy, "wz": wz})
        zero = encode_json({"vx": 0.0, "vy": 0.0, "wz": 0.0})
    # ceil with a little slack so that 20 Hz × 1 s is 20 samples, not 21 from float noise
    n = rate * duration - 1e-9
    total = max(1, math.ceil(n)) if math.isfinite(n) else sys.maxsize  # --for 1e308: until Ctrl-C
    period = 1.0 / rate

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    sent = 0
    with stop_on_signals(loop, stop):
        async with _client(args) as robot:
            key = robot.key("cmd_vel")
            pub = robot.publisher("cmd_vel", args.cdr)
            before = await robot.status(STATUS_WAIT) if await robot.matched("cmd_vel", MATCH_WAIT) else None
            start = loop.time()
            end = start + duration
            k = 0
            while not stop.is_set() and k < total:
                pub.put(payload)
                sent += 1
                k += 1
                now = loop.time()
                if start + k * period < now - period:  # fell behind by more than a period: skip, no burst
                    k = max(k, math.floor((now - start) / period) + 1)
                due = end if k >= total else min(start + k * period, end)
                if due > now:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), due - now)
            pub.put(zero)
            elapsed = loop.time() - start
            matched = bool(pub.matching_status.matching)
            verdict = await robot.verdict(before, sent, matched=matched)
    summary = {"key": key, "encoding": enc_name, "command": {"vx": vx, "vy": vy, "wz": wz}, "rate": rate,
               "for": duration, "sent": sent, "zero": True, "interrupted": stop.is_set(),
               "elapsed": round(elapsed, 3)}
    return _report(summary, verdict, args, key)
