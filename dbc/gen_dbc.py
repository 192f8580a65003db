"""Generate the three DBC profiles shipped in ``amrbridge/data/dbc/``: ``python dbc/gen_dbc.py``.

The files are committed (inside the package, so an installed amrbridge finds them through
importlib.resources); this script only exists because each profile repeats the same messages for many
node ids and hand-editing 1000 near-identical lines drifts. ``tests/test_dbc_profiles.py`` checks that the
committed files equal this script's output, so edit here and regenerate.

- ``amr_drive.dbc``        the project's reference drive protocol, nodes 1..8, 11-bit ids (id plan below)
- ``odrive_cansimple.dbc`` ODrive CANSimple, nodes 0..63, id = node_id << 5 | cmd (11-bit)
- ``vesc.dbc``             VESC, controllers 0..255, id = cmd << 8 | controller_id (29-bit extended)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "amrbridge" / "data" / "dbc"
EXTENDED = 0x80000000  # DBC marks a 29-bit frame by setting bit 31 of the BO_ id


@dataclass
class Sig:
    name: str
    start: int  # DBC start bit: LSB for little endian (@1), MSB in sawtooth numbering for big endian (@0)
    length: int
    signed: bool
    scale: str = "1"
    offset: str = "0"
    lo: str | None = None  # physical range; None = the raw type's full range
    hi: str | None = None
    unit: str = ""
    big_endian: bool = False
    is_float: bool = False
    comment: str = ""
    values: dict[int, str] = field(default_factory=dict)
    initial: int | None = None  # GenSigStartValue (raw)

    def range(self) -> tuple[str, str]:
        if self.lo is not None and self.hi is not None:
            return self.lo, self.hi
        if self.is_float:
            return "0", "0"  # DBC convention: no range
        lo_raw = -(1 << (self.length - 1)) if self.signed else 0
        hi_raw = (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1
        s, o = Decimal(self.scale), Decimal(self.offset)
        return _num(lo_raw * s + o), _num(hi_raw * s + o)


@dataclass
class Msg:
    frame_id: int
    name: str
    length: int
    sender: str
    receivers: list[str]
    signals: list[Sig]
    comment: str
    cycle_ms: int = 0
    send_type: str = "Cyclic"  # Cyclic | Event | IfActive
    extended: bool = False


def _num(d: Decimal) -> str:
    text = format(d.normalize(), "f")
    return "0" if text in ("-0", "") else text


def _escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace('"', '\\"')


SEND_TYPES = ("Cyclic", "Event", "IfActive")


def render(header: str, nodes: list[str], messages: list[Msg]) -> str:
    out: list[str] = [f'CM_ "{_escape(header)}";', "", 'VERSION ""', "", "NS_ :"]
    out += [f"\t{k}" for k in ("CM_", "BA_DEF_", "BA_", "VAL_", "BA_DEF_DEF_", "SIG_VALTYPE_")]
    out += ["", "BS_:", "", "BU_: " + " ".join(nodes), ""]
    for m in messages:
        dbc_id = m.frame_id | (EXTENDED if m.extended else 0)
        out.append(f"BO_ {dbc_id} {m.name}: {m.length} {m.sender}")
        for s in m.signals:
            order = "0" if s.big_endian else "1"
            sign = "-" if s.signed else "+"
            lo, hi = s.range()
            out.append(f" SG_ {s.name} : {s.start}|{s.length}@{order}{sign} ({s.scale},{s.offset})"
                       f' [{lo}|{hi}] "{s.unit}" {",".join(m.receivers)}')
        out.append("")
    for m in messages:
        dbc_id = m.frame_id | (EXTENDED if m.extended else 0)
        out.append(f'CM_ BO_ {dbc_id} "{_escape(m.comment)}";')
        out += [f'CM_ SG_ {dbc_id} {s.name} "{_escape(s.comment)}";' for s in m.signals if s.comment]
    out += [
        'BA_DEF_ "BusType" STRING ;',
        'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;',
        'BA_DEF_ BO_ "GenMsgSendType" ENUM ' + ",".join(f'"{t}"' for t in SEND_TYPES) + ";",
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN";',
        'BA_DEF_ SG_ "GenSigStartValue" INT -2147483648 2147483647;',
        'BA_DEF_DEF_ "BusType" "CAN";',
        'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
        'BA_DEF_DEF_ "GenMsgSendType" "Cyclic";',
        'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";',
        'BA_DEF_DEF_ "GenSigStartValue" 0;',
        'BA_ "BusType" "CAN";',
    ]
    for m in messages:
        dbc_id = m.frame_id | (EXTENDED if m.extended else 0)
        if m.cycle_ms:
            out.append(f'BA_ "GenMsgCycleTime" BO_ {dbc_id} {m.cycle_ms};')
        if m.send_type != "Cyclic":
            out.append(f'BA_ "GenMsgSendType" BO_ {dbc_id} {SEND_TYPES.index(m.send_type)};')
        if m.extended:
            out.append(f'BA_ "VFrameFormat" BO_ {dbc_id} 1;')
        out += [f'BA_ "GenSigStartValue" SG_ {dbc_id} {s.name} {s.initial};'
                for s in m.signals if s.initial is not None]
    for m in messages:
        dbc_id = m.frame_id | (EXTENDED if m.extended else 0)
        for s in m.signals:
            if s.values:
                pairs = " ".join(f'{k} "{v}"' for k, v in s.values.items())
                out.append(f"VAL_ {dbc_id} {s.name} {pairs} ;")
    for m in messages:
        dbc_id = m.frame_id | (EXTENDED if m.extended else 0)
        out += [f"SIG_VALTYPE_ {dbc_id} {s.name} : {1 if s.length == 32 else 2};"
                for s in m.signals if s.is_float]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------------------
# amr_drive: the project's reference drive protocol
# --------------------------------------------------------------------------------------------------------

AMR_NODES = range(1, 9)
AMR_ESTOP, AMR_SETPOINT, AMR_ENC_FB, AMR_STEER_FB = 0x000, 0x100, 0x200, 0x280
AMR_HOST_HB, AMR_DRIVE_HB = 0x700, 0x700  # host heartbeat = node 0 of the heartbeat range

AMR_HEADER = """amr_drive: reference drive protocol of amrbridge. Classic CAN 2.0A (11-bit ids), 1 Mbit/s,
little endian.
Id plan (lower id = higher arbitration priority), n = drive node id 1..8:
  0x000        ESTOP        host -> all drives, broadcast, highest priority
  0x100 + n    SETPOINT_n   host -> drive n, wheel velocity (+ steering angle), control mode, 10 ms
  0x200 + n    ENC_FB_n     drive n -> host, encoder position counter + velocity + status, 10 ms
  0x280 + n    STEER_FB_n   drive n -> host, steering angle + rate + status (steerable wheels only), 10 ms
  0x700        HOST_HB      host -> all drives, host state, 100 ms (host = node 0)
  0x700 + n    DRIVE_HB_n   drive n -> host, drive state + error code, 100 ms
