"""The leak fixture of tests/conftest.py catches what it promises, spares what it should, honours ``leaks``.

A small suite with one leak of each kind runs in a pytest subprocess under a copy of the root conftest
(with a 1 s grace period instead of 5 s, so the leaking tests do not cost 15 s). And the leak the issue
reports in the bridge, reproduced under the real fixture.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from amrbridge import Bridge
from amrbridge.errors import LinkError
from amrbridge.service import State
from amrbridge.service import bridge as bridge_module
from tests.helpers import test_config, wait_until

pytest_plugins = ("pytester",)

SUITE = '''
import threading, time
import can, pytest, zenoh

KEEP = []

def quiet_zenoh():
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", "[]")
    return c

def test_clean():
    can.Bus(interface="virtual", channel="clean").shutdown()
    zenoh.open(quiet_zenoh()).close()

def test_leaks_a_virtual_bus():
    KEEP.append(can.Bus(interface="virtual", channel="left-open"))

def test_leaks_a_reader_thread():
    stop = threading.Event()
    KEEP.append(stop)
    threading.Thread(target=stop.wait, name="can-reader", daemon=True).start()

def test_leaks_a_zenoh_session():
    KEEP.append(zenoh.open(quiet_zenoh()))

def test_a_reader_ending_within_the_grace_period_is_no_leak():
    threading.Thread(target=time.sleep, args=(0.3,), name="can-reader", daemon=True).start()

@pytest.mark.leaks("a known bug elsewhere")
def test_known_leak():
    KEEP.append(can.Bus(interface="virtual", channel="known"))

def test_after_the_leaks_nobody_else_is_blamed():
    assert len(KEEP) == 4
'''


def test_the_leak_fixture(pytester):
    conftest = (Path(__file__).parent / "conftest.py").read_text()
    assert "GRACE = 5.0" in conftest
    pytester.makeconftest(conftest.replace("GRACE = 5.0", "GRACE = 1.0"))
    pytester.makeini("[pytest]\nmarkers =\n    leaks(reason): known leak\naddopts = --strict-markers\n")
    pytester.makepyfile(test_suite=SUITE)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", timeout=120)
    result.assert_outcomes(passed=7, errors=3)
    result.stdout.fnmatch_lines([
        "*ERROR at teardown of test_leaks_a_virtual_bus*",
        "*test_leaks_a_virtual_bus leaked: virtual CAN bus(es) not shut down: 'left-open' ×1*",
        "*test_leaks_a_reader_thread leaked: 1 CAN reader thread(s) still running (can-reader)*",
        "*test_leaks_a_zenoh_session leaked: 1 Zenoh session(s) not closed*",
        "*known leaks (@pytest.mark.leaks)*",
        "*test_known_leak: virtual CAN bus(es) not shut down: 'known' ×1 — a known bug elsewhere",
    ])
    assert "test_known_leak leaked" not in result.stdout.str()


@pytest.mark.leaks("issue 9: the bridge's reconnect task lives outside its supervised tasks; when the bus fails, "
                   "the first retry fails too and the bridge is left during the backoff, the retry opens a new bus "
                   "and reader after shutdown (the service rewrite fixes it; then drop this marker)")
@pytest.mark.parametrize("run", range(3))
async def test_leaving_the_bridge_while_it_reconnects_leaves_no_reader(monkeypatch, run):
    """The issue's reproduction (it leaks in about a third of the runs here); one bridge per test, so that a
    leaked retry of one run cannot reach into the next."""
    real_open = bridge_module.open_bus_from_section
    buses: list = []
    link = {"failing": False, "refused": 0}  # refused: retries refused while failing

    def flaky_open(*args, **kwargs):
        if link["failing"]:
            link["refused"] += 1
            raise LinkError("the bus is still gone (test)")
        buses.append(real_open(*args, **kwargs))
        return buses[-1]

    monkeypatch.setattr(bridge_module, "open_bus_from_section", flaky_open)
    async with Bridge(test_config(), simulate=True) as bridge:
        runner = asyncio.create_task(bridge.run())
        assert await asyncio.to_thread(wait_until, lambda: bridge.state is State.RUNNING)
        assert len(buses) == 1
        link["failing"] = True
        buses[0].shutdown()  # the bus goes away under the reader
        assert await asyncio.to_thread(wait_until, lambda: link["refused"] > 0)  # the first retry failed
        link["failing"] = False
        bridge.stop()
        await runner
