"""The CiA 402 drive state machine (IEC 61800-7-201 "power drive systems"), both ends, pure (no I/O, no clocks).

The master reads the state from the statusword (:func:`state_of`) and commands transitions with the
controlword (:class:`Controlword`); the simulated drive applies :func:`next_state`. One table each::

                 ┌──────────────────────────┐  13 (fault, from any state)  ┌───────────────────────┐
                 │ 0/1  NOT READY TO SWITCH │ ───────────────────────────► │ FAULT REACTION ACTIVE │
                 │      ON → SWITCH ON      │                              └──────────┬────────────┘
                 │      DISABLED (auto)     │                                         │ 14 (auto)
                 └──────┬───────────────────┘            15 fault reset (bit 7 ↑)     ▼
          ┌────────────►│ SWITCH ON DISABLED │◄────────────────────────────────── FAULT
          │ 7, 10, 12   └─────────┬──────────┘
          │ (disable voltage,     │ 2 shutdown (0x06)
          │  quick stop)          ▼
          ├─────────── READY TO SWITCH ON ◄──────────── 6, 8 shutdown
          │                       │ 3 switch on (0x07)   (3+4: switch on + enable operation, 0x0F)
          │                       ▼
          ├─────────── SWITCHED ON  ◄────────────────── 5 disable operation (0x07)
          │                       │ 4 enable operation (0x0F)
          │ 9 disable voltage     ▼
          └─────────── OPERATION ENABLED ──11 quick stop (0x02)──► QUICK STOP ACTIVE
                                  ▲                                      │ 12 disable voltage, or the stop
                                  └──── 16 enable operation (option 5..8)│    finished with option 0..4

Statusword bits 0–3, 5, 6 code the state (:data:`STATE_CODING`); bit 4 voltage enabled, bit 7 warning, bit 9
remote, bit 10 target reached (in QUICK STOP ACTIVE: the drive has halted, option codes 5..8), bit 11 internal
limit active. Controlword bits: 0 switch on, 1 enable voltage, 2 quick stop (active low), 3 enable operation,
7 fault reset (acts on its rising edge only).
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum, IntEnum, IntFlag
from types import MappingProxyType

__all__ = [
    "STATE_CODING",
    "Command",
    "Controlword",
    "State",
    "Statusword",
    "command_of",
    "next_state",
    "quick_stop_ends_disabled",
    "state_of",
    "statusword_of",
]


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class Statusword(IntFlag):
    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # 0 = a quick stop is active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT = 1 << 11


class Controlword(IntEnum):
    """The controlword values the master sends (bits 0..3 and 7; the others 0)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  # also "disable operation" from OPERATION ENABLED
    ENABLE_OPERATION = 0x0F  # from READY TO SWITCH ON: switch on + enable operation
    FAULT_RESET = 0x80


class Command(Enum):
    """A controlword as the drive decodes it (CiA 402 "command coding"; bit 7 = 0)."""

    DISABLE_VOLTAGE = "disable voltage"  # bit 1 = 0
    QUICK_STOP = "quick stop"  # bit 2 = 0, bit 1 = 1
    SHUTDOWN = "shutdown"  # bits 2, 1 = 1, bit 0 = 0
    SWITCH_ON = "switch on"  # bits 2..0 = 1, bit 3 = 0 (also: disable operation)
    ENABLE_OPERATION = "enable operation"  # bits 3..0 = 1


#: state → (mask, value) of the statusword ("x" bits outside the mask)
STATE_CODING: Mapping[State, tuple[int, int]] = MappingProxyType({
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),  # x0xx 0000
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),  # x1xx 0000
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),  # x01x 0001
    State.SWITCHED_ON: (0x6F, 0x23),  # x01x 0011
    State.OPERATION_ENABLED: (0x6F, 0x27),  # x01x 0111
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),  # x00x 0111
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),  # x0xx 1111
    State.FAULT: (0x4F, 0x08),  # x0xx 1000
})

_FAULT_RESET_BIT = 0x80


def state_of(statusword: int) -> State | None:
    """The state a statusword codes, or None for a pattern that codes no state (a broken drive or frame)."""
    for state, (mask, value) in STATE_CODING.items():
        if statusword & mask == value:
            return state
    return None


def statusword_of(state: State, *, remote: bool = True, target_reached: bool = False,
                  warning: bool = False) -> int:
    """The statusword a drive in ``state`` reports: the state's coding, voltage enabled while the power stage
    may be live (ready to switch on … fault reaction), bit 5 set wherever no quick stop is active."""
    word = STATE_CODING[state][1]
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                 State.FAULT_REACTION_ACTIVE):
        word |= Statusword.VOLTAGE_ENABLED
    if state in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                 State.OPERATION_ENABLED):
        word |= Statusword.QUICK_STOP
    if remote:
        word |= Statusword.REMOTE
    if target_reached:
        word |= Statusword.TARGET_REACHED
    if warning:
        word |= Statusword.WARNING
    return int(word)


def command_of(controlword: int) -> Command | None:
    """The command a controlword codes (None while bit 7, fault reset, is set: no other command then)."""
    if controlword & _FAULT_RESET_BIT:
        return None
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    if not controlword & 0x01:
        return Command.SHUTDOWN
    if not controlword & 0x08:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


# (state, command) → next state: transitions 2..12 and 16 (16 only with quick stop option 5..8)
_TRANSITIONS: Mapping[tuple[State, Command], State] = MappingProxyType({
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 2
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): State.SWITCHED_ON,  # 3
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 3 + 4
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 4
    (State.OPERATION_ENABLED, Command.SWITCH_ON): State.SWITCHED_ON,  # 5
    (State.SWITCHED_ON, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 6
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 7
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 7
    (State.OPERATION_ENABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 8
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 9
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 10
    (State.SWITCHED_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 10
    (State.OPERATION_ENABLED, Command.QUICK_STOP): State.QUICK_STOP_ACTIVE,  # 11
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 12
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 16
})


def quick_stop_ends_disabled(option_code: int) -> bool:
    """Quick stop option code (0x605A): 0..4 go to SWITCH ON DISABLED once stopped, 5..8 stay in QUICK STOP
    ACTIVE (halted, target reached set). Other codes are manufacturer-specific: treated as 2."""
    return not 5 <= option_code <= 8


def next_state(state: State, controlword: int, previous: int, quick_stop_option: int = 2) -> State:
    """The drive's state after it receives ``controlword`` (``previous`` is the one before it: fault reset acts on
    the rising edge of bit 7). Automatic transitions (0, 1, 12 when the stop finished, 13, 14) are the drive's
    own business and not applied here."""
    if state is State.FAULT:
        rising = controlword & _FAULT_RESET_BIT and not previous & _FAULT_RESET_BIT
        return State.SWITCH_ON_DISABLED if rising else state  # 15
    command = command_of(controlword)
    if command is None:
        return state
    if (state is State.QUICK_STOP_ACTIVE and command is Command.ENABLE_OPERATION
            and quick_stop_ends_disabled(quick_stop_option)):
        return state  # 16 exists only for option codes 5..8
    return _TRANSITIONS.get((state, command), state)
