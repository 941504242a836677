"""The diagnostics channel: an SDO side channel that reads the LWA4 modules' board
temperature (0x200D:1) during operation, round-robin, at most one exchange a cycle, in the
cycle's slack (docs/can.md, "Diagnostics channel").

The cycle calls :meth:`DiagnosticsChannel.kick` at its end, after the TPDOs were collected,
under ``BusCycle.lock``: it settles the exchange of the cycle before (the answer taken, or
dropped and counted as a timeout when it came later than its slack or not at all), then,
when nothing is pending and the channel is running, sends one expedited SDO upload request
to the next module due, only when ``answer_time`` remains before ``sync_margin`` ahead of
the next SYNC. Nothing waits for an answer: it is stored by the notifier thread
(:meth:`DiagnosticsChannel.on_response`, store only) and taken at the next kick. The canopen
library's SDO client of the node sees the answer too and drops it at its next request (it
empties its queue first); the channel runs only while the driver is INACTIVE or ACTIVE, when
that client is idle (start-up, commutation and a reset's SDO happen in other states).

A reading crossing ``warning_temperature`` or ``hold_temperature`` (again only after it was
``hysteresis`` below) makes one :class:`~drivers.base.Notice` and one log line.
"""

from __future__ import annotations

import collections
import logging
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can

from drivers.base import Notice
from drivers.canopen.network import SDO_RX_BASE, SDO_TX_BASE, CanNetwork
from drivers.canopen.node import DriveNode
from drivers.canopen.options import DiagnosticsOptions
from drivers.canopen.stamps import StampClock

logger = logging.getLogger(__name__)

PCB_TEMPERATURE = (0x200D, 1)
"""LWA4 ``actual_pcb_temperature``: REAL32, ro (SCHUNK's device file); °C assumed."""
UPLOAD_REQUEST = 0x40
"""SDO client command: initiate upload (CiA 301)."""
UPLOAD_RESPONSE_MASK, UPLOAD_RESPONSE = 0xE0, 0x40
EXPEDITED, SIZE_GIVEN = 0x02, 0x01
ABORT = 0x80
"""SDO server command: abort transfer (the abort code in bytes 4-7)."""


@dataclass(slots=True)
class DriveDiagnostics:
    """What the channel knows of one module (the cycle's thread writes, any reads)."""

    node: DriveNode
    celsius: float = math.nan
    """°C (unit assumed) of the last reading; nan before the first."""
    read_at: float = math.nan
    """Monotonic s of the last reading's answer."""
    reads: int = 0
    timeouts: int = 0
    """Requests unanswered within their slack (the answer, if any, dropped)."""
    refused: int = 0
    """Answers that were an SDO abort or not a 4-byte expedited upload."""
    due: float = 0.0
    """Monotonic s from which the next request may go out."""
    warned: bool = False
    held: bool = False
    failing: bool = False
    """The last request got no usable answer (logged once a run)."""

    def status(self, now: float) -> dict[str, object]:
        """The ``drives`` entry of ``diagnostics()``."""
        known = math.isfinite(self.celsius)
        return {"node": self.node.id, "temperature": round(self.celsius, 2) if known else None,
                "age": round(now - self.read_at, 3) if known else None, "reads": self.reads,
                "timeouts": self.timeouts, "refused": self.refused}


@dataclass(slots=True)
class Exchange:
    """The request in flight: to whom, until when its answer counts (monotonic s)."""

    drive: DriveDiagnostics
    deadline: float
    answer: bytes | None = None
    answered_at: float = math.nan


