"""The diagnostics channel: an SDO side channel that reads, during operation, at most one
exchange a cycle in the cycle's slack (docs/can.md, "Diagnostics channel"): each LWA4
module's detailed error (0x200B:1 and :3, :mod:`~drivers.canopen.errordetails`) once after
it reports FAULT, and, round-robin, every module's board temperature (0x200D:1).

The cycle calls :meth:`DiagnosticsChannel.kick` at its end, after the TPDOs were collected,
under ``BusCycle.lock``: it settles the exchange of the cycle before (the answer taken, or
dropped and counted as a timeout when it came later than its slack or not at all), notes
the modules that entered or left FAULT, then, when nothing is pending, sends one expedited
SDO upload request, only when ``answer_time`` remains before ``sync_margin`` ahead of the
next SYNC: a faulted module's 0x200B first (the driver INACTIVE, ACTIVE or FAULT and not
resetting), else the next temperature due (INACTIVE or ACTIVE, no fault latched). Nothing
waits for an answer: it is stored by the notifier thread
(:meth:`DiagnosticsChannel.on_response`, store only, when it names the object asked for)
and taken at the next kick. The canopen library's SDO client of the node sees the answer
too and drops it at its next request (it empties its queue first); that client is idle
whenever the channel sends (start-up and commutation happen while UNCONFIGURED, when the
channel sends nothing; a reset sets :attr:`DiagnosticsChannel.resetting` and waits until
no exchange is pending before its first SDO).

A reading crossing ``warning_temperature`` or ``hold_temperature`` (again only after it was
``hysteresis`` below) makes one :class:`~drivers.base.Notice` and one log line, and so do a
fault's error details once every sub is read or given up.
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
from drivers.canopen.cia402 import State
from drivers.canopen.errordetails import FaultDetails, Member
from drivers.canopen.network import SDO_RX_BASE, SDO_TX_BASE, CanNetwork
from drivers.canopen.node import DriveNode
from drivers.canopen.options import DiagnosticsOptions
from drivers.canopen.stamps import StampClock

logger = logging.getLogger(__name__)

PCB_TEMPERATURE = Member("temperature", (0x200D, 1), 4, "<f")
"""LWA4 ``actual_pcb_temperature``: REAL32, ro (SCHUNK's device file); °C assumed."""
UPLOAD_REQUEST = 0x40
"""SDO client command: initiate upload (CiA 301)."""
UPLOAD_RESPONSE_MASK, UPLOAD_RESPONSE = 0xE0, 0x40
EXPEDITED, SIZE_GIVEN = 0x02, 0x01
ABORT = 0x80
"""SDO server command: abort transfer (the abort code in bytes 4-7)."""
SDO_FRAME = 8
"""Bytes of every SDO frame (CiA 301): a shorter answer is malformed, not stored."""
LATE_ANSWER = 0.25
"""s after a request unanswered within its slack during which its answer may still come
(the in-process emulator's came up to 69 ms late): a reset waits that long before the
nodes' own SDO clients are used (a stray answer would be taken as theirs)."""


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
    """Temperature requests unanswered within their slack (the answer, if any, dropped)."""
    refused: int = 0
    """Temperature answers that were an SDO abort or not a 4-byte expedited upload."""
    due: float = 0.0
    """Monotonic s from which the next temperature request may go out."""
    warned: bool = False
    held: bool = False
    failing: bool = False
    """The last temperature request got no usable answer (logged once a run)."""
    faulted: bool = False
    """Seen in FAULT since it last left it: its 0x200B is asked for once per fault."""
    details: FaultDetails | None = None
    """0x200B of its last fault (None before the first)."""

    def status(self, now: float) -> dict[str, object]:
        """The ``drives`` entry of ``diagnostics()``."""
        known = math.isfinite(self.celsius)
        return {"node": self.node.id, "temperature": round(self.celsius, 2) if known else None,
                "age": round(now - self.read_at, 3) if known else None, "reads": self.reads,
                "timeouts": self.timeouts, "refused": self.refused,
                "error_details": None if self.details is None else self.details.status()}


@dataclass(slots=True)
class Exchange:
    """The request in flight: to whom, for which object, until when its answer counts
    (monotonic s); ``details`` the fault it belongs to (None: a temperature)."""

    drive: DriveDiagnostics
    member: Member
    deadline: float
    details: FaultDetails | None = None
    answer: bytes | None = None
    answered_at: float = math.nan


@dataclass(frozen=True, slots=True)
class Refusal:
    """An answer that carries no value: an SDO abort (``abort``) or another answer."""

    why: str
    abort: bool


def expedited_payload(answer: bytes, size: int) -> bytes | Refusal:
    """The ``size`` data bytes of an expedited upload answer, or why it has none."""
    command = answer[0]
    if command == ABORT:
        return Refusal(f"SDO abort 0x{struct.unpack_from('<I', answer, 4)[0]:08X}", True)
    sized = command & SIZE_GIVEN
    if command & UPLOAD_RESPONSE_MASK != UPLOAD_RESPONSE or not command & EXPEDITED or (
            sized and 4 - ((command >> 2) & 0x3) != size):
        return Refusal(f"not a {size}-byte expedited answer (0x{command:02X})", False)
    return answer[4:4 + size]


class DiagnosticsChannel:
    """The channel over ``nodes`` (those that are LWA4 modules); ``running()`` says when it
    may read temperatures (the driver INACTIVE or ACTIVE, no fault latched), ``watching()``
    when it notes faults and may read their details (INACTIVE, ACTIVE or FAULT; not while
    :attr:`resetting`); ``event_time()`` is the driver's clock for a Notice."""

    def __init__(self, nodes: Sequence[DriveNode], options: DiagnosticsOptions,
                 period: float, clock: StampClock, running: Callable[[], bool],
                 watching: Callable[[], bool], event_time: Callable[[], float]) -> None:
        self.options = options
        self.period = period
        self.clock = clock
        self.running = running
        self.watching = watching
        self.event_time = event_time
        self.drives = tuple(DriveDiagnostics(n) for n in nodes if n.profile.lwa4) \
            if options.enabled else ()
        self._by_cob = {SDO_TX_BASE + d.node.id: d for d in self.drives}
        self._next = 0
        self._pending: Exchange | None = None
        self._quiet_from = -math.inf
        """Monotonic s from which no late answer is expected (:data:`LATE_ANSWER`)."""
        self.resetting = False
        """Set by the driver while a reset runs: no request goes out (the nodes' own SDO
        clients are in use)."""
        self.requests = 0
        self.no_slack = 0
        """Cycles that had a request due but too little slack for its exchange."""
        self.notices: collections.deque[Notice] = collections.deque(maxlen=64)

    @property
    def idle(self) -> bool:
        """No exchange in flight, nor an answer late past its slack still expected (any
        thread; single reads)."""
        return self._pending is None and self.clock.now() >= self._quiet_from

    def subscribe(self, net: CanNetwork) -> None:
        """Take the modules' SDO answers (beside the canopen library's client)."""
        for cob in self._by_cob:
            net.network.subscribe(cob, self.on_response)

    # -- notifier thread (store only) ---------------------------------------------------
    def on_response(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """An SDO answer of a module: stored when it answers the request in flight (the
        same module and object: an abort names it too)."""
        p = self._pending
        if (p is None or p.answer is not None or self._by_cob.get(can_id) is not p.drive
                or len(data) != SDO_FRAME):
            return  # not ours, or a malformed frame (an SDO frame has 8 bytes)
        if bytes(data[1:4]) != struct.pack("<HB", *p.member.obj):
            return  # the library's exchange, not ours
        p.answered_at = self.clock.convert(timestamp)
        p.answer = bytes(data)

    # -- the cycle's thread -------------------------------------------------------------
    def kick(self, net: CanNetwork, sync_time: float) -> None:
        """At the end of the cycle whose SYNC went out at ``sync_time`` (monotonic s):
        settle the exchange before, note faults, then at most one request in this cycle's
        slack: a fault's details first, else a temperature."""
        now = self.clock.now()
        if self._pending is not None:
            self._settle(self._pending, now)
        if not self.drives:
            return
        watching = self.watching()
        if watching:
            self._note_faults()
        if self._pending is not None:
            return
        deadline = sync_time + self.period - self.options.sync_margin
        ask = self._details_due(deadline) if watching and not self.resetting else None
        if ask is None and self.running():
            drive = self._due(now)
            ask = None if drive is None else Exchange(drive, PCB_TEMPERATURE, deadline)
        if ask is None:
            return
        if now + self.options.answer_time > deadline:
            self.no_slack += 1
            return
        self._send(net, ask, now)

    def _note_faults(self) -> None:
        """A module newly in FAULT gets its details to read; one out of it may fault anew."""
        for d in self.drives:
            state = d.node.state
            if state is State.FAULT and not d.faulted:
                d.faulted = True
                d.details = FaultDetails(self.event_time())
            elif state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                d.faulted = False

    def found_in_fault(self, node: DriveNode, details: FaultDetails) -> None:
        """A module the start-up found in FAULT, with its 0x200B as the start-up read it
        before the fault reset (and logged): a Notice and ``error_details`` as for a
        fault's details, stamped now; nothing while the channel is off (the start-up's
        log line holds them)."""
        for d in self.drives:
            if d.node is node:
                details.t = self.event_time()
                d.details = details
                self.notices.append(Notice(details.t, node.name, self._describe(d, details)))

    @staticmethod
    def _describe(d: DriveDiagnostics, details: FaultDetails) -> str:
        return f"node {d.node.id} ({d.node.name}): error details 0x200B: {details.describe()}"

    def _details_due(self, deadline: float) -> Exchange | None:
        """The exchange for the first module (node order) with a sub of its fault's 0x200B
        still to read."""
        for d in self.drives:
            if d.details is not None and (member := d.details.next) is not None:
                return Exchange(d, member, deadline, d.details)
        return None

    def _due(self, now: float) -> DriveDiagnostics | None:
        """The next module due for its temperature, round-robin from the one after the
        last asked."""
        n = len(self.drives)
        for k in range(n):
            d = self.drives[(self._next + k) % n]
            if d.due <= now:
                self._next = (self._next + k + 1) % n
                return d
        return None

    def _send(self, net: CanNetwork, p: Exchange, now: float) -> None:
        index, sub = p.member.obj
        if p.details is None:
            p.drive.due = now + self.options.interval
        else:
            p.details.asked()
        self._pending = p  # before the request: its answer is fast
        try:
            net.send(SDO_RX_BASE + p.drive.node.id,
                     struct.pack("<BHB4x", UPLOAD_REQUEST, index, sub))
        except (can.CanError, OSError) as exc:  # a full transmit queue: the next one due
            self._pending = None
            logger.debug("node %d: diagnostics request not sent: %s", p.drive.node.id, exc)
            return
        self.requests += 1

    def _settle(self, p: Exchange, now: float) -> None:
        """The answer taken when it came within its slack; dropped (a timeout) once the
        slack is over without one."""
        if p.answer is not None and p.answered_at <= p.deadline:
            self._pending = None
            if p.details is None:
                self._take(p.drive, p.answer, p.answered_at)
            else:
                self._take_detail(p.drive, p.details, p.member, p.answer)
        elif now > p.deadline:
            self._pending = None
            if p.answer is None:
                self._quiet_from = now + LATE_ANSWER
            why = "no answer within the cycle's slack" if p.answer is None \
                else f"answer {(p.answered_at - p.deadline) * 1e3:.1f} ms too late"
            if p.details is None:
                p.drive.timeouts += 1
                self._failed(p.drive, why)
            else:
                p.details.timed_out(p.member)
                self._details_settled(p.drive, p.details)

    def _take_detail(self, d: DriveDiagnostics, details: FaultDetails, member: Member,
                     answer: bytes) -> None:
        payload = expedited_payload(answer, member.size)
        if isinstance(payload, Refusal):
            details.refused(member, f"not supported ({payload.why})" if payload.abort
                            else payload.why)
        else:
            details.took(member, member.decode(payload))
        self._details_settled(d, details)

    def _details_settled(self, d: DriveDiagnostics, details: FaultDetails) -> None:
        """Once every sub is read or given up: one Notice and one log line."""
        if details.todo:
            return
        message = self._describe(d, details)
        logger.warning("%s", message)
        self.notices.append(Notice(self.event_time(), d.node.name, message))

    def _take(self, d: DriveDiagnostics, answer: bytes, at: float) -> None:
        payload = expedited_payload(answer, PCB_TEMPERATURE.size)
        if isinstance(payload, Refusal):
            d.refused += 1
            self._failed(d, payload.why)
            return
        d.celsius = float(PCB_TEMPERATURE.decode(payload))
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
