"""Vectorised ``amrbridge replay`` for plain candump ``.log`` files: the whole file at once with numpy.

Why: :func:`amrbridge.replay.replay` pays python-can's reader (~5.7 µs/frame) plus a decode and an estimator
call per frame: 108 k frames/s on the 1 M-frame log of ``benchmarks/bench_replay.py`` (2-core VM, median of
3). Here the text is parsed with byte-string views over the whole file, every consumed message is checked
and decoded in one batch per CAN id, and the odometry is a few array operations: 2.5 M frames/s (``fast.file``,
same run, 23× ``replay.file``).

:func:`replay_fast` returns what ``replay(can.LogReader(path), …)`` returns — the same counts, steps,
stamps and twists bit for bit, the poses to 1.5e-11 m over those 227 k steps (the integration is summed
cumulatively, in long double, not step by step) — or None when it cannot promise that. It assumes, and
checks, each of:

- the file: candump lines ``(SECONDS.FRACTION) CHANNEL ID#HEXDATA`` with an optional `` R``/`` T``
  direction (python-can writes one), 3- or 8-digit ids, at most 8 data bytes, ``\\n`` line ends, at most
  16 timestamp digits. CAN FD (``##``), remote (``#R``) and error frames, ids with flag bits and anything
  else irregular → None;
- the protocol: every consumed message has a layout :mod:`amrbridge.can.fastdecode` compiles, the signals
  read or range-checked are byte-aligned fields or bit fields in one byte; each wheel has exactly one
  message with a position (tick counter or angle), no steering;
- the frames: every consumed frame has its DLC, CRC, checked ranges (what the exact path would count as
  bad → None, so that it counts them) and a rolling counter that advances by one (replay() counts a gap
  or a repeat as bad and drops that frame, as the bridge does);
- the drive: fixed geometry (no steerable wheels), every wheel measured (no castors);
- the order: after each wheel's first (baseline) frame, the position frames come in sets holding every
  wheel exactly once (any order within a set), and consecutive sets are ≥ ``MIN_STEP`` apart. Then the
  estimator's rule — a step when every wheel has fresh feedback, stamped with the newest frame — completes
  exactly at the end of each set. Logs where a wheel reports twice within a set → None.

Heartbeats and the velocity-only frames of a position-tracked wheel (VESC ``STATUS``) are checked and
counted as used; foreign ids as ignored.
"""

from __future__ import annotations

import gzip
import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from amrbridge.can.fastdecode import CRC8_SAE_J1850_TABLE as _J1850
from amrbridge.can.fastdecode import RangeViolation, signal_layout
from amrbridge.can.protocol import EXT_FLAG, TAU, FeedbackKind, Protocol
from amrbridge.can.protocol.compiler import CHECKED_ROLES as _CHECKED
from amrbridge.estimator import JUMP_WINDOW, MIN_STEP
from amrbridge.kinematics.model import DriveModel
from amrbridge.kinematics.wheels import WheelType
from amrbridge.odometry import SMALL_ANGLE, Integration, Pose2D
from amrbridge.replay import ReplayResult

__all__ = ["NotApplicable", "replay_fast"]

log = logging.getLogger(__name__)

#: Layouts (channel, id width, DLC, direction, timestamp digits) of lines of one length, before giving up.
MAX_LAYOUTS = 64
#: Largest (uncompressed) log read whole: ~25 M frames; the parse holds about three times that in memory.
MAX_BYTES = 1 << 30
_LINE = re.compile(rb"\((\d+)\.(\d+)\) ([!-~]+) ([0-9A-Fa-f]+)#([0-9A-Fa-f]*)( [RrTt])?")
_TABLE = np.array(_J1850, dtype=np.uint8)


class NotApplicable(Exception):
    """The fast path cannot promise replay()'s result for this log; ``str(exc)`` says why."""


def replay_fast(path: str | Path, protocol: Protocol, model: DriveModel,
                integration: Integration = Integration.EXACT, *, max_speed: float = math.inf,
                explain: Callable[[str], None] | None = None) -> ReplayResult | None:
    """:func:`amrbridge.replay.replay` of the candump log ``path`` (``.log`` or ``.log.gz``), vectorised.

    ``max_speed`` as in replay(): a log with feedback it would refuse as implausible is left to replay().
    Returns None when an assumption of the module docstring does not hold; the reason goes to ``explain``
    (if given) and to this module's logger at debug level.
    """
    try:
        return _replay(Path(path), protocol, model, integration, max_speed)
    except NotApplicable as exc:
        log.debug("replay_fast not applicable to %s: %s", path, exc)
        if explain is not None:
            explain(str(exc))
        return None


