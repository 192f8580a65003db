"""``amrbridge run``: the bridge service (the systemd unit's ExecStart, and ``make run``)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from amrbridge.cli.common import add_config_argument, config_of

log = logging.getLogger("amrbridge.run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--sim", action="store_true",
                   help="run the drive firmware simulator in-process (always on without --config)")
    p.add_argument("--quiet", "-q", action="store_true", help="no status line every second")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    p.add_argument("--record-can", metavar="FILE", default=None,  # recording hook (issue 14)
                   help="write every frame on the bus to FILE (candump .log, .asc, .blf by suffix)")


async def serve(args: argparse.Namespace) -> int:
    from amrbridge.service import Bridge

    cfg = config_of(args)
    simulate = args.sim or args.config is None

    def line(text: str) -> None:
        print(text, flush=True)

    bridge = Bridge(cfg, simulate=simulate, status_line=None if args.quiet else line)
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:  # the journal says why the service went (at the default level)
        log.warning("%s: shutting down (state %s)", sig.name, bridge.state.value)
        bridge.stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig)
    async with _recording(args, cfg), bridge:  # recording hook (issue 14): opened before, closed after the bridge
        if not args.quiet:
            print(f"amrbridge: {cfg.drive.type.value} robot '{cfg.robot.name}' on {cfg.can.interface}:"
                  f"{cfg.can.channel}{' with the built-in firmware simulator' if simulate else ''}; "
                  f"zenoh {cfg.zenoh.mode} {', '.join(cfg.zenoh.listen) or '-'}, keys {cfg.key_prefix}/*; "
                  f"Ctrl-C to stop", flush=True)
        await bridge.run()
    log.warning("stopped: zero setpoints sent, Zenoh and the bus closed")
    return 0


def _recording(args: argparse.Namespace, cfg):
    """``--record-can``: the raw traffic of the bridge's channel (amrbridge/can/recorder.py), else nothing."""
    import contextlib

    if args.record_can is None:
        return contextlib.nullcontext()
    from amrbridge.can.recorder import CanRecorder

    return CanRecorder(args.record_can, cfg.can)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return asyncio.run(serve(args))
