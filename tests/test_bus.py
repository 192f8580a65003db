"""Bus opening and the asyncio frame reader on python-can's virtual bus (vcan: tests/vcan/)."""

import asyncio
import uuid

import can
import pytest

from amrbridge.can.bus import FrameReader, open_bus, send
from amrbridge.errors import LinkError


def channel() -> str:
    return f"t-{uuid.uuid4().hex[:8]}"


def test_unknown_interface_is_a_link_error():
    with pytest.raises(LinkError, match="nosuchbus:x"):
        open_bus("nosuchbus", "x")


async def test_reader_delivers_every_frame_in_order_in_batches():
    ch = channel()
    rx = open_bus("virtual", ch)
    tx = open_bus("virtual", ch)
    got: list[can.Message] = []
    batches = []
    done = asyncio.Event()
    n = 5000

    def on_frames(batch):
        batches.append(len(batch))
        got.extend(batch)
        if len(got) >= n:
            done.set()

    reader = FrameReader(rx, on_frames)
    reader.start()
    try:
        assert reader.mode == "thread"  # the virtual bus has no file descriptor
        for i in range(n):  # a burst far faster than a real bus
            tx.send(can.Message(arbitration_id=0x200 + (i % 4), data=i.to_bytes(4, "little"),
                                is_extended_id=False))
        await asyncio.wait_for(done.wait(), 10)
    finally:
        reader.stop()
        reader.stop()  # idempotent
        rx.shutdown()
        tx.shutdown()
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
    assert max(batches) > 1  # drained several ready frames per wake-up
    assert all(m.timestamp > 0 for m in got)


async def test_software_filters_on_the_virtual_bus():
    ch = channel()
    rx = open_bus("virtual", ch, can_filters=[{"can_id": 0x201, "can_mask": 0x7FF, "extended": False}])
    tx = open_bus("virtual", ch)
    got = []
    seen = asyncio.Event()

    def on_frames(batch):
        got.extend(batch)
        if any(m.arbitration_id == 0x201 for m in batch):
            seen.set()

    reader = FrameReader(rx, on_frames)
    reader.start()
    try:
        tx.send(can.Message(arbitration_id=0x300, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x201, data=b"\x02", is_extended_id=False))
        await asyncio.wait_for(seen.wait(), 5)
    finally:
        reader.stop()
        rx.shutdown()
        tx.shutdown()
    assert [m.arbitration_id for m in got] == [0x201]


def test_send_failure_is_a_link_error():
    bus = open_bus("virtual", channel())
    bus.shutdown()
    with pytest.raises(LinkError, match="send 0x123 failed"):
        send(bus, can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))
