"""A drive's own timers and its reactions to them.

The end of a quick stop or fault reaction (fixed ramps), the SYNC timeout (LWA4 0x200E,
EMCY 0x8100, quick stop), the master-heartbeat consumer (0x1016, EMCY 0x8130, reaction
0x6007 on wheel drives, FAULT on LWA4 modules) and the RPDO1 deadline (0x1400 sub5, wheel
drives, EMCY 0x8250, reaction 0x6007); each EMCY goes out before the state changes.
Receptions are noted by the notifier thread (receive times, monotonic s); :meth:`poll`
runs in the emulator's watchdog thread with the drive's lock held.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from sim.emulator import dictionary as odx
from sim.emulator.ds402 import QUICK_STOP_OPTIONS, AbortConnection, Command, State

if TYPE_CHECKING:
    from sim.emulator.device import EmulatedDrive

logger = logging.getLogger(__name__)

EMCY_SYNC_TIMEOUT = 0x8100
EMCY_HEARTBEAT = 0x8130
EMCY_RPDO_TIMEOUT = 0x8250
REGISTER_COMM_ERROR = 0x11
"""Error register: generic (bit 0) and communication (bit 4)."""
HEARTBEAT_TIME_MASK = 0xFFFF
HEARTBEAT_NODE_SHIFT = 16
NODE_MASK = 0x7F
MS, US = 1e-3, 1e-6

SUPERVISED = frozenset((State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE))
"""States in which the drive watches SYNC, the master's heartbeat and its RPDO (an
assumption: a drive whose power stage is off has nothing to stop)."""


class DriveTimers:
    """The timers of ``drive``; ``period`` (s) is the SYNC period assumed while 0x1006 is 0."""

    QUICK_STOP_TIME = 0.1
    """s from quick stop to standstill (the ramp of a real drive)."""
    FAULT_REACTION_TIME = 0.02
    """s in Fault Reaction Active before Fault."""

    def __init__(self, drive: EmulatedDrive, period: float) -> None:
        self.drive = drive
        self.period = period
        self.stop_since: float | None = None
        """When the quick stop or fault reaction began."""
        self.last_sync: float | None = None
        """Receive time of the last SYNC (None before the first)."""
        self.master_seen: float | None = None
        """Receive time of the master's last heartbeat since 0x1016 was written (None: not
        supervising)."""
        self.rpdo_seen: float | None = None
        """Receive time of the last RPDO1 while operational (None: no deadline running)."""

    def reset(self) -> None:
        """Every timer stopped (a reboot)."""
        self.stop_since = self.last_sync = self.master_seen = self.rpdo_seen = None

    def on_sync_received(self, t: float) -> None:
        """A SYNC received at ``t`` (the sync timeout watches reception)."""
        self.last_sync = t

    def on_master_heartbeat(self, t: float, node_id: int) -> None:
        """A heartbeat of ``node_id`` received at ``t``: noted while 0x1016 sub1 has a time
        and names that node (a heartbeat of another node feeds no consumer)."""
        word = self.drive.value(odx.CONSUMER_HEARTBEAT, 1)
        if word & HEARTBEAT_TIME_MASK and word >> HEARTBEAT_NODE_SHIFT & NODE_MASK == node_id:
            self.master_seen = t

    def poll(self, now: float) -> None:
        """The end of a quick stop or fault reaction, the SYNC timeout, the master-heartbeat
        consumer and the RPDO deadline at ``now`` (monotonic s, the frames' time)."""
        self._finish_stop(now)
        if not self.drive.operational:
            self.rpdo_seen = None  # the deadline runs again from the next RPDO
            return
        if self.drive.state not in SUPERVISED:
            return
        self._watch_sync(now)
        self._watch_master(now)
        self._watch_rpdo(now)

    def _finish_stop(self, now: float) -> None:
        d, since = self.drive, self.stop_since
        if since is None:
            return
        if d.state is State.QUICK_STOP_ACTIVE and now - since >= self.QUICK_STOP_TIME:
            self.stop_since = None
            if not QUICK_STOP_OPTIONS[d.quick_stop_option].stays:
                d.enter(State.SWITCH_ON_DISABLED, "quick stop done (transition 12)")
        elif d.state is State.FAULT_REACTION_ACTIVE and now - since >= self.FAULT_REACTION_TIME:
            self.stop_since = None
            d.enter(State.FAULT, "fault reaction done (transition 14)")

    def _sync_period(self) -> float:
        """s: 0x1006, else the emulator's period."""
        return self.drive.value(odx.COMMUNICATION_CYCLE) * US or self.period

    def _watch_sync(self, now: float) -> None:
        d = self.drive
        if not d.profile.lwa4 or self.last_sync is None or d.state is not State.OPERATION_ENABLED:
            return
        limit = d.value(odx.SYNC_TIMEOUT_FACTOR) * self._sync_period()
        if limit and now - self.last_sync > limit:
            logger.warning("node %d: no SYNC for %.0f ms: quick stop", d.id,
                           (now - self.last_sync) / MS)
            d.send_emcy(EMCY_SYNC_TIMEOUT, REGISTER_COMM_ERROR)
            d.local_command(Command.QUICK_STOP, "SYNC timeout (0x200E)")

    def _watch_master(self, now: float) -> None:
        d = self.drive
        word = d.value(odx.CONSUMER_HEARTBEAT, 1)
        timeout = (word & HEARTBEAT_TIME_MASK) * MS
        if not timeout or self.master_seen is None or now - self.master_seen <= timeout:
            return
        logger.warning("node %d: heartbeat of node %d lost (none for %.0f ms)", d.id,
                       word >> HEARTBEAT_NODE_SHIFT & NODE_MASK, (now - self.master_seen) / MS)
        self.master_seen = None
        d.send_emcy(EMCY_HEARTBEAT, REGISTER_COMM_ERROR)
        if d.profile.lwa4:
            self._fault_reaction(EMCY_HEARTBEAT, "master heartbeat lost",
                                 odx.FaultLine.MASTER_HEARTBEAT)
        else:
            self._abort_connection(EMCY_HEARTBEAT, "master heartbeat lost")

    def _watch_rpdo(self, now: float) -> None:
        d = self.drive
        if not d.offers(odx.RPDO_COMM, odx.COMM_EVENT_TIMER) or self.rpdo_seen is None:
            return
        deadline = d.value(odx.RPDO_COMM, odx.COMM_EVENT_TIMER) * MS
        if not deadline or now - self.rpdo_seen <= deadline:
            return
        logger.warning("node %d: no RPDO1 for %.0f ms", d.id, (now - self.rpdo_seen) / MS)
        self.rpdo_seen = None
        d.send_emcy(EMCY_RPDO_TIMEOUT, REGISTER_COMM_ERROR)
        self._abort_connection(EMCY_RPDO_TIMEOUT, "RPDO1 deadline (0x1400 sub5)")

    def _fault_reaction(self, code: int, why: str, line: int = 0) -> None:
        """Transition 13 for error ``code`` (its EMCY already sent; ``line``: an LWA4
        module's 0x200B:3)."""
        d = self.drive
        d.error_code = code
        d.error_register = REGISTER_COMM_ERROR
        d.enter(State.FAULT_REACTION_ACTIVE, why, line)

    def _abort_connection(self, code: int, why: str) -> None:
        """The 0x6007 reaction to error ``code`` (its EMCY already sent)."""
        option = AbortConnection(self.drive.value(odx.ABORT_CONNECTION))
        if option is AbortConnection.FAULT:
            self._fault_reaction(code, why)
        elif option is AbortConnection.DISABLE_VOLTAGE:
            self.drive.local_command(Command.DISABLE_VOLTAGE, why)
        elif option is AbortConnection.QUICK_STOP:
            self.drive.local_command(Command.QUICK_STOP, why)
