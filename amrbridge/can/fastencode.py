"""Precompiled per-message encoders: the frames the host sends every control tick (setpoints, heartbeats), and
the simulator's feedback frames.

cantools stays the source of truth, as for the decoders (:mod:`amrbridge.can.fastdecode`): an encoder is
generated from a cantools ``Message`` once and returns exactly the bytes of
``message.encode(values, scaling=True, strict=True)``. It uses the very same conversion objects for the raw
values (cantools' rounding), cantools' range rule (``[minimum, maximum]`` widened by ``|scale| · 1e-6``,
skipped for a raw value in the signal's value table), and the layouts the decoder reads
(:func:`~amrbridge.can.fastdecode.signal_layout`): one ``struct`` ``pack_into`` per byte-aligned field, a
shift and a mask per bit field. Why: ``cantools.Message.encode`` in strict mode costs ~6 µs per frame (its
generic checks of the signal mapping, two bitstruct packs, big-integer unions), the generated code ~1.5 µs;
a control tick sends one setpoint per wheel (``benchmarks/setpoints.py``: a tick's frames 2.4× cheaper).
A message the layouts do not cover (multiplexed, a field straddling bytes, overlapping signals) and a mapping
with other names than the message's signals go to cantools itself.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from amrbridge.can.fastdecode import SignalLayout, signal_layout

if TYPE_CHECKING:
    from cantools.database.can.message import Message

__all__ = ["EncodeRefused", "Encoder", "compile_encoder"]


class EncodeRefused(ValueError):
    """A signal value this message cannot carry: outside its DBC range, or a raw value its bits cannot hold."""


@dataclass(frozen=True, slots=True)
class Encoder:
    """``pack(values) -> bytearray``: the payload of ``values`` (physical, one per signal of the message).
    ``fast`` is False for the cantools fallback; ``source`` is the generated code."""

    message: str
    pack: Callable[[Mapping[str, float]], bytearray]
    fast: bool
    source: str | None


def _bits(lay: SignalLayout) -> set[int]:
    """The payload bits a layout writes (bit 8·byte + k is bit k of that byte)."""
    if lay.is_field:
        return set(range(8 * lay.byte, 8 * (lay.byte + lay.size)))
    return {8 * lay.byte + lay.shift + k for k in range(lay.length)}


def _raw_limits(lay: SignalLayout) -> tuple[int, int]:
    if lay.signed:
        return -(1 << (lay.length - 1)), (1 << (lay.length - 1)) - 1
    return 0, (1 << lay.length) - 1


def _range_fits(conv: Any, lo: float, hi: float, lay: SignalLayout) -> bool:
    """Every value the range check lets through has a raw value the signal's bits hold (the raw value is
    monotonic in the physical one), so the generated code need not check the bits too. Not with a value
    table: its entries skip the range check."""
    if conv.choices or not (math.isfinite(lo) and math.isfinite(hi)):
        return False
    rlo, rhi = _raw_limits(lay)
    a, b = conv.numeric_scaled_to_raw(lo), conv.numeric_scaled_to_raw(hi)
    return rlo <= min(a, b) and max(a, b) <= rhi


def _generate(message: Message) -> tuple[str, dict[str, Any]] | None:
    if message.is_multiplexed() or message.is_container:
        return None
    layouts = []
    taken: set[int] = set()
    for signal in message.signals:
        lay = signal_layout(signal)
        if lay is None:
            return None
        bits = _bits(lay)
        if bits & taken:  # cantools ORs overlapping signals; a pack_into would overwrite
            return None
        taken |= bits
        layouts.append(lay)
    ns: dict[str, Any] = {"_bytearray": bytearray, "_refused": _refusal(message)}
    body = [f"    buf = _bytearray({message.length})"]
    for i, (signal, lay) in enumerate(zip(message.signals, layouts, strict=True)):
        conv = signal.conversion
        ns[f"_raw{i}"] = conv.numeric_scaled_to_raw  # cantools' own rounding
        body += [f"    v = values[{signal.name!r}]", f"    r = _raw{i}(v)"]
        tol = abs(conv.scale) * 1e-6
        lo = -math.inf if signal.minimum is None else signal.minimum - tol
        hi = math.inf if signal.maximum is None else signal.maximum + tol
        if signal.minimum is not None or signal.maximum is not None:
            test = f"(v < {lo!r} or v > {hi!r})"  # as cantools compares: a NaN fails the conversion instead
            if conv.choices:  # cantools skips the range check for a raw value in the value table
                ns[f"_choices{i}"] = frozenset(conv.choices)
                test += f" and r not in _choices{i}"
            body += [f"    if {test}:", f"        raise _refused({i}, v, 'range')"]
        if not lay.is_float and not _range_fits(conv, lo, hi, lay):
            rlo, rhi = _raw_limits(lay)
            body += [f"    if not ({rlo} <= r <= {rhi}):", f"        raise _refused({i}, r, 'bits')"]
        if lay.is_field:
            ns[f"_pack{i}"] = struct.Struct((lay.order or "<") + lay.code).pack_into  # type: ignore[operator]
            body.append(f"    _pack{i}(buf, {lay.byte}, r)")
        else:
            mask = (1 << lay.length) - 1
            body.append(f"    buf[{lay.byte}] |= (r & {mask}) << {lay.shift}" if lay.shift
                        else f"    buf[{lay.byte}] |= r & {mask}")
    source = "def _encode(values):\n" + "\n".join(body + ["    return buf"]) + "\n"
    return source, ns


def _refusal(message: Message) -> Callable[[int, float, str], EncodeRefused]:
    signals = message.signals

    def refused(index: int, value: float, why: str) -> EncodeRefused:
        s = signals[index]
        if why == "range":
            return EncodeRefused(f'signal "{s.name}" = {value!r} outside [{s.minimum}, {s.maximum}] in message '
                                 f'"{message.name}"')
        return EncodeRefused(f'signal "{s.name}": raw value {value!r} does not fit its {s.length} '
                             f'{"signed" if s.is_signed else "unsigned"} bits in message "{message.name}"')

    return refused


def compile_encoder(message: Message) -> Encoder:
    """Build the encoder of ``message``. Its ``pack(values)`` raises :class:`EncodeRefused` where cantools'
    strict ``encode`` raises EncodeError (a value out of range, a signal missing or unknown) or its bitstruct
    an OverflowError (raw bits), and the ValueError / OverflowError of cantools' own conversion (NaN, inf)."""
    generated = _generate(message)
    if generated is None:
        return Encoder(message.name, _fallback(message), False, None)
    source, ns = generated
    exec(compile(source, f"<fastencode {message.name}>", "exec"), ns)  # noqa: S102
    fast, slow, known = ns["_encode"], _fallback(message), frozenset(s.name for s in message.signals)

    def pack(values: Mapping[str, float]) -> bytearray:
        if values.keys() != known:  # a signal missing or one the message lacks: cantools names it
            return slow(values)
        return fast(values)

    return Encoder(message.name, pack, True, source)


def _fallback(message: Message) -> Callable[[Mapping[str, float]], bytearray]:
    import bitstruct
    from cantools.database.errors import EncodeError

    encode = message.encode

    def pack(values: Mapping[str, float]) -> bytearray:
        try:
            return bytearray(encode(dict(values), scaling=True, strict=True))
        except (EncodeError, KeyError, bitstruct.Error) as exc:  # the generated code's one error type
            raise EncodeRefused(f'message "{message.name}": {exc}') from None

    return pack
