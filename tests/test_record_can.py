"""The CAN recorder on the in-process virtual bus: every frame of every sender, read back by python-can."""

from __future__ import annotations

import dataclasses
import uuid

import can
import pytest

from amrbridge.can.recorder import CanRecorder, check_log_path
from amrbridge.config import load_config
from amrbridge.errors import ConfigError, LinkError
from tests.helpers import wait_until


def section():
    cfg = load_config()
    return dataclasses.replace(cfg.can, interface="virtual", channel=f"rec-{uuid.uuid4().hex[:8]}")


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".log.gz"])
def test_every_frame_of_both_senders_is_written(tmp_path, suffix):
    can_section = section()
    path = tmp_path / f"x{suffix}"
    a = can.Bus(interface="virtual", channel=can_section.channel)
    b = can.Bus(interface="virtual", channel=can_section.channel)
    sent = []
    try:
        with CanRecorder(path, can_section) as rec:
            for k in range(300):  # a burst, from two handles (bridge and drives)
                msg = can.Message(arbitration_id=0x100 + k % 7, data=bytes([k % 256, 1, 2]), is_extended_id=False)
                (a if k % 2 else b).send(msg)
                sent.append((msg.arbitration_id, bytes(msg.data)))
            assert wait_until(lambda: rec.frames >= 300, timeout=10)
        rec.stop()  # twice is safe
    finally:
        a.shutdown()
        b.shutdown()
    assert rec.frames == 300
    with can.LogReader(path) as reader:
        got = [(m.arbitration_id, bytes(m.data)) for m in reader]
    assert got == sent


def test_frames_still_queued_at_stop_are_not_lost(tmp_path):
    can_section = section()
    path = tmp_path / "x.log"
    a = can.Bus(interface="virtual", channel=can_section.channel)
    try:
        rec = CanRecorder(path, can_section).start()
        for k in range(50):
            a.send(can.Message(arbitration_id=0x200, data=[k]))
        rec.stop()  # at once: whatever the notifier had not read yet is drained
    finally:
        a.shutdown()
    with can.LogReader(path) as reader:
        assert [m.data[0] for m in reader] == list(range(50))


@pytest.mark.parametrize("name, message", [("x.pcap", "unknown log format"), ("x", "unknown log format"),
                                           ("x.blf.gz", "unknown log format"), ("no/dir/x.log", "no such directory")])
def test_bad_paths_are_refused_naming_the_option(tmp_path, name, message):
    with pytest.raises(ConfigError, match=message) as err:
        check_log_path(tmp_path / name)
    assert err.value.path == "--record-can"


def test_a_bus_that_cannot_open_leaves_nothing_behind(tmp_path):
    bad = dataclasses.replace(section(), interface="no_such_interface")
    rec = CanRecorder(tmp_path / "x.log", bad)
    with pytest.raises(LinkError):
        rec.start()
    rec.stop()
    assert rec.frames == 0