Free for extensions: 0x001-0x0FF (safety), 0x180-0x1FF (commands), 0x300-0x6FF (feedback), 0x710-0x7FF.
Drive-side quantities are at the MOTOR shaft; the host applies the gear ratio. Angles in rad, CCW positive.
Every frame ends with RollingCounter (high nibble of byte dlc-2, +1 mod 16 per frame) and Crc (last byte):
CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF) over the frame id as 2 bytes little endian followed by
bytes 0..dlc-2. A drive stops (torque off) when SETPOINT_n is missing for 50 ms or HOST_HB for 500 ms (5 of
their cycles each), when HOST_HB.HostState is not OPERATIONAL, or when any frame arrives on id 0x000."""

_DRIVES = [f"DRIVE_{n}" for n in AMR_NODES]


def _flags(first_bit: int) -> list[Sig]:
    names = [("Enabled", "power stage enabled", {0: "DISABLED", 1: "ENABLED"}),
             ("Fault", "latched fault, see DRIVE_HB_n.ErrorCode", {0: "OK", 1: "FAULT"}),
             ("Overcurrent", "current limit tripped in the last cycle", {0: "OK", 1: "OVERCURRENT"}),
             ("EncoderError", "encoder signal lost or implausible", {0: "OK", 1: "ENCODER_ERROR"})]
    return [Sig(n, first_bit + i, 1, False, unit="bool", comment=c, values=v)
            for i, (n, c, v) in enumerate(names)]


def _tail(length: int) -> list[Sig]:
    counter_bit = 8 * (length - 2) + 4
    return [Sig("RollingCounter", counter_bit, 4, False, unit="count",
                comment="+1 modulo 16 on every transmission of this frame"),
            Sig("Crc", 8 * (length - 1), 8, False, unit="crc8",
                comment="CRC-8/SAE-J1850 over id (2 bytes LE) + bytes 0..dlc-2")]


def amr_drive() -> str:
    msgs: list[Msg] = [Msg(
        AMR_ESTOP, "ESTOP", 3, "HOST", _DRIVES,
        [Sig("StopCategory", 0, 8, False, lo="0", hi="1", unit="enum", initial=0,
             values={0: "CAT0_TORQUE_OFF", 1: "CAT1_CONTROLLED_STOP"},
             comment="CAT0: remove torque now; CAT1: brake at the current limit, then remove torque"),
         *_tail(3)],
        "Emergency stop, broadcast to all drives. ANY frame on this id stops every drive, whatever its "
        "content (the category only selects how). Sent every 10 ms while active; cleared only by HOST_HB.",
        cycle_ms=10, send_type="IfActive")]
    for n in AMR_NODES:
        drive = f"DRIVE_{n}"
        msgs.append(Msg(
            AMR_SETPOINT + n, f"SETPOINT_{n}", 8, "HOST", [drive],
            [Sig("VelocityCmd", 0, 16, True, "0.01", lo="-327.67", hi="327.67", unit="rad/s",
                 comment="motor shaft velocity setpoint"),
             Sig("SteerAngleCmd", 16, 16, True, "0.0001", lo="-3.1416", hi="3.1416", unit="rad",
                 comment="wheel heading setpoint (rolling direction from robot x axis, CCW); used in "
                         "VELOCITY_STEER mode only"),
             Sig("ControlMode", 48, 4, False, lo="0", hi="3", unit="enum",
                 values={0: "DISABLED", 1: "VELOCITY", 2: "VELOCITY_STEER", 3: "BRAKE"},
                 comment="DISABLED: torque off; VELOCITY: follow VelocityCmd, steering holds its angle; "
                         "VELOCITY_STEER: also follow SteerAngleCmd; BRAKE: hold zero velocity"),
             *_tail(8)],
            f"Setpoint for drive {n}; bytes 4-5 reserved (0). The drive stops after 50 ms without it.",
            cycle_ms=10))
    for n in AMR_NODES:
        drive = f"DRIVE_{n}"
        msgs.append(Msg(
            AMR_ENC_FB + n, f"ENC_FB_{n}", 8, drive, ["HOST"],
            [Sig("Position", 0, 32, True, unit="ticks",
                 comment="motor encoder counter, int32, wraps from 2147483647 to -2147483648"),
             Sig("Velocity", 32, 16, True, "0.01", lo="-327.67", hi="327.67", unit="rad/s",
                 values={-32768: "NOT_AVAILABLE"}, comment="motor shaft velocity, filtered over 1 ms"),
             *_flags(48), *_tail(8)],
            f"Encoder feedback of drive {n}, sampled at the start of the 10 ms cycle.", cycle_ms=10))
    for n in AMR_NODES:
        drive = f"DRIVE_{n}"
        msgs.append(Msg(
            AMR_STEER_FB + n, f"STEER_FB_{n}", 8, drive, ["HOST"],
            [Sig("SteerAngle", 0, 16, True, "0.0001", lo="-3.1416", hi="3.1416", unit="rad",
                 values={-32768: "NOT_AVAILABLE"},
                 comment="wheel heading: rolling direction from robot x axis, CCW positive"),
             Sig("SteerRate", 16, 16, True, "0.001", lo="-32.767", hi="32.767", unit="rad/s",
                 values={-32768: "NOT_AVAILABLE"}, comment="wheel heading rate, CCW positive"),
             *_flags(48), *_tail(8)],
            f"Steering feedback of drive {n} (steerable wheels only); bytes 4-5 reserved (0).", cycle_ms=10))
    msgs.append(Msg(
        AMR_HOST_HB, "HOST_HB", 3, "HOST", _DRIVES,
        [Sig("HostState", 0, 8, False, lo="0", hi="3", unit="enum",
             values={0: "INIT", 1: "STANDBY", 2: "OPERATIONAL", 3: "FAULT"},
             comment="drives may enable their power stage only while OPERATIONAL"),
         *_tail(3)],
        "Host heartbeat, broadcast to all drives.", cycle_ms=100))
    for n in AMR_NODES:
        drive = f"DRIVE_{n}"
        msgs.append(Msg(
            AMR_DRIVE_HB + n, f"DRIVE_HB_{n}", 8, drive, ["HOST"],
            [Sig("DriveState", 0, 8, False, lo="0", hi="4", unit="enum",
                 values={0: "INIT", 1: "READY", 2: "ENABLED", 3: "FAULT", 4: "ESTOP"}),
             Sig("ErrorCode", 8, 16, False, unit="enum", comment="0 = no error; firmware specific codes"),
             Sig("BusVoltage", 24, 16, False, "0.01", unit="V", comment="DC link voltage"),
             Sig("Temperature", 40, 8, True, lo="-40", hi="125", unit="degC", comment="power stage"),
             *_tail(8)],
            f"Heartbeat of drive {n}.", cycle_ms=100))
    return render(AMR_HEADER, ["HOST", *_DRIVES], msgs)


# --------------------------------------------------------------------------------------------------------
# ODrive CANSimple
# --------------------------------------------------------------------------------------------------------

ODRIVE_NODES = range(0, 64)
ODRIVE_HEADER = """ODrive CANSimple (firmware 0.5.x / 0.6.x), Classic CAN 2.0A, little endian.
Arbitration id = node_id << 5 | cmd_id (node_id 0..63). Only the commands amrbridge uses are described:
  0x01 Heartbeat              axis -> host, 100 ms (heartbeat_rate_ms)
  0x02 Estop                  host -> axis, DLC 0
  0x07 Set_Axis_State         host -> axis
  0x09 Get_Encoder_Estimates  axis -> host, 10 ms (encoder_msg_rate_ms)
  0x0D Set_Input_Vel          host -> axis, 10 ms
