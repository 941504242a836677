"""The device side of the CiA 402 (IEC 61800-7-201) drive state machine, as data tables.

Written from the standard's tables, not from the master's code (``drivers.canopen.cia402``):
the statusword bit patterns of each state, the device control commands with the controlword
bits that encode them, the numbered state transitions, the quick stop option codes (0x605A)
and the abort connection option codes (0x6007). A shared mistake would otherwise pass every
test of the master against this emulator.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

logger = logging.getLogger(__name__)


# statusword bits (0x6041)
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
"""Set while no quick stop is active (the bit is active low)."""
SW_SWITCH_ON_DISABLED = 1 << 6
SW_REMOTE = 1 << 9
SW_OPERATION_MODE_SPECIFIC = 1 << 12
"""Interpolated position mode: "ip mode active"."""


class State(enum.Enum):
    """The power drive system states, each valued by its state bits (0, 1, 2, 3, 5, 6) of
    the statusword, as the standard's table gives them ("x" bits clear)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = SW_SWITCH_ON_DISABLED
    READY_TO_SWITCH_ON = SW_QUICK_STOP | SW_READY_TO_SWITCH_ON
    SWITCHED_ON = SW_QUICK_STOP | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON
    OPERATION_ENABLED = SW_QUICK_STOP | SW_OPERATION_ENABLED | SW_SWITCHED_ON \
        | SW_READY_TO_SWITCH_ON
    QUICK_STOP_ACTIVE = SW_OPERATION_ENABLED | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON
    FAULT_REACTION_ACTIVE = SW_FAULT | SW_OPERATION_ENABLED | SW_SWITCHED_ON \
        | SW_READY_TO_SWITCH_ON
    FAULT = SW_FAULT

    def __str__(self) -> str:
        """The state's name as the standard writes it (e.g. "switch on disabled")."""
        return self.name.lower().replace("_", " ")


POWERED = frozenset((State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                     State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE))
"""States with the high voltage applied (statusword bit 4)."""
TORQUE_ON = frozenset((State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                       State.FAULT_REACTION_ACTIVE))
"""States in which the drive function is enabled (the motor is under control)."""


def statusword(state: State, *, mode_specific: bool = False) -> int:
    """0x6041 of a drive in ``state`` (remote bit set: it takes the controlword)."""
    sw = state.value | SW_REMOTE
    if state in POWERED:
        sw |= SW_VOLTAGE_ENABLED
    if mode_specific:
        sw |= SW_OPERATION_MODE_SPECIFIC
    return sw


# controlword bits (0x6040)
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2
"""Clear to command a quick stop (active low)."""
CW_ENABLE_OPERATION = 1 << 3
CW_OPERATION_MODE_SPECIFIC = 1 << 4
"""Interpolated position mode: "enable ip mode"."""
CW_FAULT_RESET = 1 << 7


