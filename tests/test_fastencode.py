"""The precompiled encoders (amrbridge/can/fastencode.py) against cantools' strict ``Message.encode``, the
source of truth: the same bytes for every value cantools takes, a refusal for every value it refuses — over
every message of the three shipped profiles and a DBC of the layouts those do not have (Motorola bit fields,
signed bit fields, floats, value tables outside the range, offsets, negative and integer scales, no range, a
range wider than the bits)."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amrbridge.can.fastencode import EncodeRefused, compile_encoder
from amrbridge.can.protocol import FrameError, ProtocolSpec, WheelLink, compile_protocol

DBC_DIR = Path(__file__).resolve().parents[1] / "amrbridge" / "data" / "dbc"

HEADER = """VERSION ""
NS_ :
BS_:
BU_: HOST DRV
"""

LAYOUTS_DBC = HEADER + """
BO_ 300 MOTO: 8 HOST
 SG_ Nib : 7|4@0+ (1,0) [0|9] "" DRV
 SG_ SNib : 3|4@0- (0.5,1) [-2|4] "" DRV
 SG_ Word : 15|16@0- (-0.25,10) [-100|100] "" DRV
 SG_ Free : 31|16@0+ (1,0) [0|0] "" DRV
 SG_ Int : 48|8@1- (2,-4) [-200|200] "" DRV
 SG_ Bit : 56|1@1+ (1,0) [0|1] "" DRV
 SG_ Mode : 60|3@1+ (1,0) [0|2] "" DRV

BO_ 301 FLOATS: 8 HOST
 SG_ F32 : 0|32@1- (1,0) [-1000|1000] "" DRV
 SG_ F32Free : 39|32@0- (0.5,0) [0|0] "" DRV

BO_ 302 DOUBLE: 8 HOST
 SG_ F64 : 0|64@1- (1,0) [0|0] "" DRV

BO_ 303 STRADDLE: 4 HOST
 SG_ Wide : 4|12@1+ (1,0) [0|4095] "" DRV
 SG_ Tail : 16|16@1+ (0.1,0) [0|100] "" DRV

BO_ 305 WIDE: 2 HOST
 SG_ Over : 0|8@1+ (1,0) [0|300] "" DRV
 SG_ SOver : 8|4@1- (1,0) [-20|20] "" DRV

BO_ 304 MUXED: 8 HOST
 SG_ Sel M : 0|8@1+ (1,0) [0|1] "" DRV
 SG_ A m0 : 8|16@1+ (1,0) [0|0] "" DRV
 SG_ B m1 : 8|16@1- (0.5,0) [0|0] "" DRV

SIG_VALTYPE_ 301 F32 : 1;
SIG_VALTYPE_ 301 F32Free : 1;
SIG_VALTYPE_ 302 F64 : 2;
VAL_ 300 Mode 0 "OFF" 1 "ON" 2 "AUTO" 7 "SNA" ;
"""

OVERLAP_DBC = HEADER + """
BO_ 310 OVERLAP: 2 HOST
 SG_ Low : 0|8@1+ (1,0) [0|255] "" DRV
 SG_ Mid : 4|4@1+ (1,0) [0|15] "" DRV
"""


def _messages() -> list:
    out = []
    for name in ("amr_drive.dbc", "odrive_cansimple.dbc", "vesc.dbc"):
        out += cantools.database.load_file(str(DBC_DIR / name), strict=True).messages
    return out + cantools.database.load_string(LAYOUTS_DBC, strict=True).messages


def _shape(message) -> tuple:
    return message.length, tuple((s.start, s.length, s.byte_order, s.is_signed, s.is_float, s.scale, s.offset,
                                  s.minimum, s.maximum, tuple(sorted(s.choices or {}))) for s in message.signals)


MESSAGES = _messages()
LAYOUTS = {"MOTO", "FLOATS", "DOUBLE", "STRADDLE", "WIDE", "MUXED"}
SHIPPED = MESSAGES[:-len(LAYOUTS)]
# one message per shape: the profiles repeat a handful per node id, and hypothesis should spend its examples
# on the layouts, not on ODrive's axis 37
DISTINCT = list({_shape(m): m for m in MESSAGES if m.name != "MUXED"}.values())


def cantools_encode(message, values) -> bytes | None:
    """cantools' strict encode, or None where it refuses."""
    try:
        return bytes(message.encode(dict(values), scaling=True, strict=True))
    except (cantools.database.errors.EncodeError, OverflowError, ValueError):  # ValueError: NaN; Overflow: bits
        return None