Positions and velocities are those of the motor (rev, rev/s). Ranges on float signals are amrbridge sanity
limits, not ODrive configuration limits."""

AXIS_STATES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
               4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH", 7: "ENCODER_OFFSET_CALIBRATION",
               8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN", 10: "ENCODER_DIR_FIND", 11: "HOMING",
               12: "ENCODER_HALL_POLARITY_CALIBRATION", 13: "ENCODER_HALL_PHASE_CALIBRATION"}


def odrive() -> str:
    msgs: list[Msg] = []
    for n in ODRIVE_NODES:
        ax = f"Axis{n}"
        msgs += [
            Msg(n << 5 | 0x01, f"{ax}_Heartbeat", 8, "ODRIVE", ["HOST"],
                [Sig("Axis_Error", 0, 32, False, unit="bitfield", comment="axis error flags, 0 = no error"),
                 Sig("Axis_State", 32, 8, False, unit="enum", values=AXIS_STATES),
                 Sig("Procedure_Result", 40, 8, False, unit="enum"),
                 Sig("Trajectory_Done_Flag", 48, 1, False, unit="bool")],
                f"Heartbeat of axis {n}.", cycle_ms=100),
            Msg(n << 5 | 0x02, f"{ax}_Estop", 0, "HOST", ["ODRIVE"], [],
                f"Emergency stop of axis {n}: disarms the axis (no payload).", send_type="Event"),
            Msg(n << 5 | 0x07, f"{ax}_Set_Axis_State", 4, "HOST", ["ODRIVE"],
                [Sig("Axis_Requested_State", 0, 32, False, lo="0", hi="13", unit="enum", values=AXIS_STATES)],
                f"Requests a state of axis {n} (CLOSED_LOOP_CONTROL = enable, IDLE = disable).",
                send_type="Event"),
            Msg(n << 5 | 0x09, f"{ax}_Get_Encoder_Estimates", 8, "ODRIVE", ["HOST"],
                [Sig("Pos_Estimate", 0, 32, True, unit="rev", is_float=True, comment="motor position"),
                 Sig("Vel_Estimate", 32, 32, True, lo="-1000", hi="1000", unit="rev/s", is_float=True,
                     comment="motor velocity")],
                f"Encoder estimates of axis {n}.", cycle_ms=10),
            Msg(n << 5 | 0x0D, f"{ax}_Set_Input_Vel", 8, "HOST", ["ODRIVE"],
                [Sig("Input_Vel", 0, 32, True, lo="-1000", hi="1000", unit="rev/s", is_float=True,
                     comment="motor velocity setpoint (VELOCITY_CONTROL mode)"),
                 Sig("Input_Torque_FF", 32, 32, True, lo="-1000", hi="1000", unit="Nm", is_float=True,
                     comment="torque feed-forward")],
                f"Velocity setpoint of axis {n}.", cycle_ms=10),
        ]
    return render(ODRIVE_HEADER, ["HOST", "ODRIVE"], msgs)


# --------------------------------------------------------------------------------------------------------
# VESC
# --------------------------------------------------------------------------------------------------------

VESC_IDS = range(0, 256)
VESC_HEADER = """VESC CAN (bldc firmware comm_can), CAN 2.0B 29-bit extended ids, big endian payloads.
Extended id = cmd << 8 | controller_id (0..255). Commands 1..7 give ids <= 0x7FF that are still EXTENDED
frames (DBC: bit 31 set in the BO_ id; cantools: Message.is_extended_frame).
  1  SET_CURRENT  host -> VESC, motor current (also used as torque-off e-stop with 0 A)
  3  SET_RPM      host -> VESC, electrical rpm (ERPM = mechanical rpm * pole pairs), 10 ms
  9  STATUS       VESC -> host, ERPM, motor current, duty cycle, 20 ms
  27 STATUS_5     VESC -> host, tachometer, input voltage, 20 ms