class Command(enum.Enum):
    """The device control commands (disable operation = switch on, enable operation =
    switch on + enable operation: the same bits, told apart by the state)."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


_COMMAND_BITS = CW_FAULT_RESET | CW_ENABLE_OPERATION | CW_QUICK_STOP | CW_ENABLE_VOLTAGE \
    | CW_SWITCH_ON
COMMANDS: tuple[tuple[int, int, Command], ...] = (
    (CW_FAULT_RESET | CW_QUICK_STOP | CW_ENABLE_VOLTAGE | CW_SWITCH_ON,
     CW_QUICK_STOP | CW_ENABLE_VOLTAGE, Command.SHUTDOWN),
    (_COMMAND_BITS, CW_QUICK_STOP | CW_ENABLE_VOLTAGE | CW_SWITCH_ON, Command.SWITCH_ON),
    (_COMMAND_BITS, CW_ENABLE_OPERATION | CW_QUICK_STOP | CW_ENABLE_VOLTAGE | CW_SWITCH_ON,
     Command.ENABLE_OPERATION),
    (CW_FAULT_RESET | CW_ENABLE_VOLTAGE, 0, Command.DISABLE_VOLTAGE),
    (CW_FAULT_RESET | CW_QUICK_STOP | CW_ENABLE_VOLTAGE, CW_ENABLE_VOLTAGE, Command.QUICK_STOP),
)
"""(mask, value, command): a controlword ``cw`` gives ``command`` if ``cw & mask == value``
(bits 7, 3, 2, 1, 0 of the standard's table; "x" bits out of the mask)."""


def command_of(controlword: int, previous: int) -> Command | None:
    """The command of ``controlword`` after ``previous`` (fault reset: bit 7's rising edge;
    while bit 7 stays set no command is given)."""
    if controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET if not previous & CW_FAULT_RESET else None
    for mask, value, command in COMMANDS:
        if controlword & mask == value:
            return command
    return None


TRANSITIONS: dict[tuple[State, Command], tuple[int, State]] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): (2, State.READY_TO_SWITCH_ON),
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): (3, State.SWITCHED_ON),
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (3, State.OPERATION_ENABLED),
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): (4, State.OPERATION_ENABLED),
    (State.OPERATION_ENABLED, Command.SWITCH_ON): (5, State.SWITCHED_ON),
    (State.SWITCHED_ON, Command.SHUTDOWN): (6, State.READY_TO_SWITCH_ON),
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): (7, State.SWITCH_ON_DISABLED),
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (7, State.SWITCH_ON_DISABLED),
    (State.OPERATION_ENABLED, Command.SHUTDOWN): (8, State.READY_TO_SWITCH_ON),
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (9, State.SWITCH_ON_DISABLED),
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): (10, State.SWITCH_ON_DISABLED),
    (State.SWITCHED_ON, Command.QUICK_STOP): (10, State.SWITCH_ON_DISABLED),
    (State.OPERATION_ENABLED, Command.QUICK_STOP): (11, State.QUICK_STOP_ACTIVE),
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (12, State.SWITCH_ON_DISABLED),
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (16, State.OPERATION_ENABLED),
    (State.FAULT, Command.FAULT_RESET): (15, State.SWITCH_ON_DISABLED),
}
"""(state, command) -> (transition number, next state), the commanded transitions; 3 with
"enable operation" is the table's "switch on + enable operation" (3 then 4 at once). A pair
not listed leaves the state as it is. Transitions 0, 1 (start-up), 12 at the end of a quick
stop, 13 (a fault) and 14 (end of the fault reaction) are the drive's own."""
QUICK_STOP_RETURN = 16
"""Transition 16 (quick stop active -> operation enabled) needs a 0x605A option 5...8."""


@dataclass(frozen=True, slots=True)
class QuickStopOption:
    """What one 0x605A value does: its ramp (None: the drive function is disabled at once)
    and whether the drive stays in Quick Stop Active at standstill."""

    ramp: str | None
    stays: bool


QUICK_STOP_OPTIONS: dict[int, QuickStopOption] = {
    0: QuickStopOption(None, False),  # disable drive function
    1: QuickStopOption("slow down ramp", False),
    2: QuickStopOption("quick stop ramp", False),
    3: QuickStopOption("current limit", False),
    4: QuickStopOption("voltage limit", False),
    5: QuickStopOption("slow down ramp", True),
    6: QuickStopOption("quick stop ramp", True),
    7: QuickStopOption("current limit", True),
    8: QuickStopOption("voltage limit", True),
}
"""The 0x605A values of CiA 402 (negative ones are manufacturer-specific: not offered)."""


class AbortConnection(enum.IntEnum):
    """0x6007 abort connection option codes: the reaction to a lost connection."""

    NO_ACTION = 0
    FAULT = 1
    DISABLE_VOLTAGE = 2
    QUICK_STOP = 3


def next_state(state: State, command: Command | None, quick_stop_option: int) -> State:
    """The commanded transition of a drive in ``state`` (``state`` when there is none)."""
    if command is None:
        return state
    number, after = TRANSITIONS.get((state, command), (0, state))
    if number == QUICK_STOP_RETURN and not QUICK_STOP_OPTIONS[quick_stop_option].stays:
        return state
    return after
