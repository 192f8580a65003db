"""A plain reader of candump text logs: the whole file to numpy arrays at once, no protocol knowledge.

``parse(text)`` gives every frame as python-can's ``can.LogReader`` reads it — stamps (exactly ``float`` of
the text), arbitration ids, the 29-bit flag, DLCs and payloads — as arrays (:class:`Frames`), using
byte-string views over the text (no per-line Python object: ~0.2 µs a frame, where python-can's reader
takes ~5.7 µs). It takes lines ``(SECONDS.FRACTION) CHANNEL ID#HEXDATA`` with an optional `` R``/`` T``
direction (python-can writes one), 3- or 8-digit ids, at most 8 data bytes, ``\\n`` line ends, at most 16
timestamp digits; anything else (CAN FD ``##``, remote ``#R`` and error frames, ids with flag bits, an
irregular line) raises :class:`UnsupportedLog` naming it, so the caller can read the file with python-can.
"""

from __future__ import annotations

import gzip
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["MAX_BYTES", "MAX_LAYOUTS", "Frames", "UnsupportedLog", "parse", "read"]

#: Layouts (channel, id width, DLC, direction, timestamp digits) of lines of one length, before giving up.
MAX_LAYOUTS = 64
#: Largest (uncompressed) log read whole: ~25 M frames; the parse holds about three times that in memory.
MAX_BYTES = 1 << 30
_LINE = re.compile(rb"\((\d+)\.(\d+)\) ([!-~]+) ([0-9A-Fa-f]+)#([0-9A-Fa-f]*)( [RrTt])?")


class UnsupportedLog(ValueError):
    """A file or line this reader does not take (python-can's reader may); ``str(exc)`` says which."""


def read(path: str | Path, limit: int | None = None) -> bytes:
    """The whole text of a candump ``.log`` (or ``.log.gz``), at most ``limit`` bytes (default MAX_BYTES:
    parsing needs ~3× the text in memory; past that, read frame by frame).

    Raises:
        UnsupportedLog: not a candump .log file, too large, or unreadable (python-can's reader reports why).
    """
    path = Path(path)
    limit = MAX_BYTES if limit is None else limit
    suffixes = [s.lower() for s in path.suffixes]
    try:
        if suffixes[-1:] == [".log"]:
            if path.stat().st_size > limit:
                raise UnsupportedLog(f"larger than {limit} bytes: read frame by frame")
            return path.read_bytes()
        if len(suffixes) == 2 and suffixes == [".log", ".gz"]:  # as python-can's LogReader decides
            with gzip.open(path, "rb") as f:
                data = f.read(limit + 1)
            if len(data) > limit:
                raise UnsupportedLog(f"larger than {limit} bytes uncompressed: read frame by frame")
            return data
    except (OSError, EOFError) as exc:  # the exact path reports it
        raise UnsupportedLog(f"cannot read the file ({exc})") from None
    raise UnsupportedLog(f"not a candump .log file ({''.join(path.suffixes) or 'no suffix'})")


class Frames(NamedTuple):
    """Every frame of a log, in file order: stamp [s], arbitration id, extended (29-bit) or not, DLC, data
    (N × 8 uint8, zero padded)."""

    stamp: np.ndarray
    arbitration_id: np.ndarray
    extended: np.ndarray
    dlc: np.ndarray
    data: np.ndarray


@dataclass(frozen=True)
class _Rows:
    """``n`` lines of ``width`` bytes, line i at ``buf[i * stride:]``: fields are strided numpy views."""

    buf: np.ndarray
    stride: int
    n: int
    width: int

    def field(self, offset: int, size: int, dtype: str | None = None) -> np.ndarray:
        return np.ndarray((self.n,), np.dtype(dtype or f"S{size}"), buffer=self.buf, offset=offset,
                          strides=(self.stride,))

    def line(self, i: int) -> bytes:
        return self.buf[i * self.stride:i * self.stride + self.width].tobytes()

    def take(self, mask: np.ndarray) -> _Rows:
        lines = self.field(0, self.width)[mask]  # one copy of whole lines
        return _Rows(lines.view(np.uint8), self.width, len(lines), self.width)