def _replay(path: Path, protocol: Protocol, model: DriveModel, integration: Integration,
            max_speed: float = math.inf) -> ReplayResult:
    sources = _sources(protocol, model)  # before reading: a drive we cannot reproduce costs nothing
    frames = parse(_read(path))
    used, feeds = _decode(frames, protocol, sources, max_speed)
    t, pose, twist = _odometry(frames.stamp, feeds, model, integration)
    n = len(frames.stamp)
    final = Pose2D(float(pose[-1, 0]), float(pose[-1, 1]), float(pose[-1, 2])) if len(t) else Pose2D(0.0, 0.0, 0.0)
    return ReplayResult(final, t, pose[1:, 0].copy(), pose[1:, 1].copy(), pose[1:, 2].copy(),
                        twist[0], twist[1], twist[2], frames=n, used=used, ignored=n - used, bad={},
                        first_stamp=float(frames.stamp[0]) if n else None,
                        last_stamp=float(frames.stamp[-1]) if n else None)


# ---------------------------------------------------------------------------------------------- the file
def _read(path: Path, limit: int | None = None) -> bytes:
    """The whole file (the parse needs ~3× its size in memory: past ``limit`` bytes the streaming path is
    the better deal)."""
    limit = MAX_BYTES if limit is None else limit
    suffixes = [s.lower() for s in path.suffixes]
    try:
        if suffixes[-1:] == [".log"]:
            if path.stat().st_size > limit:
                raise NotApplicable(f"larger than {limit} bytes: read frame by frame")
            return path.read_bytes()
        if len(suffixes) == 2 and suffixes == [".log", ".gz"]:  # as python-can's LogReader decides
            with gzip.open(path, "rb") as f:
                data = f.read(limit + 1)
            if len(data) > limit:
                raise NotApplicable(f"larger than {limit} bytes uncompressed: read frame by frame")
            return data
    except (OSError, EOFError) as exc:  # the exact path reports it
        raise NotApplicable(f"cannot read the file ({exc})") from None
    raise NotApplicable(f"not a candump .log file ({''.join(path.suffixes) or 'no suffix'})")


