"""The hand-over from Zenoh's threads to the loop (service/handoff.py): latest per publisher, counts by name,
e-stop samples folded into one flag."""

from __future__ import annotations

import asyncio
import threading

from tests.helpers import wait_until


async def test_the_latest_item_of_each_source_is_delivered_once_in_arrival_order():
    from amrbridge.service.handoff import CommandSlot

    got: list[list] = []
    slot = CommandSlot(asyncio.get_running_loop(), got.append)

    def burst() -> None:  # another thread, before the loop runs the delivery
        for k in range(1000):
            slot.put("operator" if k % 2 else "other", k)
        slot.count("bad:schema")
        slot.count("bad:schema")

    t = threading.Thread(target=burst)
    t.start()
    t.join()
    await asyncio.sleep(0.05)
    assert got == [[998, 999]]  # one wake-up; each source's newest, in the order they came
    assert slot.take_counts() == {"stale": 998, "bad:schema": 2} and slot.take_counts() == {}


async def test_estop_samples_fold_into_engaged_and_the_last_action():
    from amrbridge.messages import EstopAction
    from amrbridge.service.handoff import EstopSlot

    got: list[tuple[bool, EstopAction]] = []
    slot = EstopSlot(asyncio.get_running_loop(), lambda engage, last: got.append((engage, last)))

    def samples() -> None:
        for _ in range(100_000):
            slot.put(EstopAction.ENGAGE, engage=True)
        slot.put(EstopAction.CLEAR, engage=False)

    t = threading.Thread(target=samples)  # the loop is blocked meanwhile: one delivery for the lot
    t.start()
    t.join()
    await asyncio.to_thread(wait_until, lambda: got, 5)
    await asyncio.sleep(0.05)
    assert got == [(True, EstopAction.CLEAR)] and slot.samples == 100_001  # engaged, then cleared: both seen
