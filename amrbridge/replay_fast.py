"""``amrbridge replay`` of plain candump ``.log`` files, vectorised: the candump reader
(:mod:`amrbridge.can.candump`) and the batch executor of the feedback plan (:mod:`amrbridge.feedback.batch`).

Why: :func:`amrbridge.replay.replay` pays python-can's reader (~5.7 µs/frame) plus a decode and a wheel update
per frame: ~108 k frames/s on the 1 M-frame log of ``benchmarks/bench_replay.py`` (2-core VM). Here the text
is parsed with byte-string views over the whole file and the plan runs in one batch per receive id:
~2.5 M frames/s (``fast.file``, same run).

:func:`replay_fast` returns what ``replay(can.LogReader(path), …)`` returns — the same counts, steps, stamps
and twists bit for bit, the poses to round-off — or None when it cannot promise that: a file the reader
does not take (CAN FD, remote and error frames, irregular lines, files over 1 GiB), or a log the batch
executor leaves to the per-frame pipeline (refused frames, lost frames, steered drives: see
:mod:`amrbridge.feedback.batch`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from amrbridge.can import candump
from amrbridge.feedback import batch
from amrbridge.feedback.plan import compile_plan
from amrbridge.kinematics.model import DriveModel
from amrbridge.odometry import Integration
from amrbridge.replay import ReplayResult

if TYPE_CHECKING:
    from amrbridge.can.protocol.compiled import Protocol

__all__ = ["replay_fast"]

log = logging.getLogger(__name__)


def replay_fast(path: str | Path, protocol: Protocol, model: DriveModel,
                integration: Integration = Integration.EXACT, *, max_speed: float = math.inf,
                explain: Callable[[str], None] | None = None) -> ReplayResult | None:
    """:func:`amrbridge.replay.replay` of the candump log ``path`` (``.log`` or ``.log.gz``), vectorised.

    ``max_speed`` as in replay(). Returns None when the reader or the batch executor steps aside; the reason
    goes to ``explain`` (if given) and to this module's logger at debug level.
    """
    try:
        try:
            plan = compile_plan(protocol, model, max_speed=max_speed)
        except ValueError as exc:  # replay() raises it
            raise batch.NotApplicable(str(exc)) from None
        batch.check_plan(plan)  # before reading: a drive the batch does not run costs nothing
        frames = candump.parse(candump.read(path))
        res = batch.run(frames, plan, integration)
    except (candump.UnsupportedLog, batch.NotApplicable) as exc:
        log.debug("replay_fast not applicable to %s: %s", path, exc)
        if explain is not None:
            explain(str(exc))
        return None
    n = res.frames
    return ReplayResult(res.final, res.t, res.pose[1:, 0].copy(), res.pose[1:, 1].copy(), res.pose[1:, 2].copy(),
                        res.vx, res.vy, res.wz, frames=n, used=res.used, ignored=n - res.used, bad={},
                        first_stamp=float(frames.stamp[0]) if n else None,
                        last_stamp=float(frames.stamp[-1]) if n else None)