class Frames(NamedTuple):
    """Every frame of a log, in file order: stamp [s], key (id | EXT_FLAG if 29-bit), DLC, data (N × 8,
    zero padded)."""

    stamp: np.ndarray
    key: np.ndarray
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
    """The frames of candump text, as python-can's reader would give them (raises NotApplicable)."""
    if data and not data.endswith(b"\n"):
        data += b"\n"
    a = np.frombuffer(data, dtype=np.uint8)
    width = data.find(b"\n")
    if width > 0 and len(a) % (width + 1) == 0 and np.all(a[width::width + 1] == 10):
        # the common case (candump -L, one channel, one DLC): the file is a matrix, no copy
        groups = [(_Rows(a, width + 1, len(a) // (width + 1), width), None)]
        n = groups[0][0].n
    else:
        groups, n = _line_groups(data, a)
    stamp = np.empty(n)
    key = np.empty(n, dtype=np.int64)
    dlc = np.empty(n, dtype=np.int64)
    payload = np.zeros((n, 8), dtype=np.uint8)
    for rows, where in groups:
        for layouts, (sel, (s, k, d)) in enumerate(_by_layout(rows), 1):
            if layouts > MAX_LAYOUTS:  # each layout is one more pass over the lines left
                raise NotApplicable(f"more than {MAX_LAYOUTS} layouts of {rows.width}-byte lines")
            at = _frame_index(where, sel)
            stamp[at], key[at], dlc[at] = s, k, d.shape[1]
            payload[at, :d.shape[1]] = d
    return Frames(stamp, key, dlc, payload)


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
            raise NotApplicable(f"not a plain candump frame: {_why(line)} {line[:80]!r}")
        if len(m.group(4)) not in (3, 8):
            raise NotApplicable(f"id of {len(m.group(4))} hex digits: {line[:80]!r}")
        if len(m.group(5)) % 2 or len(m.group(5)) > 16:
            raise NotApplicable(f"odd or > 8-byte data: {line[:80]!r}")
        if len(m.group(1)) + len(m.group(2)) > 16:
            raise NotApplicable(f"timestamp of more than 16 digits: {line[:80]!r}")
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

    def extract(self, rows: _Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        (i0, i1), (f0, f1) = self.digits
        value = _decimal(rows, [(i0, i1), (f0, f1)])
        if value.size and value.max() >= 1 << 53:
            raise NotApplicable("timestamp beyond 2**53 units of its last digit")
        # value and 10**k are exact doubles, so the quotient is rounded once: exactly float(text)
        stamp = value / 10.0 ** (f1 - f0)
        start, end = self.can_id
        raw = _hex(rows, start, end - start)
        if end - start == 3:
            key = raw.view(">u2")[:, 0].astype(np.int64)
        else:
            key = raw.view(">u4")[:, 0].astype(np.int64)
            if np.any(key > 0x1FFFFFFF):
                raise NotApplicable("error frame or id with flag bits (CAN_ERR_FLAG)")
            key |= EXT_FLAG
        start, end = self.data
        data = _hex(rows, start, end - start) if end > start else np.zeros((rows.n, 0), np.uint8)
        return stamp, key, data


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
        raise NotApplicable("a timestamp with a non-digit")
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
        raise NotApplicable("a non-hex id or data byte") from None
    if 2 * len(out) != text.nbytes:  # fromhex skips whitespace: a shorter result means there was some
        raise NotApplicable("whitespace inside an id or data field")
    return np.frombuffer(out, dtype=np.uint8).reshape(rows.n, -1)


# ---------------------------------------------------------------------------------------------- decoding
@dataclass(frozen=True)
class _Source:
    """A consumed message as replay() treats it: checks, and whether (and how) it moves its wheel."""

    index: int  # in protocol.rx_messages
    key: int
    name: str
    wheel: int
    length: int
    frame: object  # the protocol's compiled frame: CRC function, decoder (for the sample cross-check)
    crc_init: int | None  # CRC-8 state after the id prefix, None without a CRC
    checked: tuple  # (signal, (lo, hi)) range-checked by the decoder
    counter: object | None  # the rolling-counter signal
    modulus: int | None
    position: object | None  # the position signal of a position message, else None (not fed)
    factor: float  # SI per physical unit of the position
    velocity: object | None  # the velocity signal fed alongside the position (checked for plausibility)
    velocity_factor: float  # rad/s per physical unit of the velocity
    ticks: object | None  # CounterSpec of a tick counter


def _sources(protocol: Protocol, model: DriveModel) -> list[_Source]:
    """What each consumed message means for odometry, or NotApplicable for a drive or mapping this module
    does not reproduce exactly."""
    if len(protocol.wheels) != model.n_wheels:
        raise NotApplicable("protocol and drive model disagree on the wheel count")
    if not model.fixed_geometry or any(w.type is WheelType.STEERABLE for w in model.wheels):
        raise NotApplicable(f"{model.name}: steered drive (the heading of each step needs the steering frames)")
    if any(not w.measured or w.type in (WheelType.CASTOR, WheelType.SPHERICAL) for w in model.wheels):
        raise NotApplicable("a wheel without feedback, or a castor")
    by_source = {}
    for plan in protocol._plans:  # the per-message roles replay's decoder uses (private to the package)
        for rx in plan.rx:
            by_source[rx.source] = rx
    out: list[_Source] = []
    position_of = [0] * model.n_wheels
    for index, meta in enumerate(protocol.rx_messages):  # a message's index there is its source number
        rx, wheel = by_source[index], meta.wheel
        frame, message = rx.frame, rx.frame.message
        if not frame.decoder.fast or message.length > 8 or message.is_multiplexed():
            raise NotApplicable(f"{message.name}: a layout the batch decoder does not cover")
        if rx.kind is FeedbackKind.STEERING or protocol.wheels[wheel].steering:
            raise NotApplicable(f"{message.name}: steering feedback")
        signals = {s.name: s for s in message.signals}
        checked = tuple((signals[r.signal], b) for k, r in rx.roles.items()
                        if k in _CHECKED and (b := signal_layout(signals[r.signal], checked=True).bounds) is not None)
        position = velocity = ticks = None
        factor = velocity_factor = 0.0
        if rx.kind is FeedbackKind.ENCODER:
            if "position" in rx.roles:
                position, factor = signals[rx.roles["position"].signal], rx.roles["position"].factor
                ticks = protocol.wheels[wheel].counter
                if "velocity" in rx.roles:
                    velocity, velocity_factor = signals[rx.roles["velocity"].signal], rx.roles["velocity"].factor
                position_of[wheel] += 1
            elif "position" not in protocol.wheels[wheel].messages:
                raise NotApplicable(f"{message.name}: velocity-only feedback (integrated over time)")
        crc_init = None
        if frame.crc is not None:
            state = 0xFF
            for b in message.frame_id.to_bytes(4 if meta.can_id.is_extended_id else 2, "little"):
                state = _J1850[state ^ b]
            crc_init = state
        counter = signals[frame.counter] if frame.counter else None
        out.append(_Source(index, meta.can_id.key, message.name, wheel, message.length, frame, crc_init,
                           checked, counter, frame.counter_modulus, position, factor, velocity, velocity_factor,
                           ticks))
    if position_of != [1] * model.n_wheels:
        raise NotApplicable("a wheel without exactly one position message")
    return out


class _Feed(NamedTuple):
    frames: np.ndarray  # indices of the wheel's position frames in the log
    delta: np.ndarray  # wheel rotation [rad] from each frame to the next (len(frames) - 1)


def _decode(frames: Frames, protocol: Protocol, sources: list[_Source],
            max_speed: float = math.inf) -> tuple[int, list[_Feed]]:
    """Check every consumed frame as replay()'s decoder does; (frames used, per wheel its position feed)."""
    keys = np.array(sorted(s.key for s in sources), dtype=np.int64)
    index = np.array([s.index for s in sorted(sources, key=lambda s: s.key)], dtype=np.int64)
    at = np.minimum(np.searchsorted(keys, frames.key), len(keys) - 1)
    source_of = np.where(keys[at] == frames.key, index[at], -1)
    used = int(np.count_nonzero(source_of >= 0))
    feeds: list[_Feed | None] = [None] * len(protocol.wheels)
    for src in sources:
        idx = np.flatnonzero(source_of == src.index)
        if not len(idx):
            if src.position is not None:
                feeds[src.wheel] = _Feed(idx, np.empty(0))
            continue
        if np.any(frames.dlc[idx] != src.length):
            raise NotApplicable(f"{src.name}: a frame whose DLC is not {src.length} (bad_dlc)")
        rows = frames.data[idx]
        _check(src, rows)
        if src.position is not None:
            feeds[src.wheel] = _Feed(idx, _deltas(src, rows, frames.stamp[idx], max_speed))
    return used, feeds


def _check(src: _Source, rows: np.ndarray) -> None:
    """CRC, checked ranges and rolling counter of one message's frames, all at once."""
    if src.crc_init is not None:
        crc = np.full(len(rows), src.crc_init, dtype=np.uint8)
        for j in range(src.length - 1):
            crc = _TABLE[crc ^ rows[:, j]]
        crc ^= 0xFF
        if int(crc[0]) != src.frame.crc(bytes(rows[0, :src.length])):
            raise NotApplicable(f"{src.name}: the batch CRC disagrees with the protocol's")
        if np.any(crc != rows[:, src.length - 1]):
            raise NotApplicable(f"{src.name}: a CRC error (crc)")
    for signal, (lo, hi) in src.checked:
        v = _values(rows, signal, src)
        if not np.all((lo <= v) & (v <= hi)):  # also NaN
            raise NotApplicable(f"{src.name}: {signal.name} out of its DBC range (range)")
    if src.counter is not None and len(rows) > 1:
        c = _values(rows, src.counter, src)
        if np.any((c[1:] - c[:-1]) % src.modulus != 1):
            raise NotApplicable(f"{src.name}: the rolling counter does not advance by one (counter)")


def _values(rows: np.ndarray, signal, src: _Source) -> np.ndarray:
    """Physical values of ``signal`` in every row, as the compiled decoder computes them: the raw field
    (numpy dtype = struct code), then ``raw * scale + offset`` with cantools' conversion. The first and
    last rows are cross-checked against the decoder itself."""
    lay = signal_layout(signal)
    if lay is not None and lay.is_field and not (lay.size == 8 and not signal.is_float):  # int64: beyond 2**53
        raw = np.ndarray((len(rows),), np.dtype((lay.order or "") + lay.code), buffer=rows, offset=lay.byte,
                         strides=(rows.strides[0],))
        raw = raw.astype(np.float64 if signal.is_float else np.int64)
    elif lay is not None and not lay.is_field:
        raw = (rows[:, lay.byte].astype(np.int64) >> lay.shift) & ((1 << lay.length) - 1)
        if lay.signed:
            sign = 1 << (lay.length - 1)
            raw = (raw ^ sign) - sign
    else:
        raise NotApplicable(f"{src.name}: signal {signal.name} is not a byte-aligned field or in one byte")
    value = raw if lay.identity else raw * lay.scale + lay.offset
    names = src.frame.decoder.names
    for i in (0, -1):
        try:
            want = src.frame.decoder.unpack(bytes(rows[i, :src.length]))[names.index(signal.name)]
        except RangeViolation as exc:  # another checked signal of this frame, not yet looked at
            raise NotApplicable(f"{src.name}: {exc.name} out of its DBC range (range)") from None
        if not (value[i] == want or (math.isnan(want) and math.isnan(value[i]))):
            raise NotApplicable(f"{src.name}: batch decode of {signal.name} disagrees with the decoder")
    return value


def _deltas(src: _Source, rows: np.ndarray, stamps: np.ndarray, max_speed: float) -> np.ndarray:
    """Wheel rotation between consecutive position frames, with the estimator's arithmetic and its
    plausibility checks (Estimator.on_encoder: speed ≤ max_speed, also refusing NaN; a step ≤ 2·max_speed·window)."""
    if src.velocity is not None:
        speed = _values(rows, src.velocity, src) * src.velocity_factor
        if not np.all(np.abs(speed) <= max_speed):
            raise NotApplicable(f"{src.name}: a speed beyond {max_speed} rad/s or NaN (implausible)")
    value = _values(rows, src.position, src)
    spec = src.ticks
    if spec is None:  # an angle: Δ of (value × factor), as on_encoder(position=…)
        pos = value * src.factor
        delta = pos[1:] - pos[:-1]
    else:
        if value.dtype.kind != "i" or spec.bits > 62:
            raise NotApplicable(f"{src.name}: tick counter not a small integer")
        d = (value[1:] - value[:-1]) & ((1 << spec.bits) - 1)  # CounterSpec.delta: shortest way round
        d = np.where(d >> (spec.bits - 1), d - (1 << spec.bits), d)
        delta = spec.direction * d * TAU / spec.ticks_per_wheel_rev  # CounterSpec.delta_rad, same order
    if math.isfinite(max_speed):
        window = np.maximum(JUMP_WINDOW, np.diff(stamps))
        if not np.all(np.abs(delta) <= 2.0 * max_speed * window):
            raise NotApplicable(f"{src.name}: a position step faster than {max_speed} rad/s (implausible)")
    return delta


# ---------------------------------------------------------------------------------------------- odometry
def _odometry(stamp: np.ndarray, feeds: list[_Feed], model: DriveModel,
              integration: Integration) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Estimator.on_encoder over the position frames: (step stamps, (steps + 1) × 3 poses, (vx, vy, wz))."""
    n = len(feeds)
    none = (np.empty(0), np.zeros((1, 3)), (np.empty(0),) * 3)
    if any(not len(f.frames) for f in feeds):
        return none  # a wheel never reported: no baseline, no step
    # the clock starts at the newest baseline (each wheel's first frame); later frames move the wheels
    start = max(float(stamp[f.frames[0]]) for f in feeds)
    wheel = np.full(len(stamp), -1, dtype=np.int64)
    delta = np.zeros(len(stamp))
    for i, f in enumerate(feeds):
        wheel[f.frames[1:]] = i
        delta[f.frames[1:]] = f.delta
    seq = np.flatnonzero(wheel >= 0)
    sets = len(seq) // n
    if not sets:
        return none
    seq = seq[:sets * n]
    w = wheel[seq].reshape(sets, n)
    # a set completes when every wheel is fresh: at its n-th frame iff each n frames hold every wheel once
    # (n distinct powers of two sum to 2**n - 1 only if they are 0 … n-1); the < n frames left cannot
    if np.any((np.left_shift(1, w)).sum(axis=1) != (1 << n) - 1):
        raise NotApplicable("a wheel reported twice within a set (irregular order)")
    # the set stamp is the newest stamp so far (Estimator._set_stamp is a running maximum)
    t = np.maximum.accumulate(stamp[seq])[n - 1::n]
    dt = np.diff(t, prepend=start)
    if not np.all(dt >= MIN_STEP):  # a shorter step would be merged into the next one
        raise NotApplicable(f"two sets closer than MIN_STEP = {MIN_STEP} s (or time going backwards)")
    pending = np.zeros((sets, n))
    pending[np.repeat(np.arange(sets), n), w.ravel()] = delta[seq]
    speeds = pending / dt[:, None]
    twist = _forward(model, speeds)
    if not all(np.all(np.isfinite(v)) for v in twist):
        raise NotApplicable("a non-finite twist (replay() raises on it)")
    return t, _integrate(*twist, dt, integration), twist


def _integrate(vx: np.ndarray, vy: np.ndarray, wz: np.ndarray, dt: np.ndarray,
               integration: Integration) -> np.ndarray:
    """(steps + 1) × 3 poses from the origin: :func:`amrbridge.odometry.integrate` step after step, as
    ``integrate_many`` vectorises it, but summed in extended precision and with the heading wrapped like the
    step-by-step path wraps it (subtracting the float64 2π). In float64 the cumulative sums drift from the
    step-by-step path by ~5e-9 over 200 k steps, summed in long double by its own round-off only."""
    wide = np.longdouble
    dth = wz * dt
    if integration is Integration.EXACT:
        small = np.abs(dth) < SMALL_ANGLE
        safe = np.where(small, 1.0, dth)
        t2 = dth * dth
        a = np.where(small, 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0), np.sin(dth) / safe)
        b = np.where(small, 0.5 * dth * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0)), 2.0 * np.sin(0.5 * dth) ** 2 / safe)
        dxb, dyb, mid = dt * (a * vx - b * vy), dt * (b * vx + a * vy), 0.0
    elif integration is Integration.RK2:
        dxb, dyb, mid = vx * dt, vy * dt, 0.5
    elif integration is Integration.EULER:
        dxb, dyb, mid = vx * dt, vy * dt, 0.0
    else:
        raise NotApplicable(f"unknown integration {integration!r}")
    heading = np.concatenate(([wide(0.0)], np.cumsum(dth.astype(wide))))
    ref = _wrap(heading[:-1] + mid * dth.astype(wide))
    c, s = np.cos(ref), np.sin(ref)
    out = np.zeros((len(dt) + 1, 3))
    out[1:, 0] = np.cumsum((c * dxb).astype(wide) - s * dyb)
    out[1:, 1] = np.cumsum((s * dxb).astype(wide) + c * dyb)
    out[:, 2] = _wrap(heading)
    return out


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Into (−π, π] as float64, like normalize_angle: whole turns of the float64 2π off (extended precision)."""
    two_pi = np.longdouble(2.0 * math.pi)
    r = (angle - two_pi * np.round(angle / two_pi)).astype(np.float64)
    r = np.where(r <= -math.pi, r + 2.0 * math.pi, r)
    return np.where(r > math.pi, r - 2.0 * math.pi, r)


def _forward(model: DriveModel, speeds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DriveModel.forward_fixed on every row, the same sums in the same order (so bit for bit equal); its
    gains are forward_fixed of the unit speed vectors."""
    n = speeds.shape[1]
    gains = [model.forward_fixed([1.0 if j == i else 0.0 for j in range(n)])[:3] for i in range(n)]
    out = []
    for axis in range(3):
        acc = np.zeros(len(speeds))
        for i in range(n):
            acc = acc + gains[i][axis] * speeds[:, i]
        out.append(acc)
    return tuple(out)
