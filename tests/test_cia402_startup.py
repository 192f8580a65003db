"""Start-up of CiA 402 drives by the master, on python-can's virtual bus, checked byte by byte.

The expected frames are written out below from CiA 301 (NMT, SDO expedited transfer, the PDO mapping procedure,
heartbeat objects) and CiA 402 (objects 0x6040..0x6085, the state machine) — not from the code under test. A
spy on the same channel records every frame. The failure paths use ``ScriptedDrive``, a CANopen slave written
in a few lines here from the same standards (not amrbridge's simulator), that fails one step on purpose."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time
import uuid

import can
import pytest
from canopen.profiles.p402 import State402

import amrbridge.can.cia402.master as master_module
from amrbridge import Bridge
from amrbridge.can.bus import FrameReader, open_bus
from amrbridge.can.cia402.master import Cia402Error, Cia402Master
from amrbridge.can.protocol import compile_protocol
from amrbridge.sim.cia402_drive import Cia402Firmware
from tests.helpers import ROOT, test_config, wait_for

DIFF = ROOT / "config" / "cia402_differential.yaml"
TAU = 2 * math.pi


def frames(text: str) -> list[tuple[int, bytes]]:
    """'601 2F 60 60 00 03 00 00 00  # comment' lines → [(0x601, b'...')]."""
    out = []
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if line:
            cob, *data = line.split()
            out.append((int(cob, 16), bytes(int(b, 16) for b in data)))
    return out


def master_frames_pv(n: int) -> list[tuple[int, bytes]]:
    """What the master sends to drive n (pv, host node 0x7F, heartbeat 100 ms, consumer 500 ms) in start-up.
    SDO (CiA 301 7.2.4.3): byte 0 = 0x2F / 0x2B / 0x23 expedited download of 1 / 2 / 4 bytes, 0x40 upload;
    bytes 1-2 index (little endian), byte 3 sub-index, bytes 4-7 data (little endian)."""
    # limits (cia402_differential.yaml): ψ̇ = (v ∓ ω·d/2)/r → |ψ̈| ≤ (a + α·d/2)/r, in velocity units per second
    acc = math.ceil((1.5 + 0.25 * 4.0) / 0.1 * 10 * 4096 / TAU)  # 162975 = 0x00027C9F
    dec = math.ceil((3.0 + 0.25 * 4.0) / 0.1 * 10 * 4096 / TAU)  # 260760 = 0x0003FA98
    assert (acc, dec) == (0x27C9F, 0x3FA98)
    t, r = 0x80 + n, n  # low bytes of the TPDO (0x180 + n) and RPDO (0x200 + n) COB-IDs
    return frames(f"""
        000 82 {n:02X}                    # NMT reset communication of node n
        6{n:02X} 2F 60 60 00 03 00 00 00  # 0x6060 modes of operation = 3, profile velocity
        6{n:02X} 40 61 60 00 00 00 00 00  # upload 0x6061 modes of operation display
        # TPDO1: PDO invalid (bit 31; bit 30: no RTR), transmission type 255, event timer 10 ms, mapping
        # (count 0, 0x6064:00 32 bit, 0x606C:00 32 bit, count 2), PDO valid
        6{n:02X} 23 00 18 01 {t:02X} 01 00 C0
        6{n:02X} 2F 00 18 02 FF 00 00 00
        6{n:02X} 2B 00 18 05 0A 00 00 00
        6{n:02X} 2F 00 1A 00 00 00 00 00
        6{n:02X} 23 00 1A 01 20 00 64 60
        6{n:02X} 23 00 1A 02 20 00 6C 60
        6{n:02X} 2F 00 1A 00 02 00 00 00
        6{n:02X} 23 00 18 01 {t:02X} 01 00 40
        # TPDO2: 0x6041:00 16 bit, event timer 100 ms
        6{n:02X} 23 01 18 01 {t:02X} 02 00 C0
        6{n:02X} 2F 01 18 02 FF 00 00 00
        6{n:02X} 2B 01 18 05 64 00 00 00
        6{n:02X} 2F 01 1A 00 00 00 00 00
        6{n:02X} 23 01 1A 01 10 00 41 60
        6{n:02X} 2F 01 1A 00 01 00 00 00
        6{n:02X} 23 01 18 01 {t:02X} 02 00 40
        # RPDO1 (0x1400 / 0x1600): 0x60FF:00 32 bit; RPDO2: 0x6040:00 16 bit; both asynchronous (255)
        6{n:02X} 23 00 14 01 {r:02X} 02 00 80
        6{n:02X} 2F 00 14 02 FF 00 00 00
        6{n:02X} 2F 00 16 00 00 00 00 00
        6{n:02X} 23 00 16 01 20 00 FF 60
        6{n:02X} 2F 00 16 00 01 00 00 00
        6{n:02X} 23 00 14 01 {r:02X} 02 00 00
        6{n:02X} 23 01 14 01 {r:02X} 03 00 80
        6{n:02X} 2F 01 14 02 FF 00 00 00
        6{n:02X} 2F 01 16 00 00 00 00 00
        6{n:02X} 23 01 16 01 10 00 40 60
        6{n:02X} 2F 01 16 00 01 00 00 00
        6{n:02X} 23 01 14 01 {r:02X} 03 00 00
        # the PDOs amrbridge does not use: invalid (RPDO3, RPDO4, TPDO3, TPDO4)
        6{n:02X} 23 02 14 01 {r:02X} 04 00 80
        6{n:02X} 23 03 14 01 {r:02X} 05 00 80
        6{n:02X} 23 02 18 01 {t:02X} 03 00 C0
        6{n:02X} 23 03 18 01 {t:02X} 04 00 C0
        6{n:02X} 2B 17 10 00 64 00 00 00  # 0x1017 producer heartbeat time = 100 ms (heartbeat_rate 10 Hz)
        6{n:02X} 23 16 10 01 F4 01 7F 00  # 0x1016:01 consumer: node 0x7F, 500 ms (heartbeat_timeout)
        6{n:02X} 23 83 60 00 9F 7C 02 00  # 0x6083 profile acceleration
        6{n:02X} 23 84 60 00 98 FA 03 00  # 0x6084 profile deceleration
        6{n:02X} 23 85 60 00 98 FA 03 00  # 0x6085 quick stop deceleration
        000 01 {n:02X}                    # NMT start node n
        2{n:02X} 00 00 00 00              # RPDO1 target velocity 0, before the drive is enabled
        3{n:02X} 06 00                    # RPDO2 controlword: shutdown
        3{n:02X} 07 00                    #                    switch on
        3{n:02X} 0F 00                    #                    enable operation
    """)


def state(statusword: int) -> str:
    """The CiA 402 state of a statusword, by canopen's table (an independent decoder)."""
    found = [name for name, (mask, value) in State402.SW_MASK.items() if statusword & mask == value]
    return found[0] if found else "none"