def parse(data: bytes) -> Frames:
    """The frames of candump text, exactly as python-can's reader gives them.

    Raises:
        UnsupportedLog: a line this reader does not take (see the module docstring), naming it.
    """
    if data and not data.endswith(b"\n"):
        data += b"\n"
    a = np.frombuffer(data, dtype=np.uint8)
    width = data.find(b"\n")
    if width > 0 and len(a) % (width + 1) == 0 and np.all(a[width::width + 1] == 10):
        # the common case (candump -L, one channel, one DLC): the file is a matrix, no copy
        groups: Sequence[tuple[_Rows, np.ndarray | None]] = [(_Rows(a, width + 1, len(a) // (width + 1), width), None)]
        n = groups[0][0].n
    else:
        groups, n = _line_groups(data, a)
    stamp = np.empty(n)
    arbitration_id = np.empty(n, dtype=np.int64)
    extended = np.empty(n, dtype=bool)
    dlc = np.empty(n, dtype=np.int64)
    payload = np.zeros((n, 8), dtype=np.uint8)
    for rows, where in groups:
        for layouts, (sel, (s, k, x, d)) in enumerate(_by_layout(rows), 1):
            if layouts > MAX_LAYOUTS:  # each layout is one more pass over the lines left
                raise UnsupportedLog(f"more than {MAX_LAYOUTS} layouts of {rows.width}-byte lines")
            at = _frame_index(where, sel)
            stamp[at], arbitration_id[at], extended[at], dlc[at] = s, k, x, d.shape[1]
            payload[at, :d.shape[1]] = d
    return Frames(stamp, arbitration_id, extended, dlc, payload)


def _frame_index(where: np.ndarray | None, sel: np.ndarray | None):
    """Frame numbers of the lines ``sel`` (None: all) of a group whose lines are frames ``where`` (None: all)."""
    if sel is None:
        return slice(None) if where is None else where
    return sel if where is None else where[sel]


def _line_groups(data: bytes, a: np.ndarray) -> tuple[list[tuple[_Rows, np.ndarray]], int]:
    """Lines of unequal length: one contiguous copy per length, with the frame index of each line."""
    ends = np.flatnonzero(a == 10)
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts
    keep = lengths > 0  # python-can skips empty lines
    frame_of = np.cumsum(keep) - 1
    groups = []
    for width in np.unique(lengths[keep]).tolist():
        lines = np.flatnonzero(lengths == width)
        window = np.ndarray((len(a) - width + 1,), np.dtype(f"S{width}"), buffer=a, strides=(1,))
        copy = window[starts[lines]]
        groups.append((_Rows(copy.view(np.uint8), width, len(copy), width), frame_of[lines]))
    return groups, int(keep.sum())


def _by_layout(rows: _Rows):
    """Yield (selection or None for all, (stamps, keys, data)) per line layout: the layout of the first line
    not yet matched, then every line with the same delimiters, channel and direction at the same places."""
    sel = None  # indices into ``rows`` of the lines left
    while True:
        tmpl = _Layout.of(rows.line(0))
        ok = tmpl.matches(rows)
        if ok.all():
            yield sel, tmpl.extract(rows)
            return
        yield (np.flatnonzero(ok) if sel is None else sel[ok]), tmpl.extract(rows.take(ok))
        rest = ~ok
        sel = np.flatnonzero(rest) if sel is None else sel[rest]
        rows = rows.take(rest)


@dataclass(frozen=True)
class _Layout:
    """Where a line's fields are. ``literals`` cover every byte outside the digit and hex fields, so a
    line that matches them and whose fields parse is a line of this grammar, read as python-can reads it."""

    width: int
    digits: tuple[tuple[int, int], tuple[int, int]]  # integer and fraction digits of the timestamp
    literals: tuple[tuple[int, bytes], ...]  # "(", ".", ") CHANNEL ", "#", " R"
    can_id: tuple[int, int]
    data: tuple[int, int]

    @classmethod
    def of(cls, line: bytes) -> _Layout:
        m = _LINE.fullmatch(line)
        if m is None:
            raise UnsupportedLog(f"not a plain candump frame: {_why(line)} {line[:80]!r}")
        if len(m.group(4)) not in (3, 8):
            raise UnsupportedLog(f"id of {len(m.group(4))} hex digits: {line[:80]!r}")
        if len(m.group(5)) % 2 or len(m.group(5)) > 16:
            raise UnsupportedLog(f"odd or > 8-byte data: {line[:80]!r}")
        if len(m.group(1)) + len(m.group(2)) > 16:
            raise UnsupportedLog(f"timestamp of more than 16 digits: {line[:80]!r}")
        lits = [(0, b"("), (m.end(1), b"."), (m.end(2), line[m.end(2):m.start(4)]), (m.end(4), b"#")]
        if m.group(6):
            lits.append((m.start(6), m.group(6)))
        return cls(len(line), (m.span(1), m.span(2)), tuple(lits), m.span(4), m.span(5))

    def matches(self, rows: _Rows) -> np.ndarray:
        if rows.width != self.width:
            return np.zeros(rows.n, dtype=bool)
        ok = np.ones(rows.n, dtype=bool)
        for offset, text in self.literals:
            ok &= rows.field(offset, len(text)) == text
        if self.data[1] - self.data[0] >= 2 and self.data[1] == self.width:
            ok &= rows.field(self.width - 2, 1) != b" "  # a line of this width with a " R" suffix is not ours
        return ok

    def extract(self, rows: _Rows) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
        (i0, i1), (f0, f1) = self.digits
        value = _decimal(rows, [(i0, i1), (f0, f1)])
        if value.size and value.max() >= 1 << 53:
            raise UnsupportedLog("timestamp beyond 2**53 units of its last digit")
        # value and 10**k are exact doubles, so the quotient is rounded once: exactly float(text)
        stamp = value / 10.0 ** (f1 - f0)
        start, end = self.can_id
        raw = _hex(rows, start, end - start)
        extended = end - start == 8
        if not extended:
            key = raw.view(">u2")[:, 0].astype(np.int64)
        else:
            key = raw.view(">u4")[:, 0].astype(np.int64)
            if np.any(key > 0x1FFFFFFF):
                raise UnsupportedLog("error frame or id with flag bits (CAN_ERR_FLAG)")
        start, end = self.data
        data = _hex(rows, start, end - start) if end > start else np.zeros((rows.n, 0), np.uint8)
        return stamp, key, extended, data


def _why(line: bytes) -> str:
    if b"##" in line:
        return "CAN FD frame (##)"
    if re.search(rb"#[Rr]", line):
        return "remote frame (#R)"
    return "irregular line"


def _decimal(rows: _Rows, spans: list[tuple[int, int]]) -> np.ndarray:
    """The digits of ``spans`` (concatenated, ≤ 16) of every line as int64, eight digits per uint64 word."""
    words = np.full(rows.n, b"0" * 16, dtype="S16")
    at = 16 - sum(b - a for a, b in spans)
    for a, b in spans:
        np.ndarray((rows.n,), np.dtype(f"S{b - a}"), buffer=words, offset=at, strides=(16,))[...] = \
            rows.field(a, b - a)
        at += b - a
    x = words.view("<u8").reshape(rows.n, 2)
    hi, low6 = np.uint64(0xF0F0F0F0F0F0F0F0), np.uint64(0x3030303030303030)
    # every byte 0x30..0x39: high nibble 3, and adding 6 leaves it 3 (no byte carries into the next)
    if not (np.all(x & hi == low6) and np.all((x + np.uint64(0x0606060606060606)) & hi == low6)):
        raise UnsupportedLog("a timestamp with a non-digit")
    x = x - low6
    # pairs, quads, octets: the first character is the low byte, and the most significant digit
    x = (x * np.uint64(10) + (x >> np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
    x = (x * np.uint64(100) + (x >> np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
    x = (x * np.uint64(10000) + (x >> np.uint64(32))) & np.uint64(0xFFFFFFFF)
    return x[:, 0].astype(np.int64) * 100_000_000 + x[:, 1].astype(np.int64)


def _hex(rows: _Rows, offset: int, size: int) -> np.ndarray:
    """Hex field → (n, ceil(size / 2)) uint8, most significant first (odd sizes get a leading 0 nibble)."""
    pad = size % 2
    text = np.full(rows.n, b"0" * (size + pad), dtype=f"S{size + pad}")
    np.ndarray((rows.n,), np.dtype(f"S{size}"), buffer=text, offset=pad, strides=(size + pad,))[...] = \
        rows.field(offset, size)
    try:
        out = bytes.fromhex(text.tobytes().decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise UnsupportedLog("a non-hex id or data byte") from None
    if 2 * len(out) != text.nbytes:  # fromhex skips whitespace: a shorter result means there was some
        raise UnsupportedLog("whitespace inside an id or data field")
    return np.frombuffer(out, dtype=np.uint8).reshape(rows.n, -1)
