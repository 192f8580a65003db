"""``amrbridge view``: a live view of a robot in Foxglove (pose, path, wheel speeds, status).

Subscribes to the bridge's ``…/pose``, ``…/wheels`` and ``…/status`` (a :class:`~amrbridge.client.RobotClient`)
and serves them on a Foxglove WebSocket server (foxglove-sdk, ``pip install 'amrbridge[view]'``) on
``ws://127.0.0.1:8765``: open it in Foxglove with *Open connection → Foxglove WebSocket*. Topics and the
layout to set up: README "Live view". Runs until Ctrl-C / SIGTERM or ``--duration``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from typing import Any

from amrbridge.cli.common import positive_float
from amrbridge.cli.zenoh_client import add_session_arguments, prefix_of, run, stop_on_signals

DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket connection


def port_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be within 0…65535: {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT,
                   help=f"Foxglove WebSocket port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the Foxglove server listens on (default 127.0.0.1: this machine only)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds")


def main(args: argparse.Namespace) -> int:
    from amrbridge.cli import UsageError

    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise UsageError("view needs the foxglove-sdk package: pip install 'amrbridge[view]'") from None
    return run(_serve(args))


async def _forward(it: Any, feed: Any) -> None:
    async for value in it:
        feed(value)


async def _serve(args: argparse.Namespace) -> int:
    from amrbridge.client import RobotClient, is_loopback
    from amrbridge.view.foxglove_view import LiveView

    warn = lambda m: print(f"warning: {m}", file=sys.stderr, flush=True)  # noqa: E731
    if not is_loopback(f"tcp/{args.host}:1" if ":" not in args.host else f"tcp/[{args.host}]:1"):
        warn(f"the Foxglove server listens on {args.host}: anyone who reaches it sees the robot (no access control)")
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    with stop_on_signals(loop, stop):
        async with RobotClient(list(args.connect or ()), prefix=prefix_of(args), zenoh_config=args.zenoh_config,
                               warn=warn) as robot:
            try:
                view = LiveView(host=args.host, port=args.port, name=f"amrbridge {robot.prefix}")
            except Exception as exc:  # foxglove: port taken, bad address
                from amrbridge.cli import UsageError

                raise UsageError(f"--port {args.port}: cannot start the Foxglove server: {exc}") from None
            try:
                print(f"view: {robot.prefix} → Foxglove at {view.url} (Open connection → Foxglove WebSocket)",
                      file=sys.stderr, flush=True)
                status = await robot.status()
                if status is not None:
                    view.on_status(status)
                tasks = [asyncio.ensure_future(_forward(robot.poses(), view.on_pose)),
                         asyncio.ensure_future(_forward(robot.wheels(), view.on_wheels)),
                         asyncio.ensure_future(_forward(robot.samples("status", dict), view.on_status))]
                try:
                    waiter = asyncio.ensure_future(stop.wait())
                    await asyncio.wait([waiter, *tasks], timeout=args.duration,
                                       return_when=asyncio.FIRST_COMPLETED)
                    waiter.cancel()
                finally:
                    for t in tasks:
                        t.cancel()
                    for t in tasks:
                        with contextlib.suppress(asyncio.CancelledError):
                            await t
            finally:
                view.close()
    return 0