Tachometer counts 6 steps per electrical revolution, i.e. 6 * pole_pairs per motor revolution (int32, wraps).
Enable CAN status messages 1 and 5 at 50 Hz in VESC Tool."""


def vesc() -> str:
    msgs: list[Msg] = []
    for c in VESC_IDS:
        msgs += [
            Msg(1 << 8 | c, f"SET_CURRENT_{c}", 4, "HOST", ["VESC"],
                [Sig("Current", 7, 32, True, "0.001", unit="A", big_endian=True, comment="motor current")],
                f"Motor current setpoint of controller {c}; 0 A lets the motor coast.", send_type="Event",
                extended=True),
            Msg(3 << 8 | c, f"SET_RPM_{c}", 4, "HOST", ["VESC"],
                [Sig("ERPM", 7, 32, True, unit="ERPM", big_endian=True,
                     comment="electrical rpm = mechanical motor rpm * pole pairs")],
                f"Speed setpoint of controller {c}.", cycle_ms=10, extended=True),
            Msg(9 << 8 | c, f"STATUS_{c}", 8, "VESC", ["HOST"],
                [Sig("ERPM", 7, 32, True, unit="ERPM", big_endian=True, comment="electrical rpm"),
                 Sig("Current", 39, 16, True, "0.1", unit="A", big_endian=True, comment="motor current"),
                 Sig("Duty", 55, 16, True, "0.1", lo="-100", hi="100", unit="%", big_endian=True,
                     comment="duty cycle (wire value = duty * 1000)")],
                f"Status 1 of controller {c}.", cycle_ms=20, extended=True),
            Msg(27 << 8 | c, f"STATUS_5_{c}", 8, "VESC", ["HOST"],
                [Sig("Tachometer", 7, 32, True, unit="ticks", big_endian=True,
                     comment="6 steps per electrical revolution, int32, wraps"),
                 Sig("InputVoltage", 39, 16, True, "0.1", unit="V", big_endian=True,
                     comment="battery voltage")],
                f"Status 5 of controller {c}; bytes 6-7 reserved.", cycle_ms=20, extended=True),
        ]
    return render(VESC_HEADER, ["HOST", "VESC"], msgs)


GENERATORS = {"amr_drive.dbc": amr_drive, "odrive_cansimple.dbc": odrive, "vesc.dbc": vesc}


def main(argv: list[str]) -> int:
    for name, gen in GENERATORS.items():
        (OUT / name).write_text(gen(), encoding="ascii", newline="\n")
        print(f"wrote {OUT / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
