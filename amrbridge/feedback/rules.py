"""The constants of the feedback rules, and the error for feedback that cannot be true.

The rules themselves are written out in :mod:`amrbridge.feedback.estimator` (per frame) and evaluated for
whole logs by :mod:`amrbridge.feedback.batch`; both read their thresholds from here.
"""

from __future__ import annotations

from amrbridge.errors import ProtocolError

__all__ = ["CARRY", "IMPLAUSIBLE", "JUMP_WINDOW", "MIN_STEP", "ImplausibleFeedback"]

#: A step shorter than this [s] is merged into the next one: two sets with the same stamp give no speed.
MIN_STEP = 1e-5
#: Shortest interval over which a position jump is judged against the speed limit [s] (frame jitter).
JUMP_WINDOW = 0.02
#: A wheel sample later than a step's time by at least this fraction of the step belongs to the next set.
CARRY = 0.5
#: ``reason`` of :class:`ImplausibleFeedback`.
IMPLAUSIBLE = "implausible"


class ImplausibleFeedback(ProtocolError):
    """A frame that decodes but cannot be true (a wheel faster than any wheel of this robot turns): the
    profiles without a CRC (ODrive floats, VESC) let corrupted payloads through the decoder."""

    reason = IMPLAUSIBLE