def fast_encode(message, values) -> bytes | None:
    try:
        return bytes(compile_encoder(message).pack(values))
    except (EncodeRefused, OverflowError):  # what Frame.encode turns into FrameError("range")
        return None


def value_of(draw, signal) -> float:
    """A physical value around the signal's range: inside, at and just past its ends, far out, on a raw step
    or between two, a value-table entry."""
    lo = signal.minimum if signal.minimum is not None else -1e4
    hi = signal.maximum if signal.maximum is not None else 1e4
    span = max(hi - lo, 1.0)
    tol = abs(signal.scale) * 1e-6
    raw = draw(st.integers(-(1 << signal.length), 1 << signal.length))
    choices = [signal.conversion.raw_to_scaled(k, decode_choices=False) for k in (signal.choices or {})]
    return draw(st.one_of(
        st.floats(lo - 2 * span, hi + 2 * span, allow_nan=False, allow_infinity=False),
        st.floats(lo, hi, allow_nan=False, allow_infinity=False),
        st.sampled_from([lo, hi, lo - tol / 2, hi + tol / 2, lo - 3 * tol, hi + 3 * tol, 0, 0.0]),
        st.just(raw * signal.scale + signal.offset),
        st.just((raw + 0.5) * signal.scale + signal.offset),
        st.integers(int(lo) - 2, int(hi) + 2),
        *([st.sampled_from(choices)] if choices else []),
    ))


def test_the_shipped_profiles_and_the_layouts_take_the_generated_path():
    """Else the equality below would compare cantools with itself."""
    assert SHIPPED and all(compile_encoder(m).fast for m in SHIPPED)
    assert not {m.name for m in SHIPPED} & LAYOUTS
    fast = {m.name: compile_encoder(m).fast for m in MESSAGES if m.name in LAYOUTS}
    assert fast == {"MOTO": True, "FLOATS": True, "DOUBLE": True, "STRADDLE": False, "WIDE": True, "MUXED": False}


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_bytes_and_the_refusals_equal_cantools(data):
    message = data.draw(st.sampled_from(DISTINCT))
    values = {s.name: value_of(data.draw, s) for s in message.signals}
    assert fast_encode(message, values) == cantools_encode(message, values), (message.name, values)


def test_in_range_values_are_encoded_not_refused():
    """The hypothesis test would pass if both refused everything: every signal at its range's ends (0 where it
    has none) encodes, and decodes back to the value."""
    for message in [m for m in DISTINCT if compile_encoder(m).fast and m.name != "WIDE"]:  # WIDE: on purpose
        for pick in (lambda s: s.minimum, lambda s: s.maximum):
            values = {s.name: pick(s) if pick(s) is not None else 0 for s in message.signals}
            data = compile_encoder(message).pack(values)
            back = message.decode(bytes(data), decode_choices=False)
            for s in message.signals:
                step = abs(s.scale) / 2 + 1e-6
                assert back[s.name] == pytest.approx(values[s.name], abs=step), (message.name, s.name)


def test_overlapping_signals_go_to_cantools():
    (message,) = cantools.database.load_string(OVERLAP_DBC, strict=False).messages
    enc = compile_encoder(message)
    assert not enc.fast
    for low, mid in ((0x0F, 0xA), (0, 0), (0xF0, 0x1), (300, 2)):
        assert fast_encode(message, {"Low": low, "Mid": mid}) == cantools_encode(message, {"Low": low, "Mid": mid})


def test_a_missing_or_unknown_signal_is_refused_by_name():
    message = next(m for m in MESSAGES if m.name == "SETPOINT_1")
    enc = compile_encoder(message)
    full = {s.name: 0 for s in message.signals}
    with pytest.raises(EncodeRefused, match="SETPOINT_1"):
        enc.pack({k: v for k, v in full.items() if k != "VelocityCmd"})
    with pytest.raises(EncodeRefused, match="Velocity_typo"):
        enc.pack({**full, "Velocity_typo": 1.0})


@pytest.mark.parametrize("speed", [327.68, -327.7, 1e12, -1e300])
def test_a_setpoint_beyond_the_dbc_range_is_a_range_error_and_no_frame(speed):
    p = compile_protocol(ProtocolSpec("amr_drive", None, (WheelLink("left", 1, gear_ratio=1.0, ticks_per_rev=4096),)))
    with pytest.raises(FrameError) as e:
        p.encode_setpoint(0, speed)
    assert e.value.reason == "range" and "VelocityCmd" in str(e.value)
    (msg,) = p.encode_setpoint(0, 327.67)
    assert int.from_bytes(msg.data[0:2], "little", signed=True) == 32767
    assert math.isclose(p.decode_setpoint(msg)[1], 327.67)
