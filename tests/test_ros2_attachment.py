"""The 33-byte attachment of rmw_zenoh ≥ 0.2.5, against its layout in rmw_zenoh's docs/design.md written out
byte by byte here."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from amrbridge.ros2.attachment import ATTACHMENT_SIZE, GID_SIZE, decode_attachment, encode_attachment, gid_for

GID = bytes(range(0xA0, 0xB0))


def test_layout():
    seq, stamp = 1, 1_700_000_000_123_456_789  # ns since the epoch
    data = encode_attachment(seq, stamp, GID)
    assert len(data) == ATTACHMENT_SIZE == 33
    # 8 bytes sequence number LE, 8 bytes timestamp LE, 1 byte GID length (16), 16 bytes GID
    assert data[:8] == b"\x01" + b"\x00" * 7
    assert data[8:16] == bytes((stamp >> (8 * i)) & 0xFF for i in range(8))
    assert data[16] == 0x10
    assert data[17:] == GID


def test_negative_and_large_values_are_twos_complement():
    data = encode_attachment(-1, 2**63 - 1, GID)
    assert data[:8] == b"\xff" * 8 and data[8:16] == b"\xff" * 7 + b"\x7f"


@given(st.integers(-(2**63), 2**63 - 1), st.integers(-(2**63), 2**63 - 1), st.binary(min_size=16, max_size=16))
def test_roundtrip(seq, stamp, gid):
    a = decode_attachment(encode_attachment(seq, stamp, gid))
    assert (a.sequence_number, a.source_timestamp, a.gid) == (seq, stamp, gid)


@pytest.mark.parametrize("seq, stamp, gid", [(2**63, 0, GID), (0, -(2**63) - 1, GID), (1, 0, GID[:15]),
                                             (1, 0, GID + b"\0")])
def test_bad_values(seq, stamp, gid):
    with pytest.raises(ValueError):
        encode_attachment(seq, stamp, gid)


@pytest.mark.parametrize("data", [b"", b"\0" * 32, b"\0" * 34, b"\0" * 16 + b"\x0f" + b"\0" * 16,
                                  # the pre-0.2.5 format: a zenoh-ext serialized key/value map
                                  b"\x03\x0fsequence_number\x08" + b"\0" * 8])
def test_bad_attachments(data):
    with pytest.raises(ValueError):
        decode_attachment(data)


def test_gid_is_stable_and_per_token():
    a, b = "@ros2_lv/0/z/0/1/MP/%/%/n/%odom/T/H/1:2:1,10:,:,:,,", "@ros2_lv/0/z/0/2/MP/%/%/n/%tf/T/H/1:2:1,10:,:,:,,"
    assert gid_for(a) == gid_for(a) and len(gid_for(a)) == GID_SIZE
    assert gid_for(a) != gid_for(b)
