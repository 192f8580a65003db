"""The attachment rmw_zenoh (≥ 0.2.5 on Jazzy, ≥ 0.1.2 on Humble) puts on every sample; its subscribers drop a
sample without one. 33 bytes, little endian::

    offset  0  int64   sequence number, from 1, +1 per put of this publisher
    offset  8  int64   source timestamp, ns since the Unix epoch (when the sample was put)
    offset 16  uint8   0x10: the length of what follows (zenoh-ext's serialisation of a 16-byte array)
    offset 17  16 B    the publisher's GID, the same on every sample of this publisher

Older rmw_zenoh (Humble before 0.1.2, Jazzy before 0.2.5) sent a key/value map instead; those releases cannot
read this one. (Humble's keys carry ``TypeHashNotSupported`` instead of a type hash, so they never match ours.)

The GID only has to be stable and unique per publisher (subscribers use it for ``message_info`` and
per-publisher loss detection). rmw_zenoh derives it from the publisher's liveliness token with XXH3-128;
:func:`gid_for` does the same with BLAKE2b-128 (hashlib), so it stays stable across restarts too.

Pure: no I/O, no zenoh.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

__all__ = ["ATTACHMENT_SIZE", "GID_SIZE", "Attachment", "decode_attachment", "encode_attachment", "gid_for"]

GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
_LAYOUT = struct.Struct(f"<qqB{GID_SIZE}s")
_INT64 = (-(2**63), 2**63 - 1)


@dataclass(frozen=True, slots=True)
class Attachment:
    sequence_number: int
    source_timestamp: int  # ns since the Unix epoch
    gid: bytes


def gid_for(token: str) -> bytes:
    """A publisher's 16-byte GID from its liveliness token (stable per publisher, unique per token)."""
    return hashlib.blake2b(token.encode("utf-8"), digest_size=GID_SIZE).digest()


def encode_attachment(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """The 33 attachment bytes.

    Raises:
        ValueError: a number outside int64, or a GID that is not 16 bytes.
    """
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    for what, v in (("sequence number", sequence_number), ("source timestamp", source_timestamp)):
        if not _INT64[0] <= v <= _INT64[1]:
            raise ValueError(f"{what} {v} does not fit an int64")
    return _LAYOUT.pack(sequence_number, source_timestamp, GID_SIZE, gid)


def decode_attachment(data: bytes | bytearray | memoryview) -> Attachment:
    """Parse the 33 attachment bytes.

    Raises:
        ValueError: wrong size, or a GID length byte other than 16 (e.g. the pre-0.2.5 key/value format).
    """
    raw = bytes(data)
    if len(raw) != ATTACHMENT_SIZE:
        raise ValueError(f"an rmw_zenoh attachment is {ATTACHMENT_SIZE} bytes, got {len(raw)}")
    seq, stamp, n, gid = _LAYOUT.unpack(raw)
    if n != GID_SIZE:
        raise ValueError(f"GID length byte is {n}, expected {GID_SIZE}")
    return Attachment(seq, stamp, gid)
