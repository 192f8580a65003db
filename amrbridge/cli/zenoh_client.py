"""The Zenoh side shared by the client CLIs (``amrbridge pose``, ``amrbridge cmd``).

* flags: ``--robot NAME`` | ``--prefix KEY``, ``--connect ENDPOINT``
  (repeatable; a warning when not loopback and unauthenticated),
  ``--zenoh-config FILE`` (the user's own json5, merged through :func:`~amrbridge.transport.build_config`);
* one client session: client mode, listening nowhere, multicast scouting off (unless the user's file
  turns it on), connecting to ``tcp/127.0.0.1:7447`` unless told otherwise;
* handing Zenoh callbacks over to the asyncio loop (copy the bytes, ``call_soon_threadsafe``, nothing else);
* SIGINT/SIGTERM as an :class:`asyncio.Event` (main thread only; elsewhere Ctrl-C stays a KeyboardInterrupt).

Nothing here imports zenoh at module level: ``amrbridge --help`` and the other subcommands stay fast.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amrbridge.client import DEFAULT_CONNECT
from amrbridge.errors import ConfigError, LinkError

_ROBOT_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")  # the same rule as robot.name in the YAML
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


# --------------------------------------------------------------------------- flags

def robot_name(text: str) -> str:
    """argparse type for ``--robot``: letters, digits, ``_`` or ``-`` (the key prefix is ``amr/<name>``)."""
    if not _ROBOT_NAME.match(text):
        raise argparse.ArgumentTypeError(f"{text!r}: must be letters, digits, '_' or '-'")
    return text


def key_prefix(text: str) -> str:
    """argparse type for ``--prefix``: a plain zenoh key, no wildcards, no leading/trailing ``/``."""
    from amrbridge.transport.zenoh_config import check_key_prefix

    try:
        return check_key_prefix(text, path="--prefix")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.reason) from None


def endpoint(text: str) -> str:
    """argparse type for ``--connect``: any well-formed endpoint (not port 0); a non-loopback one without
    authentication gets a warning when the session opens (:func:`amrbridge.client.client_config`)."""
    from amrbridge.transport.zenoh_config import parse_endpoint

    try:
        return parse_endpoint(text, path="--connect", listen=False)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.reason) from None


def existing_file(text: str) -> Path:
    path = Path(text).expanduser()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return path


def add_session_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group()
    who.add_argument("--robot", type=robot_name, default=None, metavar="NAME",
                     help="robot name; keys are amr/NAME/… (default r1)")
    who.add_argument("--prefix", type=key_prefix, default=None, metavar="KEY",
                     help="key prefix of the bridge, e.g. amr/r1 (instead of --robot)")
    p.add_argument("--connect", type=endpoint, action="append", default=None, metavar="ENDPOINT",
                   help=f"router/bridge endpoint, repeatable (default {DEFAULT_CONNECT}; with --zenoh-config: "
                        "the file's connect endpoints); not loopback and no authentication: a warning")
    p.add_argument("--zenoh-config", type=existing_file, default=None, metavar="FILE",
                   help="your own zenoh json5 config (mode is forced to client, listen to none)")


def prefix_of(args: argparse.Namespace) -> str:
    if args.prefix is not None:
        return args.prefix
    return f"amr/{args.robot or 'r1'}"


def endpoints_label(args: argparse.Namespace) -> str:
    if args.connect:
        return ", ".join(args.connect)
    return f"{args.zenoh_config}" if args.zenoh_config is not None else DEFAULT_CONNECT


# --------------------------------------------------------------------------- session

def client_config(args: argparse.Namespace) -> Any:
    """The ``zenoh.Config`` for the flags: client mode, listen nowhere, no multicast (see amrbridge.client)."""
    from amrbridge.client import client_config as build

    return build(list(args.connect or ()), args.zenoh_config,
                 lambda m: print(f"warning: {m}", file=sys.stderr, flush=True))


def open_client(args: argparse.Namespace) -> Any:
    """Open the client session (blocking, a few ms); :class:`LinkError` naming what went wrong."""
    from amrbridge.client import open_client_session

    return open_client_session(client_config(args))


@dataclass
class Declared:
    """A session and what was declared on it; :meth:`close` undeclares in reverse and closes (twice is safe)."""

    session: Any
    entities: list[Any] = field(default_factory=list)

    def keep(self, entity: Any) -> Any:
        self.entities.append(entity)
        return entity

    def close(self) -> None:
        while self.entities:
            entity = self.entities.pop()
            with contextlib.suppress(Exception):
                entity.undeclare()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None


def to_loop(loop: asyncio.AbstractEventLoop,
            handler: Callable[[bytes, str, bool], None]) -> Callable[[Any], None]:
    """A subscriber callback (Zenoh thread) that copies ``(payload, encoding, is_delete)`` into *loop*."""
    import zenoh

    def cb(sample: Any) -> None:
        data = sample.payload.to_bytes()
        args = (data, str(sample.encoding), sample.kind == zenoh.SampleKind.DELETE)
        with contextlib.suppress(RuntimeError):  # the loop is already closed: we are shutting down
            loop.call_soon_threadsafe(handler, *args)

    return cb


def reply_to_loop(loop: asyncio.AbstractEventLoop,
                  handler: Callable[[bytes, str, bool], None]) -> Callable[[Any], None]:
    """A ``Session.get`` callback: successful replies go to *handler* like samples, errors are dropped."""
    to = to_loop(loop, handler)

    def cb(reply: Any) -> None:
        sample = reply.ok
        if sample is not None:
            to(sample)

    return cb


# --------------------------------------------------------------------------- process edges

@contextlib.contextmanager
def stop_on_signals(loop: asyncio.AbstractEventLoop, stop: asyncio.Event):
    """SIGINT and SIGTERM set *stop* while inside (no-op off the main thread, where signals cannot be set)."""
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (ValueError, RuntimeError, NotImplementedError):
            pass
    try:
        yield
    finally:
        for sig in installed:
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)


def fail(message: str, code: int = 1) -> int:
    """One line on stderr (newlines folded, zenoh's trailing ``at …/file.rs:123.`` dropped), return *code*."""
    text = _RUST_LOCATION.sub("", " ".join(message.split()))
    print(f"error: {text}", file=sys.stderr, flush=True)
    return code


def run(coro: Any) -> int:
    """``asyncio.run`` with a zenoh :class:`LinkError` (cannot connect) as exit 1 and one line."""
    try:
        return int(asyncio.run(coro) or 0)
    except LinkError as exc:
        return fail(str(exc), 1)