def spy_log(spy: can.BusABC) -> list[can.Message]:
    """What the spy received, in send order. Not in arrival order: the virtual bus puts a frame into its receivers'
    queues one by one, so a drive can answer a SYNC or a controlword before the spy has it; each frame's stamp is
    taken at its send, before any receiver sees it."""
    out = []
    while (m := spy.recv(0)) is not None:
        out.append(m)
    out.sort(key=lambda m: m.timestamp)
    return out


@contextlib.asynccontextmanager
async def master_on(cfg):
    """The master wired to a bus as the bridge wires it (its hooks), without Zenoh."""
    proto = compile_protocol(cfg.protocol)
    master = Cia402Master(cfg, proto)
    bus = open_bus("virtual", cfg.can.channel, can_filters=proto.can_filters() + master.can_filters())

    def on_frames(batch: list[can.Message]) -> None:
        for m in batch:
            if m.arbitration_id in master.keys:
                master.on_frame(m.arbitration_id, m.data, m.timestamp)

    reader = FrameReader(bus, on_frames)
    reader.start()
    master.attach(bus)
    try:
        yield master
    finally:
        await master.on_shutdown()
        await asyncio.to_thread(reader.stop)
        bus.shutdown()


def with_mode(cfg, mode: str):
    wheels = tuple(dataclasses.replace(w, mode=mode) for w in cfg.protocol.wheels)
    return dataclasses.replace(cfg, protocol=dataclasses.replace(cfg.protocol, wheels=wheels))


