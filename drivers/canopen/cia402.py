"""The master's side of the CiA 402 drive state machine: decoding a statusword, and the
controlword that walks a drive one step towards a state.

States and the masks that identify them follow CiA 402 / IEC 61800-7-201. The device's side
(controlword decoding, the transitions) is the emulator's own (:mod:`sim.emulator.ds402`),
written from the standard's tables apart from this module.
"""

from __future__ import annotations

import enum


class State(enum.Enum):
    """CiA 402 power drive system states."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value) per state, checked in this order
_STATUS_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

STATUSWORD: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0023,
    State.OPERATION_ENABLED: 0x0027,
    State.QUICK_STOP_ACTIVE: 0x0007,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
"""The state bits of the statusword a drive reports in each state."""

SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
SW_IP_MODE_ACTIVE = 0x1000  # mode 7; in csv/cst: "drive follows the command value"
SW_FOLLOWING_ERROR = 0x2000

CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_DISABLE_OPERATION = 0x0007
CW_FAULT_RESET = 0x0080
CW_HALT = 0x0100
CW_ENABLE_IP_MODE = 0x0010
"""Mode 7 (interpolated position): the drive follows the interpolation data."""


def decode(statusword: int) -> State:
    """The state a statusword reports."""
    for mask, value, state in _STATUS_PATTERNS:
        if statusword & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON  # unreachable: the patterns cover every value


def step_towards(state: State, target: State, enable_bits: int = 0) -> int:
    """The controlword that moves a drive in ``state`` one step towards ``target``
    (SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, SWITCHED_ON or OPERATION_ENABLED)."""
    order = [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
             State.OPERATION_ENABLED]
    if state is State.FAULT:
        return CW_FAULT_RESET
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
        return CW_DISABLE_VOLTAGE
    if state is State.QUICK_STOP_ACTIVE:
        return CW_DISABLE_VOLTAGE
    here, there = order.index(state), order.index(target)
    if there == 0:
        return CW_DISABLE_VOLTAGE
    if here == there:
        return {1: CW_SHUTDOWN, 2: CW_SWITCH_ON, 3: CW_ENABLE_OPERATION | enable_bits}[here]
    if here < there:
        return {0: CW_SHUTDOWN, 1: CW_SWITCH_ON, 2: CW_ENABLE_OPERATION | enable_bits}[here]
    return {3: CW_SWITCH_ON, 2: CW_SHUTDOWN, 1: CW_DISABLE_VOLTAGE}[here]
