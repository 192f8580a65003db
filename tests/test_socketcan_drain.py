"""socketcan_drain reads what python-can's SocketCAN ``capture_message`` reads, frame for frame.

The independent reference is python-can itself: every datagram the drain reads (through a recording proxy of
the socket, so both see the same bytes, ancillary stamp and flags) is handed to ``capture_message`` too, and
the two messages must be equal in every field python-can sets (timestamp included, exactly). Datagrams are
arbitrary ``struct can_frame`` / ``canfd_frame`` bytes (hypothesis), not only the ones python-can builds.
"""

from __future__ import annotations

import socket
import struct

import can
import pytest
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import build_can_frame, capture_message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amrbridge.can.socketcan_drain import drain, drainer
from tests.socket_bus import SocketPairBus

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
          "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


class Recording:
    """The socket, and every recvmsg result it gave."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.got = sock, []

    def recvmsg(self, *args):
        r = self.sock.recvmsg(*args)
        self.got.append(r)
        return r


class Replay:
    """A socket that gives ``capture_message`` the recorded results, one per call."""

    def __init__(self, got) -> None:
        self.got = list(got)

    def recvmsg(self, *args):
        return self.got.pop(0)


def pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    a.setsockopt(socket.SOL_SOCKET, constants.SO_TIMESTAMPNS, 1)
    return a, b


def drained_one(msg: can.Message) -> can.Message:
    """``msg`` sent as the kernel's frame through a socket pair, and the one message the drain reads back."""
    a, b = pair()
    try:
        b.send(build_can_frame(msg))
        batch: list[can.Message] = []
        drain(a, "can0", batch, 10)
    finally:
        a.close()
        b.close()
    (m,) = batch
    return m


def as_dict(m: can.Message) -> dict:
    return {f: getattr(m, f) for f in FIELDS}


datagram = st.one_of(
    st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 8), st.integers(0, 255), st.integers(0, 255),
              st.binary(min_size=8, max_size=8)).map(lambda t: struct.pack("=IBB1xB8s", *t)),  # classic: 16 bytes
    st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 64), st.integers(0, 255), st.integers(0, 255),
              st.binary(min_size=64, max_size=64)).map(lambda t: struct.pack("=IBB1xB64s", *t)),  # FD: 72 bytes
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(datagram, min_size=1, max_size=40), channel=st.sampled_from(["can0", "vcan3"]))
def test_every_datagram_reads_as_python_cans_capture_message_reads_it(frames, channel):
    a, b = pair()
    try:
        for f in frames:
            b.send(f)
        rec, batch = Recording(a), []
        drain(rec, channel, batch, 10_000)  # type: ignore[arg-type]
        assert len(rec.got) == len(frames)  # (the last recvmsg found the socket empty: BlockingIOError)
        replay = Replay(rec.got)
        ref = [capture_message(replay) for _ in frames]  # type: ignore[arg-type]
        for m in ref:
            m.channel = m.channel or channel  # SocketcanBus._recv_internal: default to the bus' own channel
    finally:
        a.close()
        b.close()
    assert [as_dict(m) for m in batch] == [as_dict(m) for m in ref]


@given(msg=st.builds(
    can.Message, arbitration_id=st.integers(0, 0x7FF), is_extended_id=st.just(False),
    data=st.binary(max_size=8), is_remote_frame=st.booleans(), is_error_frame=st.booleans()))
@settings(max_examples=100, deadline=None)
def test_a_frame_python_can_builds_comes_back_with_its_fields(msg):
    m = drained_one(msg)
    assert (m.arbitration_id, bytes(m.data), m.dlc, m.is_remote_frame, m.is_error_frame, m.is_extended_id) == (
        msg.arbitration_id, bytes(msg.data), len(msg.data), msg.is_remote_frame, msg.is_error_frame, False)


def test_the_limit_is_kept_and_the_rest_stays_in_the_socket_in_order():
    a, b = pair()
    try:
        for i in range(10):
            b.send(build_can_frame(can.Message(arbitration_id=0x100 + i, is_extended_id=False)))
        first: list[can.Message] = []
        drain(a, "can0", first, 4)
        rest: list[can.Message] = []
        drain(a, "can0", rest, 100)
        more: list[can.Message] = []
        drain(a, "can0", more, 100)  # empty socket: returns at once, nothing added
    finally:
        a.close()
        b.close()
    assert [m.arbitration_id for m in first] == [0x100 + i for i in range(4)]
    assert [m.arbitration_id for m in rest] == [0x100 + i for i in range(4, 10)]
    assert more == []


@pytest.mark.parametrize("bad, match", [(b"", "other end closed"), (b"\x00" * 20, "20 bytes"),
                                        (struct.pack("=IBB1xB64s", 0x1, 65, 0, 0, b"\0" * 64), "data length 65")])
def test_what_is_not_a_frame_is_a_link_error_after_the_frames_before_it(bad, match):
    a, b = pair()
    try:
        b.send(build_can_frame(can.Message(arbitration_id=0x201, data=b"\x01", is_extended_id=False)))
        b.send(bad) if bad else b.close()
        batch: list[can.Message] = []
        with pytest.raises(can.CanOperationError, match=match):
            drain(a, "can0", batch, 100)
    finally:
        a.close()
        b.close()
    assert [(m.arbitration_id, bytes(m.data)) for m in batch] == [(0x201, b"\x01")]


def test_a_closed_socket_is_a_link_error():
    a, b = pair()
    a.close()
    b.close()
    with pytest.raises(can.CanOperationError):
        drain(a, "can0", [], 10)


def test_the_drain_serves_python_cans_socketcan_bus_only_with_kernel_filters():
    bus = SocketPairBus()
    try:
        assert drainer(bus) is not None  # no filters: every frame is wanted, nothing to filter in software
        bus.set_filters([{"can_id": 0x201, "can_mask": 0x7FF}])  # no kernel filters here: python-can's fallback
        assert drainer(bus) is None  # ... filters in recv, so recv it is
        bus._is_filtered = True  # noqa: SLF001 - as after the kernel accepted the filters
        assert drainer(bus) is not None
    finally:
        bus.shutdown()
    virtual = can.Bus(interface="virtual", channel="drain-test")
    try:
        assert drainer(virtual) is None
    finally:
        virtual.shutdown()


def test_the_comparison_covers_every_attribute_python_cans_message_has():
    # the drain builds a Message slot by slot: an attribute python-can added would be missing from it, and the
    # equality above would not look at it
    assert set(can.Message.__slots__) - {"__weakref__"} == set(FIELDS)
    m = drained_one(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x05"))
    assert type(m) is can.Message
    assert m.equals(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x05", channel="can0",
                                timestamp=m.timestamp), timestamp_delta=0.0)  # python-can's own comparison


def test_a_python_can_whose_message_has_other_attributes_is_read_with_recv(monkeypatch):
    import amrbridge.can.socketcan_drain as sd
    bus = SocketPairBus()
    try:
        assert drainer(bus) is not None
        monkeypatch.setattr(sd, "_SLOTS_KNOWN", False)  # as computed at import from such a Message
        assert drainer(bus) is None
    finally:
        bus.shutdown()
