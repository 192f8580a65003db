"""The CiA 402 state machine (amrbridge/can/cia402/state402.py) against the standard, written out here from
IEC 61800-7-201 / CiA 402 (command coding, state coding, transitions 2..16), and against canopen's own
statusword table as an independent second source."""

from __future__ import annotations

import itertools

import pytest
from canopen.profiles.p402 import State402

from amrbridge.can.cia402.state402 import (
    Command,
    Controlword,
    State,
    command_of,
    next_state,
    quick_stop_ends_disabled,
    state_of,
    statusword_of,
)

S = State
# CiA 402 "command coding": bits 7, 3, 2, 1, 0 of the controlword; x = either (bit 7 = 0 for all of them)
COMMAND_CODING = {
    "shutdown": "0x110",
    "switch on": "00111",
    "disable voltage": "0xx0x",
    "quick stop": "0x01x",
    "enable operation": "01111",
}
# CiA 402 transitions: (from, command) → to. 3+4 is "switch on + enable operation" from ready to switch on.
TRANSITIONS = {
    2: (S.SWITCH_ON_DISABLED, "shutdown", S.READY_TO_SWITCH_ON),
    3: (S.READY_TO_SWITCH_ON, "switch on", S.SWITCHED_ON),
    34: (S.READY_TO_SWITCH_ON, "enable operation", S.OPERATION_ENABLED),
    4: (S.SWITCHED_ON, "enable operation", S.OPERATION_ENABLED),
    5: (S.OPERATION_ENABLED, "switch on", S.SWITCHED_ON),  # "disable operation" has the switch on coding
    6: (S.SWITCHED_ON, "shutdown", S.READY_TO_SWITCH_ON),
    7: (S.READY_TO_SWITCH_ON, "disable voltage", S.SWITCH_ON_DISABLED),
    70: (S.READY_TO_SWITCH_ON, "quick stop", S.SWITCH_ON_DISABLED),
    8: (S.OPERATION_ENABLED, "shutdown", S.READY_TO_SWITCH_ON),
    9: (S.OPERATION_ENABLED, "disable voltage", S.SWITCH_ON_DISABLED),
    10: (S.SWITCHED_ON, "disable voltage", S.SWITCH_ON_DISABLED),
    100: (S.SWITCHED_ON, "quick stop", S.SWITCH_ON_DISABLED),
    11: (S.OPERATION_ENABLED, "quick stop", S.QUICK_STOP_ACTIVE),
    12: (S.QUICK_STOP_ACTIVE, "disable voltage", S.SWITCH_ON_DISABLED),
}
TRANSITION_16 = (S.QUICK_STOP_ACTIVE, "enable operation", S.OPERATION_ENABLED)  # quick stop option 5..8 only


def coded(controlword: int) -> str | None:
    """The spec's command for a controlword, by matching the coding patterns (None for bit 7 set)."""
    bits = "".join(str(controlword >> b & 1) for b in (7, 3, 2, 1, 0))
    found = [name for name, pattern in COMMAND_CODING.items()
             if all(p in ("x", c) for p, c in zip(pattern, bits, strict=True))]
    assert len(found) <= 1, (hex(controlword), found)  # the coding is unambiguous
    return found[0] if found else None


@pytest.mark.parametrize("controlword", range(256))
def test_every_controlword_decodes_as_the_command_coding_says(controlword):
    expected = coded(controlword)
    got = command_of(controlword)
    assert (got.value if got else None) == expected


def test_the_master_s_controlwords_are_the_commands_they_are_named_after():
    assert coded(Controlword.SHUTDOWN) == "shutdown" and coded(Controlword.SWITCH_ON) == "switch on"
    assert coded(Controlword.ENABLE_OPERATION) == "enable operation"
    assert coded(Controlword.QUICK_STOP) == "quick stop" and coded(Controlword.DISABLE_VOLTAGE) == "disable voltage"
    assert coded(Controlword.FAULT_RESET) is None  # bit 7: no other command while it is set


@pytest.mark.parametrize("option", [2, 6])
@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("controlword", [c | extra for c in (0x00, 0x02, 0x06, 0x07, 0x0F, 0x0B, 0x0D)
                                         for extra in (0x00, 0x70)])
def test_transitions_follow_the_table(state, controlword, option):
    command = coded(controlword)
    expected = state  # no transition unless the table has one
    for frm, cmd, to in TRANSITIONS.values():
        if frm is state and cmd == command:
            expected = to
    if (state, command) == TRANSITION_16[:2] and option >= 5:
        expected = TRANSITION_16[2]
    assert next_state(state, controlword, previous=0x00, quick_stop_option=option) is expected


@pytest.mark.parametrize("controlword", [0x80, 0x86, 0x8F, 0xFF])
def test_fault_reset_acts_on_the_rising_edge_of_bit_7_only(controlword):
    assert next_state(S.FAULT, controlword, previous=0x00) is S.SWITCH_ON_DISABLED  # transition 15
    assert next_state(S.FAULT, controlword, previous=0x80) is S.FAULT  # bit 7 already high: no edge
    assert next_state(S.FAULT, 0x0F, previous=0x00) is S.FAULT  # enable operation does not leave a fault
    for other in (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON):
        assert next_state(other, controlword, previous=0x00) is other  # bit 7 set: no command at all


def test_fault_reaction_and_not_ready_ignore_every_command():
    for state, controlword in itertools.product((S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON), range(256)):
        assert next_state(state, controlword, previous=0) is state  # 0, 1, 13, 14 are automatic


def test_state_decoding_agrees_with_canopen_s_table_for_every_statusword():
    names = {s.value.upper(): s for s in State}
    for statusword in range(1 << 16):
        matches = [name for name, (mask, value) in State402.SW_MASK.items() if statusword & mask == value]
        assert len(matches) <= 1
        assert state_of(statusword) is (names[matches[0]] if matches else None), hex(statusword)


@pytest.mark.parametrize("state", list(State))
def test_a_drive_s_statusword_codes_its_state(state):
    for flags in ({}, {"target_reached": True}, {"remote": False, "warning": True}):
        assert state_of(statusword_of(state, **flags)) is state
    word = statusword_of(state, target_reached=True)
    assert word & 0x0400 and word & 0x0200  # bit 10 target reached, bit 9 remote
    # bit 5 (quick stop, active low) is 0 exactly in quick stop active among the operational states
    if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED):
        assert word & 0x20
    if state is S.QUICK_STOP_ACTIVE:
        assert not word & 0x20


def test_published_statusword_examples():
    # values drives publish (e.g. the CiA 402 examples and vendor manuals): 0x0250 switch on disabled with
    # remote and voltage, 0x0231 ready to switch on, 0x0233 switched on, 0x0237 operation enabled,
    # 0x0617 quick stop active with target reached, 0x0218 fault, 0x021F fault reaction active
    assert [state_of(w) for w in (0x0250, 0x0231, 0x0233, 0x0237, 0x0617, 0x0218, 0x021F)] == [
        S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE,
        S.FAULT, S.FAULT_REACTION_ACTIVE]
    assert state_of(0x0001) is None  # ready to switch on without bit 5 and the others: no state


def test_quick_stop_option_codes():
    assert [quick_stop_ends_disabled(o) for o in range(9)] == [True] * 5 + [False] * 4
    assert Command.QUICK_STOP.value == "quick stop"
