"""The daemon's own states and the one table of transitions between them.

Separate from the drivers' lifecycle: the daemon is IDLE until the drives are active,
then HOLDs position, RUNs a task or a move, STOPs with a jerk-limited ramp back to HOLD.
FAULT (a supervisor violation configured as fatal, a driver fault) and ESTOP are latched
until a ``reset``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping


class DaemonState(enum.Enum):
    """What the daemon is doing."""

    IDLE = "idle"  # drives not active; nothing commanded
    HOLD = "hold"  # drives active, holding the current position
    RUNNING = "running"  # executing a task or a move
    STOPPING = "stopping"  # jerk-limited ramp to rest, then HOLD
    FAULT = "fault"  # latched until reset
    ESTOP = "estop"  # immediate quick stop, latched until reset


S = DaemonState
TRANSITIONS: Mapping[DaemonState, frozenset[DaemonState]] = {
    S.IDLE: frozenset({S.HOLD, S.FAULT, S.ESTOP}),
    S.HOLD: frozenset({S.RUNNING, S.IDLE, S.FAULT, S.ESTOP}),
    S.RUNNING: frozenset({S.STOPPING, S.HOLD, S.FAULT, S.ESTOP}),
    S.STOPPING: frozenset({S.HOLD, S.FAULT, S.ESTOP}),
    S.FAULT: frozenset({S.IDLE, S.ESTOP}),
    S.ESTOP: frozenset({S.IDLE}),
}
"""Allowed transitions. RUNNING → HOLD is the supervisor's stop (a hold at once, for a
non-fatal violation) and the end of a task; a reset leaves FAULT / ESTOP for IDLE, from
which the daemon re-activates the drives into HOLD."""


class TransitionError(Exception):
    """A transition the table does not allow."""


class StateMachine:
    """Holds the daemon's state and enforces :data:`TRANSITIONS`."""

    def __init__(self) -> None:
        self.state = DaemonState.IDLE
        self.reason = "start-up"

    def can(self, target: DaemonState) -> bool:
        """True if moving to ``target`` is allowed now."""
        return target in TRANSITIONS[self.state]

    def to(self, target: DaemonState, reason: str) -> DaemonState:
        """Move to ``target`` for ``reason``; return the previous state."""
        if not self.can(target):
            raise TransitionError(
                f"cannot go from {self.state.name} to {target.name} ({reason})")
        previous, self.state, self.reason = self.state, target, reason
        return previous