# ------------------------------------------------------------------------------------------------ byte by byte
async def test_startup_byte_by_byte_against_the_standard():
    cfg = test_config(DIFF)
    spy = can.Bus(interface="virtual", channel=cfg.can.channel)
    try:
        async with Cia402Firmware(cfg), master_on(cfg) as master:
            await master.start()
            assert master.faults == {}
        log = spy_log(spy)
    finally:
        spy.shutdown()
    for n in (1, 2):
        mine = [(m.arbitration_id, bytes(m.data)) for m in log
                if m.arbitration_id in (0x600 + n, 0x200 + n, 0x300 + n)
                or (m.arbitration_id == 0 and m.data[1] == n)]
        expected = master_frames_pv(n)
        assert mine[:len(expected)] == expected, n
        # the drive's answers: boot-up after the reset, every SDO download acknowledged (0x60 + its index and
        # sub-index), the upload of 0x6061 answered with 1 byte (0x4F): 3
        ids = [m.arbitration_id for m in log]
        reset = next(k for k, m in enumerate(log) if m.arbitration_id == 0 and bytes(m.data) == bytes([0x82, n]))
        boot = ids.index(0x700 + n, reset)
        assert bytes(log[boot].data) == b"\x00" and boot < ids.index(0x600 + n)
        requests = [m for m in log if m.arbitration_id == 0x600 + n]
        answers = [m for m in log if m.arbitration_id == 0x580 + n]
        for req, ans in zip(requests, answers, strict=False):
            if req.data[0] == 0x40:
                assert bytes(ans.data) == b"\x4f\x61\x60\x00\x03\x00\x00\x00"
            else:
                assert bytes(ans.data) == b"\x60" + bytes(req.data[1:4]) + bytes(4)
        # every controlword is answered by the state it asks for, seen in the statusword (TPDO2) before the next
        controls = [k for k, m in enumerate(log) if m.arbitration_id == 0x300 + n]
        for k, want in zip(controls, ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"), strict=True):
            status = next(m for m in log[k:] if m.arbitration_id == 0x280 + n)
            assert state(int.from_bytes(status.data, "little")) == want
        first = next(m for m in log[reset:] if m.arbitration_id == 0x280 + n)
        assert state(int.from_bytes(first.data, "little")) == "SWITCH ON DISABLED"
    # the host heartbeat: 0x77F [05] (operational)
    assert any(m.arbitration_id == 0x77F and bytes(m.data) == b"\x05" for m in log)


async def test_csv_maps_synchronous_pdos_sets_the_cycle_period_and_sends_sync():
    cfg = with_mode(test_config(DIFF), "csv")
    spy = can.Bus(interface="virtual", channel=cfg.can.channel)
    try:
        async with Cia402Firmware(cfg) as fw, master_on(cfg) as master:
            await master.start()
            await wait_for(lambda: fw.drive(1).value(0x6064) is not None and fw.stats().frames_sent > 100, 10,
                           "TPDOs on SYNC")
        log = spy_log(spy)
    finally:
        spy.shutdown()
    sdo = [bytes(m.data) for m in log if m.arbitration_id == 0x601]
    assert b"\x2f\x00\x18\x02\x01\x00\x00\x00" in sdo  # TPDO1 transmission type 1: every SYNC
    assert b"\x2f\x00\x14\x02\x01\x00\x00\x00" in sdo  # RPDO1 type 1: acts at the next SYNC
    assert not any(f[:4] == b"\x2b\x00\x18\x05" for f in sdo)  # no event timer for a synchronous TPDO
    assert b"\x23\x06\x10\x00\x20\x4e\x00\x00" in sdo  # 0x1006 communication cycle period = 20000 µs (50 Hz)
    syncs = [m for m in log if m.arbitration_id == 0x080]
    assert syncs and all(len(m.data) == 0 for m in syncs)  # SYNC without counter
    # after NMT start, TPDO1 comes only right after a SYNC (synchronous transmission)
    start = next(k for k, m in enumerate(log) if m.arbitration_id == 0 and bytes(m.data) == b"\x01\x01")
    last = None
    for m in log[start:]:
        if m.arbitration_id == 0x080:
            last = "sync"
        elif m.arbitration_id == 0x181:
            assert last == "sync"
            last = "tpdo"


# ------------------------------------------------------------------------------------------------ failures
class ScriptedDrive:
    """A CANopen slave from CiA 301 / 402 in a few lines: boot-up on reset, SDO acknowledgements, a statusword
    that follows the controlword. Knobs make one step fail."""

    CW_TO_SW = {0x06: 0x0231, 0x07: 0x0233, 0x0F: 0x0237, 0x00: 0x0250, 0x02: 0x0250, 0x80: 0x0250}

    def __init__(self, channel: str, node: int, *, boot: bool = True, abort: dict | None = None,
                 silent: tuple = (), mode_shown: int | None = None, status: bool = True,
                 statusword: int = 0x0250, stuck: tuple = (), error_code: int = 0, boot_emcy: bytes = b"") -> None:
        self.node, self.boot, self.abort, self.silent = node, boot, abort or {}, silent
        self.boot_emcy = boot_emcy
        self.mode_shown, self.status, self.statusword, self.stuck = mode_shown, status, statusword, stuck
        self.values = {(0x603F, 0): (error_code, 2)}
        self.controlwords: list[int] = []
        self.requests: list[tuple[float, tuple[int, int]]] = []  # (monotonic time, (index, subindex)) per SDO
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.notifier = can.Notifier(self.bus, [self.on_message], timeout=0.05)

    def send(self, cob: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def on_message(self, m: can.Message) -> None:
        n, d = self.node, bytes(m.data)
        if m.arbitration_id == 0 and d[1] in (0, n):
            if d[0] == 0x82 and self.boot:
                self.send(0x700 + n, b"\x00")
                if self.boot_emcy:
                    self.send(0x80 + n, self.boot_emcy)
            elif d[0] == 0x01 and self.status:
                self.send(0x280 + n, self.statusword.to_bytes(2, "little"))
        elif m.arbitration_id == 0x600 + n:
            key = (int.from_bytes(d[1:3], "little"), d[3])
            if d[0] != 0x80:  # a request (an abort from the client ends the transfer in progress)
                self.requests.append((time.monotonic(), key))
            if key in self.silent:
                return
            if key in self.abort:
                self.send(0x580 + n, b"\x80" + d[1:4] + self.abort[key].to_bytes(4, "little"))
            elif d[0] & 0xE0 == 0x20:  # download
                if key == (0x6060, 0):
                    self.values[(0x6061, 0)] = (self.mode_shown if self.mode_shown is not None else d[4], 1)
                self.send(0x580 + n, b"\x60" + d[1:4] + bytes(4))
            elif d[0] == 0x40:  # upload, expedited with the size
                value, size = self.values.get(key, (0, 4))
                self.send(0x580 + n, bytes([0x43 | (4 - size) << 2]) + d[1:4]
                          + value.to_bytes(size, "little", signed=value < 0) + bytes(4 - size))
        elif m.arbitration_id == 0x300 + n:
            cw = int.from_bytes(d, "little")
            self.controlwords.append(cw)
            if cw not in self.stuck and cw in self.CW_TO_SW and self.statusword & 0x4F != 0x08:
                self.statusword = self.CW_TO_SW[cw]
                self.send(0x280 + n, self.statusword.to_bytes(2, "little"))

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


@pytest.fixture
def fast(monkeypatch):
    for name, value in (("BOOT_TIMEOUT", 0.5), ("STATUS_TIMEOUT", 0.5), ("STATE_TIMEOUT", 0.5),
                        ("SDO_TIMEOUT", 0.3), ("SHUTDOWN_SDO_TIMEOUT", 0.1)):
        monkeypatch.setattr(master_module, name, value)


@pytest.mark.parametrize(("node", "knobs", "step", "detail"), [
    (1, {"boot": False}, "NMT reset communication", "no boot-up (0x701 [00]) within 0.5 s"),
    (1, {"abort": {(0x6060, 0): 0x06090030}}, "SDO write 0x6060 modes of operation = 3 (pv)",
     "SDO abort Code 0x06090030, Value range of parameter exceeded"),
    (1, {"mode_shown": 0}, "SDO read 0x6061 modes of operation display", "the drive shows mode 0, 3 was written"),
    (1, {"abort": {(0x1A00, 1): 0x06040041}}, "PDO mapping TPDO1 (0x1800 / 0x1A00: 0x6064 + 0x606C)",
     "0x06040041, Object cannot be mapped to the PDO"),
    (1, {"abort": {(0x1401, 1): 0x06090030}}, "PDO mapping RPDO2 (0x1401 / 0x1601: 0x6040)", "0x06090030"),
    (1, {"silent": ((0x1017, 0),)}, "SDO write 0x1017 producer heartbeat time = 100 ms", "no SDO response"),
    (1, {"abort": {(0x1016, 1): 0x06090030}}, "SDO write 0x1016:01 consumer heartbeat time = node 127, 500 ms",
     "0x06090030"),
    (2, {"abort": {(0x6083, 0): 0x06090031}}, "SDO write 0x6083 profile acceleration = 162975", "0x06090031"),
    (1, {"status": False}, "NMT start", "no statusword (TPDO2 0x281) within 0.5 s"),
    (2, {"stuck": (0x06,)}, "402 shutdown (0x06 → ready to switch on)",
     "statusword 0x0250 (switch on disabled) after 0.5 s, expected ready to switch on"),
    (1, {"stuck": (0x0F,)}, "402 enable operation (0x0F → operation enabled)",
     "statusword 0x0233 (switched on) after 0.5 s, expected operation enabled"),
])
async def test_each_failing_step_names_the_node_the_wheel_and_the_step(fast, node, knobs, step, detail):
    cfg = test_config(DIFF)
    drives = {n: ScriptedDrive(cfg.can.channel, n, **(knobs if n == node else {})) for n in (1, 2)}
    try:
        async with master_on(cfg) as master:
            with pytest.raises(Cia402Error) as err:
                await master.start()
    finally:
        for d in drives.values():
            d.close()
    e = err.value
    wheel = {1: "left", 2: "right"}[node]
    assert (e.node_id, e.wheel, e.step) == (node, wheel, step)
    assert detail in e.detail
    assert str(e).startswith(f"CiA 402 node {node} (wheel '{wheel}'), step '{step}': ")
    if node == 2:  # node 1 was started up completely before
        assert drives[1].controlwords[-3:] == [0x06, 0x07, 0x0F]


async def test_a_drive_in_fault_at_start_up_is_reported_not_reset(fast):
    cfg = test_config(DIFF)
    drives = [ScriptedDrive(cfg.can.channel, 1),
              ScriptedDrive(cfg.can.channel, 2, statusword=0x0218, error_code=0x5530)]  # fault, EEPROM error
    try:
        async with master_on(cfg) as master:
            await master.start()  # no exception: the bridge runs, in fault
            faults = master.faults
            status = master.status()
    finally:
        for d in drives:
            d.close()
    assert list(faults) == ["right"]
    assert "CiA 402 node 2 (wheel 'right'): in fault at start-up (statusword 0x0218)" in faults["right"]
    assert "0x603F = 0x5530" in faults["right"]
    assert status["drives"][1]["error_code"] == "0x5530"
    assert not any(cw & 0x80 for cw in drives[1].controlwords)  # no fault reset without an explicit clear
    assert drives[0].controlwords[-3:] == [0x06, 0x07, 0x0F]


async def test_an_emcy_during_start_up_is_a_fault_and_the_drive_is_not_enabled(fast):
    cfg = test_config(DIFF)
    emcy = bytes([0x00, 0x43, 0x09, 0, 0, 0, 0, 0])  # 0x4300 drive temperature, register generic + temperature
    drives = [ScriptedDrive(cfg.can.channel, 1, boot_emcy=emcy), ScriptedDrive(cfg.can.channel, 2)]
    try:
        async with master_on(cfg) as master:
            await master.start()
            faults = master.faults
    finally:
        for d in drives:
            d.close()
    assert faults == {"left": "CiA 402 node 1 (wheel 'left'): EMCY 0x4300 (Temperature), "
                                     "error register 0x09"}
    assert drives[0].controlwords == []  # configured, but not enabled until a clear
    assert drives[1].controlwords[-3:] == [0x06, 0x07, 0x0F]


async def test_the_bridge_refuses_to_start_without_drives_and_says_which(fast):
    cfg = test_config(DIFF, channel=f"t-{uuid.uuid4().hex[:10]}")
    bridge = Bridge(cfg)  # no simulator: nothing answers on the bus
    with pytest.raises(Cia402Error, match=r"CiA 402 node 1 \(wheel 'left'\), step 'NMT reset communication'"):
        async with bridge:
            pass
    assert bridge.state.value == "stopped"


def test_a_spec_built_without_a_host_node_id_uses_the_default():
    cfg = test_config(DIFF)
    bare = dataclasses.replace(cfg, protocol=dataclasses.replace(cfg.protocol, host_node_id=None))
    master = Cia402Master(bare, compile_protocol(bare.protocol))
    assert master.host_node_id == 127 and 0x77F not in master.keys  # the host's own heartbeat is not received


async def test_shutdown_writes_0x1016_only_after_a_cancelled_sdo_transfer_has_ended(fast):
    """A 0x603F read the drive never answers is cancelled (the bridge stops); the worker thread doing it cannot
    be. canopen's SDO client serves one transfer at a time, so shutdown's 0x1016:01 write must not start until
    that read has timed out — else it takes the read's place in the client and either answer lands in the other."""
    cfg = test_config(DIFF)
    drives = [ScriptedDrive(cfg.can.channel, 1), ScriptedDrive(cfg.can.channel, 2, silent=((0x603F, 0),))]
    d2 = drives[1]
    try:
        async with master_on(cfg) as master:
            await master.start()
            runner = asyncio.create_task(master.run())
            d2.statusword = 0x0218  # fault: the master asks the error code by SDO
            d2.send(0x282, d2.statusword.to_bytes(2, "little"))
            await wait_for(lambda: (0x603F, 0) in [k for _, k in d2.requests], 5, "the 0x603F read")
            runner.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await runner
        # master_on's exit ran on_shutdown: 0x1016:01 = 0
    finally:
        for d in drives:
            d.close()
    reads = [t for t, k in d2.requests if k == (0x603F, 0)]
    write = [t for t, k in d2.requests if k == (0x1016, 1)][-1]  # the last: start-up wrote it too
    assert write > reads[-1]
    assert write - reads[-1] >= 0.9 * master_module.SDO_TIMEOUT  # not before the unanswered read timed out


async def test_a_start_up_cancelled_in_the_middle_of_its_sdo_transfers_starts_none_after_the_current_one(fast):
    """Cancelled while the drive leaves 0x1017 unanswered: the worker thread finishes that transfer (it cannot
    be stopped) but begins none of the start-up's later ones, and the cancellation completes then."""
    cfg = test_config(DIFF)
    drive = ScriptedDrive(cfg.can.channel, 1, silent=((0x1017, 0),))
    other = ScriptedDrive(cfg.can.channel, 2)
    try:
        async with master_on(cfg) as master:
            start = asyncio.create_task(master.start())
            await wait_for(lambda: (0x1017, 0) in [k for _, k in drive.requests], 5, "the 0x1017 write")
            start.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await start
            ended = time.monotonic()
            seen = list(drive.requests)
    finally:
        drive.close()
        other.close()
    last_1017 = max(i for i, (_, k) in enumerate(seen) if k == (0x1017, 0))
    assert seen[last_1017 + 1:] == []  # nothing after the transfer in progress (0x1016:01, 0x6083.. not begun)
    assert ended - seen[last_1017][0] >= 0.9 * master_module.SDO_TIMEOUT  # it waited for the thread to end
