"""The core's side of CiA 402 drives on a fake clock: what the CANopen master reports (by wheel) is a fault of
the bridge, the state follows from it in the one place, the e-stop latch wins over it, and …/status carries
the master's report. No bus, no asyncio, no canopen (the master's reports are written here)."""

from __future__ import annotations

import json

from amrbridge.can.protocol import compile_protocol
from amrbridge.service import Fault, FaultKey, Reason, State
from amrbridge.service.core import BridgeCore
from tests.core_drive import Clock, Drive, run, started
from tests.helpers import ROOT, test_config

MOVE = json.dumps({"vx": 0.3, "vy": 0.0, "wz": 0.0}).encode()
FAULT = "CiA 402 node 2 (wheel 'right'): EMCY 0x2310 (Current), error register 0x03"
REPORT = {"host_node_id": 127, "drives": [{"wheel": "right", "node": 2, "phase": "fault"}]}


def make() -> tuple[BridgeCore, Drive, Clock]:
    cfg = test_config(ROOT / "config" / "cia402_differential.yaml")
    core = BridgeCore(cfg, compile_protocol(cfg.protocol))
    return core, Drive(core), Clock()


def test_a_drive_fault_is_a_fault_of_the_bridge_with_its_node_until_the_master_says_enabled():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_cmd_vel(MOVE, "application/json", clock.t)
    run(core, drive, clock, 0.2)
    assert core.state is State.RUNNING and max(drive.sent.speeds()) > 0
    core.on_drive_faults({"right": FAULT}, REPORT)
    assert (core.state, core.reason) == (State.FAULT, Reason.FAULT)
    assert core.faults == {FaultKey(Fault.CIA402, "right"): FAULT} and core.last_error == FAULT
    status = core.status()
    assert status["faults"] == {"cia402:right": FAULT} and status["cia402"] == REPORT
    run(core, drive, clock, 0.2)  # the master still reports it: zero setpoints however long
    assert core.state is State.FAULT and drive.sent.speeds() == [0.0, 0.0]
    core.on_drive_faults({}, {"host_node_id": 127, "drives": []})  # enabled again (after a clear)
    assert (core.state, core.reason) == (State.RUNNING, Reason.RECOVERED)
    assert core.status()["faults"] == {} and core.status()["cia402"]["drives"] == []


def test_an_unchanged_report_leaves_last_error_and_a_changed_one_updates_it():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_drive_faults({"right": FAULT}, REPORT)
    core.on_cmd_vel(b"garbage", "application/json", clock.t)
    bad = core.last_error
    assert bad is not None and bad != FAULT
    core.on_drive_faults({"right": FAULT}, REPORT)  # every control period: the same fault
    assert core.last_error == bad
    more = FAULT + "; error code 0x603F = 0x2310 (Current)"
    core.on_drive_faults({"right": more}, REPORT)
    assert core.last_error == more and core.fault_reasons == {"cia402:right": more}


def test_the_estop_latch_wins_over_drive_faults_and_a_clear_leaves_them_standing():
    core, drive, clock = make()
    started(core, clock, drive)
    core.on_estop(b"{}", "application/json", False)
    core.on_drive_faults({"left": "CiA 402 node 1 (wheel 'left'): quick stop"}, REPORT)
    assert core.state is State.ESTOP  # recorded, the state stays e-stop
    core.on_estop(b'{"clear": true}', "application/json", False)
    assert (core.state, core.reason) == (State.FAULT, Reason.ESTOP_CLEARED)  # the drive is not enabled yet
    core.on_drive_faults({}, REPORT)
    assert (core.state, core.reason) == (State.RUNNING, Reason.RECOVERED)


def test_other_profiles_have_no_cia402_block():
    cfg = test_config(ROOT / "config" / "differential.yaml")
    assert "cia402" not in BridgeCore(cfg, compile_protocol(cfg.protocol)).status()