class DiagnosticsChannel:
    """The channel over ``nodes`` (those that are LWA4 modules); ``running()`` says when it
    may send (the driver INACTIVE or ACTIVE, no fault latched); ``event_time()`` is the
    driver's clock for a Notice."""

    def __init__(self, nodes: Sequence[DriveNode], options: DiagnosticsOptions,
                 period: float, clock: StampClock, running: Callable[[], bool],
                 event_time: Callable[[], float]) -> None:
        self.options = options
        self.period = period
        self.clock = clock
        self.running = running
        self.event_time = event_time
        self.drives = tuple(DriveDiagnostics(n) for n in nodes if n.profile.lwa4) \
            if options.enabled else ()
        self._by_cob = {SDO_TX_BASE + d.node.id: d for d in self.drives}
        self._next = 0
        self._pending: Exchange | None = None
        self.requests = 0
        self.no_slack = 0
        """Cycles that had a module due but too little slack for its exchange."""
        self.notices: collections.deque[Notice] = collections.deque(maxlen=64)

    def subscribe(self, net: CanNetwork) -> None:
        """Take the modules' SDO answers (beside the canopen library's client)."""
        for cob in self._by_cob:
            net.network.subscribe(cob, self.on_response)

    # -- notifier thread (store only) ---------------------------------------------------
    def on_response(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """An SDO answer of a module: stored when it answers the request in flight."""
        p = self._pending
        if p is None or p.answer is not None or self._by_cob.get(can_id) is not p.drive:
            return
        if bytes(data[1:4]) != struct.pack("<HB", *PCB_TEMPERATURE):
            return  # the library's exchange, not ours
        p.answered_at = self.clock.convert(timestamp)
        p.answer = bytes(data)

    # -- the cycle's thread -------------------------------------------------------------
    def kick(self, net: CanNetwork, sync_time: float) -> None:
        """At the end of the cycle whose SYNC went out at ``sync_time`` (monotonic s):
        settle the exchange before, then at most one request in this cycle's slack."""
        now = self.clock.now()
        if self._pending is not None:
            self._settle(self._pending, now)
        if self._pending is not None or not self.drives or not self.running():
            return
        drive = self._due(now)
        if drive is None:
            return
        deadline = sync_time + self.period - self.options.sync_margin
        if now + self.options.answer_time > deadline:
            self.no_slack += 1
            return
        self._send(net, drive, now, deadline)

    def _due(self, now: float) -> DriveDiagnostics | None:
        """The next module due, round-robin from the one after the last asked."""
        n = len(self.drives)
        for k in range(n):
            d = self.drives[(self._next + k) % n]
            if d.due <= now:
                self._next = (self._next + k + 1) % n
                return d
        return None

    def _send(self, net: CanNetwork, drive: DriveDiagnostics, now: float,
              deadline: float) -> None:
        index, sub = PCB_TEMPERATURE
        drive.due = now + self.options.interval
        self._pending = Exchange(drive, deadline)  # before the request: its answer is fast
        try:
            net.send(SDO_RX_BASE + drive.node.id,
                     struct.pack("<BHB4x", UPLOAD_REQUEST, index, sub))
        except (can.CanError, OSError) as exc:  # a full transmit queue: the next one due
            self._pending = None
            logger.debug("node %d: diagnostics request not sent: %s", drive.node.id, exc)
            return
        self.requests += 1

    def _settle(self, p: Exchange, now: float) -> None:
        """The answer taken when it came within its slack; dropped (a timeout) once the
        slack is over without one."""
        if p.answer is not None and p.answered_at <= p.deadline:
            self._pending = None
            self._take(p.drive, p.answer, p.answered_at)
        elif now > p.deadline:
            self._pending = None
            p.drive.timeouts += 1
            self._failed(p.drive, "no answer within the cycle's slack" if p.answer is None
                         else f"answer {(p.answered_at - p.deadline) * 1e3:.1f} ms too late")

    def _take(self, d: DriveDiagnostics, answer: bytes, at: float) -> None:
        command = answer[0]
        if command & UPLOAD_RESPONSE_MASK != UPLOAD_RESPONSE or not command & EXPEDITED or (
                command & SIZE_GIVEN and (command >> 2) & 0x3):
            d.refused += 1
            code = struct.unpack_from("<I", answer, 4)[0] if command == ABORT else None
            self._failed(d, f"SDO abort 0x{code:08X}" if code is not None
                         else f"not a 4-byte expedited answer (0x{command:02X})")
            return
        d.celsius = struct.unpack_from("<f", answer, 4)[0]
        d.read_at = at
        d.reads += 1
        if d.failing:
            d.failing = False
            logger.info("node %d (%s): board temperature read again: %.1f °C", d.node.id,
                        d.node.name, d.celsius)
        self._check(d)

    def _failed(self, d: DriveDiagnostics, why: str) -> None:
        """Counted; logged when a run of failures starts (never a line a cycle)."""
        if not d.failing:
            d.failing = True
            logger.warning("node %d (%s): board temperature 0x200D:1 not read: %s (counted; "
                           "asked again every %g s)", d.node.id, d.node.name, why,
                           self.options.interval)

    def _check(self, d: DriveDiagnostics) -> None:
        """A crossing of the warning or hold level: one Notice and one log line."""
        o, t = self.options, d.celsius
        d.warned = self._crossed(d, d.warned, t, o.warning_temperature, hold=False)
        d.held = self._crossed(d, d.held, t, o.hold_temperature, hold=True)

    def _crossed(self, d: DriveDiagnostics, above: bool, t: float, level: float, *,
                 hold: bool) -> bool:
        if above:
            return t > level - self.options.hysteresis
        if t < level:
            return False
        what = "HOLD" if hold else "warning"
        message = (f"node {d.node.id} ({d.node.name}): board temperature {t:.1f} °C at or "
                   f"above the {what} level {level:g} °C (socketcan.diagnostics)")
        logger.warning("%s", message)
        self.notices.append(Notice(self.event_time(), d.node.name, message, hold))
        return True

    # -- any thread ---------------------------------------------------------------------
    def hold_reasons(self) -> list[str]:
        """The modules whose last reading crossed the HOLD level and has not come back
        ``hysteresis`` below it, each with that reading."""
        o = self.options
        return [f"node {d.node.id} ({d.node.name}): board temperature {d.celsius:.1f} °C, "
                f"HOLD level {o.hold_temperature:g} °C (until below "
                f"{o.hold_temperature - o.hysteresis:g} °C)" for d in self.drives if d.held]

    def status(self) -> dict[str, object]:
        """Per joint of a module: its :meth:`DriveDiagnostics.status`."""
        now = self.clock.now()
        return {d.node.name: d.status(now) for d in self.drives}
