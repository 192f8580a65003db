"""Precompiled per-message decoders and the CRC-8 of the amr_drive profile: the bridge's hot path.

cantools stays the source of truth: a decoder is generated from a cantools ``Message`` once, at start-up,
and returns exactly what ``message.decode(data, decode_choices=False)`` returns (physical values,
``raw * scale + offset`` with the very same conversion objects), as a tuple in ``Decoder.names`` order.

The fast path covers the layouts the profiles use: byte-aligned 8/16/32/64-bit integers and 32/64-bit
floats (little and/or big endian) and bit fields inside a single byte (flags, enums, counters). It is one
``struct.Struct.unpack`` per byte order plus generated arithmetic (~0.3 µs for ENC_FB_n, against ~3 µs for
``cantools.Message.decode`` with its C bitstruct). Anything else (multiplexed messages, fields straddling
bytes, 24-bit integers) falls back to ``cantools.Message.decode``, with the same result and range checks.

Each fast decoder also publishes its :class:`SignalLayout` per signal (where the raw value sits, how it is
scaled, which range it checks): the batch executor reads whole logs with numpy views from the same layouts.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

if TYPE_CHECKING:  # cantools is needed to compile a decoder, not to run one
    from cantools.database.can.message import Message

FLOAT_MAX = sys.float_info.max

__all__ = [
    "CRC8_SAE_J1850_TABLE",
    "Decoder",
    "Guard",
    "RangeViolation",
    "SignalLayout",
    "compile_decoder",
    "crc8_sae_j1850",
    "crc8_sae_j1850_state",
    "make_crc8_sae_j1850",
    "signal_layout",
]


class RangeViolation(ValueError):
    """A checked signal decoded to a value outside its DBC ``[minimum|maximum]`` (or to NaN/inf)."""

    def __init__(self, name: str, value: float, lo: float | None, hi: float | None) -> None:
        self.name, self.value, self.lo, self.hi = name, value, lo, hi
        super().__init__(f"signal '{name}' = {value!r} outside [{lo}, {hi}]")


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """Where one signal's raw value sits in the payload and how the decoder makes it physical.

    A byte-aligned field: ``code`` is its struct code (``b B h H i I q Q f d``), ``order`` ``"<"`` or ``">"``
    (None for a single byte), ``size`` bytes from ``byte``. A bit field inside the single byte ``byte``:
    ``code`` None, raw = ``(data[byte] >> shift) & (2**length - 1)``, two's complement if ``signed``.
    Physical value = ``raw * scale + offset`` (unless ``identity``: the raw value as it is). ``bounds`` is the
    range the decoder checks (cantools' tolerance of scale · 1e-6 included), None when it checks none."""

    name: str
    byte: int
    size: int
    code: str | None
    order: str | None
    shift: int
    length: int
    signed: bool
    is_float: bool
    scale: float  # as cantools' conversion has it (an int for integer scaling)
    offset: float
    identity: bool
    bounds: tuple[float, float] | None

    @property
    def is_field(self) -> bool:
        return self.code is not None


@dataclass(frozen=True, slots=True)
class Decoder:
    """``unpack(data) -> tuple`` of physical signal values in ``names`` order (``data`` must be exactly
    ``length`` bytes). ``fast`` is False for the cantools fallback; ``source`` is the generated code;
    ``layouts`` the :class:`SignalLayout` of each signal (in ``names`` order; None for the fallback)."""

    message: str
    names: tuple[str, ...]
    length: int
    unpack: Callable[[bytes | bytearray], tuple]
    fast: bool
    source: str | None
    layouts: tuple[SignalLayout, ...] | None = None


@dataclass(frozen=True, slots=True)
class Guard:
    """Checks compiled into the front of a decoder, so a frame is checked and decoded in one call.

    ``length_error(got)`` is raised when the payload is not exactly the message's length; ``crc`` (None: no
    CRC) is checked against the last byte, ``crc_error(data, computed)`` raised on a mismatch; a checked
    signal out of its range raises ``range_error(RangeViolation)`` instead of the RangeViolation itself."""

    length_error: Callable[[int], Exception]
    crc: Callable[[bytes | bytearray], int] | None
    crc_error: Callable[[bytes | bytearray, int], Exception]
    range_error: Callable[[RangeViolation], Exception]


# --------------------------------------------------------------------------------------------------------
# layout analysis
# --------------------------------------------------------------------------------------------------------

_INT_CODES = {8: "b", 16: "h", 32: "i", 64: "q"}
_FLOAT_CODES = {32: "f", 64: "d"}


def signal_layout(signal: Any, *, checked: bool = False) -> SignalLayout | None:
    """The layout of a cantools signal, or None when the fast path does not cover it (a field straddling
    bytes, a 24-bit integer, a 16-bit float). ``checked``: the decoder range-checks it."""
    start, length = signal.start, signal.length
    big = signal.byte_order == "big_endian"
    conv = _scaling(signal)
    from cantools.database.conversion import IdentityConversion

    identity = isinstance(conv, IdentityConversion)
    bounds = _needs_check(signal) if checked else None
    common = dict(name=signal.name, signed=signal.is_signed, is_float=signal.is_float,
                  scale=conv.scale, offset=conv.offset, identity=identity, bounds=bounds)
    if signal.is_float:
        code = _FLOAT_CODES.get(length)
        if code is None:
            return None
    else:
        code = _INT_CODES.get(length)
        if code is not None and not signal.is_signed:
            code = code.upper()
    if code is not None and start % 8 == (7 if big else 0):
        return SignalLayout(byte=start // 8, size=length // 8, code=code,
                            order=(">" if big else "<") if length > 8 else None, shift=0, length=length, **common)
    if signal.is_float:
        return None
    lsb = start % 8 - length + 1 if big else start % 8
    if lsb < 0 or lsb + length > 8:
        return None  # straddles a byte boundary
    return SignalLayout(byte=start // 8, size=1, code=None, order=None, shift=lsb, length=length, **common)


def _scaling(signal: Any) -> Any:
    """The conversion cantools applies with ``decode_choices=False`` (value tables ignored)."""
    from cantools.database.conversion import BaseConversion

    return BaseConversion.factory(scale=signal.scale, offset=signal.offset, choices=None,
                                  is_float=signal.is_float)


def _needs_check(signal: Any) -> tuple[float, float] | None:
    """Bounds (with cantools' tolerance of scale * 1e-6) if a decoded value can fall outside the DBC
    range; None when every raw value is inside it (so checking would only cost time)."""
    lo, hi = signal.minimum, signal.maximum
    if signal.is_float:
        return (-FLOAT_MAX if lo is None else lo, FLOAT_MAX if hi is None else hi)
    if lo is None and hi is None:
        return None
    raw_lo = -(1 << (signal.length - 1)) if signal.is_signed else 0
    raw_hi = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
    a, b = sorted((raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset))
    tol = abs(signal.scale) * 1e-6
    lo_t = -FLOAT_MAX if lo is None else lo - tol
    hi_t = FLOAT_MAX if hi is None else hi + tol
    if lo_t <= a and b <= hi_t:
        return None
    return lo_t, hi_t


# --------------------------------------------------------------------------------------------------------
# code generation
# --------------------------------------------------------------------------------------------------------


def _generate(message: Message, checked: frozenset[str]) -> tuple[list[str], str, tuple[SignalLayout, ...]] | None:
    """(struct formats, function source, layouts) or None when the fast path does not cover the layout."""
    if message.is_multiplexed() or message.is_container:
        return None
    layouts = []
    for signal in message.signals:
        lay = signal_layout(signal, checked=signal.name in checked)
        if lay is None:
            return None
        layouts.append(lay)
    # one struct per byte order in use; single bytes and bit-field bytes go with the first (primary) one
    orders = [lay.order for lay in layouts if lay.is_field and lay.order]
    primary = orders[0] if orders else "<"
    items: dict[str, dict[int, str]] = {primary: {}}  # prefix -> {first byte: struct code}
    sizes: dict[int, int] = {}
    for lay in layouts:
        if lay.code is not None:  # lay.is_field
            items.setdefault(lay.order or primary, {})[lay.byte] = lay.code
            sizes[lay.byte] = lay.size
        else:
            items[primary][lay.byte] = "B"
            sizes[lay.byte] = 1
    var_of: dict[int, str] = {}
    formats, unpack_lines, n = [], [], 0
    for k, (prefix, codes) in enumerate(items.items()):
        fmt, names, byte = [prefix], [], 0
        while byte < message.length:
            if byte in codes:
                fmt.append(codes[byte])
                var_of[byte] = f"r{n}"
                names.append(f"r{n}")
                n += 1
                byte += sizes[byte]
            else:
                fmt.append("x")
                byte += 1
        formats.append("".join(fmt))
        if names:
            unpack_lines.append(f"    {', '.join(names)}{',' if len(names) == 1 else ''} = _unpack{k}(data)")

    body = list(unpack_lines)
    outs = []
    for i, lay in enumerate(layouts):
        raw = var_of[lay.byte]
        if not lay.is_field:
            mask = (1 << lay.length) - 1
            raw = f"({raw} >> {lay.shift}) & {mask}" if lay.shift else f"{raw} & {mask}"
            if lay.signed:
                sign = 1 << (lay.length - 1)
                raw = f"(({raw}) ^ {sign}) - {sign}"
        expr = raw if lay.identity else f"({raw}) * {lay.scale!r} + {lay.offset!r}"
        body.append(f"    v{i} = {expr}")
        if lay.bounds is not None:
            lo, hi = lay.bounds
            body.append(f"    if not ({lo!r} <= v{i} <= {hi!r}):")
            body.append(f"        raise _violation({i}, v{i})")
        outs.append(f"v{i}")
    ret = f"({', '.join(outs)}{',' if len(outs) == 1 else ''})"
    source = "def _decode(data):\n" + "\n".join(body + [f"    return {ret}"]) + "\n"
    return formats, source, tuple(layouts)


def compile_decoder(message: Message, *, checked: Iterable[str] = (), guard: Guard | None = None) -> Decoder:
    """Build the decoder of ``message``. Signals named in ``checked`` raise :class:`RangeViolation` when
    they decode outside their DBC range, or (floats) to NaN/inf. With a ``guard`` the decoder also checks
    the payload length and CRC first, and raises the guard's errors (see :class:`Guard`)."""
    checked = frozenset(checked)
    names = tuple(s.name for s in message.signals)
    signals = message.signals

    def violation(index: int, value: float) -> Exception:
        s = signals[index]
        exc = RangeViolation(s.name, value, s.minimum, s.maximum)
        return exc if guard is None else guard.range_error(exc)

    generated = _generate(message, checked)
    if generated is not None:
        formats, source, layouts = generated
        namespace: dict = {f"_unpack{k}": struct.Struct(fmt).unpack for k, fmt in enumerate(formats)}
        namespace["_violation"] = violation
        if guard is not None:
            source = _guarded(source, message.length, guard, namespace)
        exec(compile(source, f"<fastdecode {message.name}>", "exec"), namespace)  # noqa: S102
        return Decoder(message.name, names, message.length, namespace["_decode"], True, source, layouts)
    unpack = _fallback(message, checked)
    return Decoder(message.name, names, message.length, unpack if guard is None else _guard_fallback(unpack,
                   message.length, guard), False, None)


def _guarded(source: str, length: int, guard: Guard, namespace: dict) -> str:
    """The generated decoder with the guard's length and CRC checks in front."""
    namespace["_length_error"], namespace["_crc_error"] = guard.length_error, guard.crc_error
    lines = [f"    if len(data) != {length}:", "        raise _length_error(len(data))"]
    if guard.crc is not None:
        namespace["_crc"] = guard.crc
        lines += ["    c = _crc(data)", f"    if c != data[{length - 1}]:", "        raise _crc_error(data, c)"]
    head, body = source.split("\n", 1)
    return head + "\n" + "\n".join(lines) + "\n" + body


def _guard_fallback(unpack: Callable[[bytes | bytearray], tuple], length: int,
                    guard: Guard) -> Callable[[bytes | bytearray], tuple]:
    crc, length_error, crc_error, range_error = guard.crc, guard.length_error, guard.crc_error, guard.range_error

    def checked(data: bytes | bytearray) -> tuple:
        if len(data) != length:
            raise length_error(len(data))
        if crc is not None and (c := crc(data)) != data[length - 1]:
            raise crc_error(data, c)
        try:
            return unpack(data)
        except RangeViolation as exc:
            raise range_error(exc) from None

    return checked


def _fallback(message: Message, checked: frozenset[str]) -> Callable[[bytes | bytearray], tuple]:
    names = tuple(s.name for s in message.signals)
    checks = [(s.name, b) for s in message.signals if s.name in checked and (b := _needs_check(s))]
    by_name = {s.name: s for s in message.signals}
    decode = message.decode

    def unpack(data: bytes | bytearray) -> tuple:
        # a plain (not container) message without choices decodes to {signal: int | float}
        values = cast("dict[str, float]", decode(bytes(data), decode_choices=False, allow_excess=False))
        for name, (lo, hi) in checks:
            v = values.get(name)
            if v is not None and not lo <= v <= hi:
                s = by_name[name]
                raise RangeViolation(name, v, s.minimum, s.maximum)
        return tuple(values.get(n) for n in names)

    return unpack


# --------------------------------------------------------------------------------------------------------
# CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check "123456789" -> 0x4B)
# --------------------------------------------------------------------------------------------------------


def _table(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        out.append(crc)
    return tuple(out)


_J1850 = _table(0x1D)
#: The CRC-8/SAE-J1850 byte table (``state = TABLE[state ^ byte]``), e.g. for a batch CRC over many frames.
CRC8_SAE_J1850_TABLE = _J1850


def crc8_sae_j1850_state(prefix: bytes) -> int:
    """The CRC register after ``prefix`` (from init 0xFF, before the final xor): the start value of
    :func:`make_crc8_sae_j1850`'s CRC over the payload."""
    state = 0xFF
    for b in prefix:
        state = _J1850[state ^ b]
    return state


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850 of ``data`` (reference implementation, not for the hot path)."""
    crc = 0xFF
    for b in data:
        crc = _J1850[crc ^ b]
    return crc ^ 0xFF


def make_crc8_sae_j1850(prefix: bytes, count: int) -> Callable[[bytes | bytearray], int]:
    """``f(data) == crc8_sae_j1850(prefix + data[:count])``, unrolled, with the prefix pre-folded.

    The amr_drive profile puts the frame id (the "data id") in ``prefix``, so a frame replayed on another
    id fails its CRC, and checks ``data[:dlc-1]`` against the last byte."""
    state = 0xFF
    for b in prefix:
        state = _J1850[state ^ b]
    expr = str(state)
    for i in range(count):
        expr = f"_t[{expr} ^ d[{i}]]"
    namespace: dict[str, Any] = {"_t": _J1850}
    exec(compile(f"def _crc(d):\n    return {expr} ^ 255\n", "<crc8>", "exec"), namespace)  # noqa: S102
    return namespace["_crc"]
