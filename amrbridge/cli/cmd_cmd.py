"""``amrbridge cmd``: publish a velocity command on ``<prefix>/cmd_vel`` for a while, then one zero command.

::

    amrbridge cmd --vx 0.2 --wz 0.5 --for 2 --rate 20     # 40 samples over 2 s, then {"vx":0,"vy":0,"wz":0}
    amrbridge cmd --vx 0.2 --cdr                          # geometry_msgs/msg/Twist CDR, application/cdr
    amrbridge cmd --estop | --clear-estop                 # one sample on <prefix>/estop

Samples go out on a fixed grid ``start + k/rate`` (loop.time(), no drift), ``ceil(rate × for)`` of them;
the zero follows at ``start + for``. Ctrl-C (SIGINT) or SIGTERM stops early: the zero is still sent, exit 0.
On success one JSON line on stdout summarizes what was sent; ``"matched": false`` (and a warning line on
stderr, exit still 0) says that no subscriber was known for the key: nobody heard it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys

from amrbridge.cli.common import finite_float, positive_float, print_json
from amrbridge.cli.zenoh_client import Declared, add_session_arguments, open_client, prefix_of, run, stop_on_signals

DEFAULT_RATE = 20.0
DEFAULT_FOR = 1.0
MAX_RATE = 1000.0
ESTOP_PAYLOAD = {"estop": True}  # any sample engages the bridge's latched e-stop
CLEAR_PAYLOAD = {"clear": True}  # the only payload that clears it
MATCH_WAIT = 0.5  # s: after an e-stop sample, how long to wait to learn whether anything subscribes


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


async def _estop(args: argparse.Namespace) -> int:
    import zenoh

    from amrbridge.messages import encode_json

    body = ESTOP_PAYLOAD if args.estop else CLEAR_PAYLOAD
    key = f"{prefix_of(args)}/estop"
    loop = asyncio.get_running_loop()
    out = Declared(await asyncio.to_thread(open_client, args))
    try:
        pub = out.keep(out.session.declare_publisher(
            key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME, express=True))
        pub.put(encode_json(body))  # first, without waiting for anything
        deadline = loop.time() + MATCH_WAIT
        while not (matched := pub.matching_status.matching) and loop.time() < deadline:
            await asyncio.sleep(0.005)  # only to report whether anyone subscribes; the sample is out
    finally:
        out.close()
    print_json({"key": key, "encoding": "application/json", "payload": body, "matched": matched})
    if not matched:
        _warn_unmatched(key)
    return 0


def _warn_unmatched(key: str) -> None:
    print(f"warning: nothing subscribes to {key} (bridge not running, another prefix, or an ACL hides it)",
          file=sys.stderr, flush=True)


async def _stream(args: argparse.Namespace) -> int:
    import zenoh

    from amrbridge.messages import encode_json, encode_twist_cdr

    vx, vy, wz = (float(v or 0.0) for v in (args.vx, args.vy, args.wz))
    rate = args.rate or DEFAULT_RATE
    duration = args.duration or DEFAULT_FOR
    if args.cdr:
        encoding, enc_name = zenoh.Encoding.APPLICATION_CDR, "application/cdr"
        payload, zero = encode_twist_cdr(vx, vy, wz), encode_twist_cdr(0.0, 0.0, 0.0)
    else:
        encoding, enc_name = zenoh.Encoding.APPLICATION_JSON, "application/json"
        payload = encode_json({"vx": vx, "vy": vy, "wz": wz})
        zero = encode_json({"vx": 0.0, "vy": 0.0, "wz": 0.0})
    key = f"{prefix_of(args)}/cmd_vel"
    # ceil with a little slack so that 20 Hz × 1 s is 20 samples, not 21 from float noise
    n = rate * duration - 1e-9
    total = max(1, math.ceil(n)) if math.isfinite(n) else sys.maxsize  # --for 1e308: until Ctrl-C
    period = 1.0 / rate

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    sent = 0
    with stop_on_signals(loop, stop):
        out = Declared(await asyncio.to_thread(open_client, args))
        try:
            pub = out.keep(out.session.declare_publisher(
                key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK))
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
            matched = pub.matching_status.matching
        finally:
            out.close()
    print_json({"key": key, "encoding": enc_name, "command": {"vx": vx, "vy": vy, "wz": wz}, "rate": rate,
                "for": duration, "sent": sent, "zero": True, "interrupted": stop.is_set(),
                "elapsed": round(elapsed, 3), "matched": matched})
    if not matched:
        _warn_unmatched(key)
    return 0

