"""What the bridge keeps across restarts: the latched e-stop (and later the pose), in one small JSON file.

::

    {"version": 1, "estop": true}

Written atomically (a temporary file in the same folder, fsync, rename, fsync of the folder), so a crash or
power loss leaves either the old or the new file, never half of one. The safety rule for reading: a file that
exists but cannot be read or parsed, or that another program wrote (wrong version, wrong types), counts as an
*engaged* e-stop — the operator clears it explicitly, once, and the clear rewrites the file. A missing file is
a first start (not engaged).

New fields (e.g. the pose, issue 14) are added to :class:`Persisted`; unknown keys in a file are kept on the
next write, so an older bridge does not drop what a newer one stored.

This is the one module that touches the file; the core only says what to keep (``BridgeCore.persisted``).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

VERSION = 1


@dataclass(frozen=True)
class Persisted:
    estop: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # keys this version does not know, kept as they were


@dataclass(frozen=True)
class Loaded:
    state: Persisted
    problem: str | None = None  # not None: the file was unreadable or foreign (and the e-stop counts as engaged)


def default_path(configured: str | None, environ: dict[str, str] | None = None) -> Path | None:
    """``control.state_file``, else ``$STATE_DIRECTORY/state.json`` (systemd's StateDirectory=), else None."""
    if configured:
        return Path(configured).expanduser()
    env = os.environ if environ is None else environ
    state_dir = env.get("STATE_DIRECTORY", "").split(":")[0]  # systemd lists several folders with ':'
    return Path(state_dir) / "state.json" if state_dir else None


def parse(text: bytes) -> Persisted:
    """The file's bytes → :class:`Persisted`. Raises ValueError for anything but this format."""
    obj = json.loads(text.decode("utf-8"))
    if not isinstance(obj, dict) or obj.get("version") != VERSION:
        raise ValueError(f"not an amrbridge state file of version {VERSION}")
    estop = obj.get("estop")
    if not isinstance(estop, bool):
        raise ValueError("'estop' is not true or false")
    return Persisted(estop=estop, extra={k: v for k, v in obj.items() if k not in ("version", "estop")})


def render(state: Persisted) -> bytes:
    return (json.dumps({**state.extra, "version": VERSION, "estop": state.estop}, sort_keys=True) + "\n").encode()


class StateFile:
    def __init__(self, path: Path) -> None:
        self.path = path

    def load(self) -> Loaded:
        """The stored state; an unreadable, corrupt or foreign file → engaged, with the problem named."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return Loaded(Persisted())
        except OSError as exc:
            return Loaded(Persisted(estop=True), f"state file {self.path}: cannot be read ({exc}); "
                                                 "e-stop kept engaged until a clear")
        try:
            return Loaded(parse(data))
        except (ValueError, UnicodeDecodeError) as exc:
            return Loaded(Persisted(estop=True), f"state file {self.path}: {exc}; e-stop kept engaged until a clear")

    def save(self, state: Persisted) -> None:
        """Atomically replace the file. Raises OSError (the caller reports it)."""
        folder = self.path.parent
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=folder)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(render(state))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        with contextlib.suppress(OSError):  # the rename itself survives a power loss once the folder is synced
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
