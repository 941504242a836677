"""SocketCAN error frames: decoded, counted by class, logged by episode, limited by rate.

A CAN controller's Linux driver reports trouble on the bus as error frames (CAN_ERR_FLAG in
the CAN ID) to every raw socket that asks for them (python-can's socketcan bus asks for all
classes). The values here are those of the kernel's UAPI header
``include/uapi/linux/can/error.h``, checked against ``/usr/include/linux/can/error.h`` of
Debian 12's linux-libc-dev 6.1.187: the classes are bits of the CAN ID; ``data[0]`` is the
bit where arbitration was lost, ``data[1]`` the controller's status, ``data[2]`` and
``data[3]`` a protocol violation's type and location, ``data[4]`` the transceiver's status,
``data[5]`` reserved, ``data[6]`` / ``data[7]`` the TX / RX error counters (valid with
CAN_ERR_CNT). The kernel always sends 8 data bytes (CAN_ERR_DLC); a shorter frame is read
as padded with zeros. On vcan no controller makes them: the tests send synthetic ones.

Thread rules: :class:`BusErrors` is written by the notifier thread only (one bus's
receiving thread); its public attributes are plain values any thread may read.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import logging
import math
from dataclasses import dataclass

logger = logging.getLogger(__name__)

CAN_ERR_MASK = 0x1FFFFFFF
"""The bits of an error frame's CAN ID that carry its classes."""


class ErrorClass(enum.IntFlag):
    """The error classes: bits of an error frame's CAN ID (CAN_ERR_TX_TIMEOUT ...)."""

    TX_TIMEOUT = 0x001
    """a frame not sent in time (reported by the netdevice driver)"""
    LOST_ARBITRATION = 0x002
    """data[0]: the bit (0: unspecified)"""
    CONTROLLER = 0x004
    """data[1]: :class:`Controller`"""
    PROTOCOL = 0x008
    """data[2]: :class:`Violation`, data[3]: its location"""
    TRANSCEIVER = 0x010
    """data[4]: the transceiver's status"""
    NO_ACK = 0x020
    """no ACK received on transmission"""
    BUS_OFF = 0x040
    BUS_ERROR = 0x080
    """a bus error (may flood)"""
    RESTARTED = 0x100
    """the controller restarted (after bus-off: ``restart-ms`` or ``ip link set … type can
    restart``)"""
    COUNTERS = 0x200
    """data[6] / data[7] hold the TX / RX error counters"""


class Controller(enum.IntFlag):
    """data[1] of a CONTROLLER frame (CAN_ERR_CRTL_*): overflows and the new error state."""

    RX_OVERFLOW = 0x01
    TX_OVERFLOW = 0x02
    RX_WARNING = 0x04
    TX_WARNING = 0x08
    RX_PASSIVE = 0x10
    TX_PASSIVE = 0x20
    ACTIVE = 0x40
    """back to error-active"""


CONTROLLER_STATUS = {
    Controller.RX_OVERFLOW: "RX overflow", Controller.TX_OVERFLOW: "TX overflow",
    Controller.RX_WARNING: "RX warning", Controller.TX_WARNING: "TX warning",
    Controller.RX_PASSIVE: "RX passive", Controller.TX_PASSIVE: "TX passive",
    Controller.ACTIVE: "back to error-active"}
"""data[1]'s bits by name."""
PASSIVE = Controller.RX_PASSIVE | Controller.TX_PASSIVE
STATE_BITS = Controller.RX_WARNING | Controller.TX_WARNING | PASSIVE | Controller.ACTIVE
"""The bits of data[1] that report a new error state (the others: overflows)."""


class Violation(enum.IntFlag):
    """data[2] of a PROTOCOL frame (CAN_ERR_PROT_*): the kind of violation."""

    BIT = 0x01
    FORM = 0x02
    STUFF = 0x04
    BIT0 = 0x08
    """unable to send a dominant bit"""
    BIT1 = 0x10
    """unable to send a recessive bit"""
    OVERLOAD = 0x20
    ACTIVE = 0x40
    """active error announcement"""
    TX = 0x80
    """on transmission"""


VIOLATIONS = {Violation.BIT: "single bit", Violation.FORM: "frame format",
              Violation.STUFF: "bit stuffing", Violation.BIT0: "dominant bit not sent",
              Violation.BIT1: "recessive bit not sent", Violation.OVERLOAD: "bus overload",
              Violation.ACTIVE: "active error announcement", Violation.TX: "on transmission"}
LOCATIONS = {0x03: "start of frame", 0x02: "ID bits 28-21", 0x06: "ID bits 20-18",
             0x04: "substitute RTR", 0x05: "identifier extension", 0x07: "ID bits 17-13",
             0x0F: "ID bits 12-5", 0x0E: "ID bits 4-0", 0x0C: "RTR", 0x0D: "reserved bit 1",
             0x09: "reserved bit 0", 0x0B: "data length code", 0x0A: "data section",
             0x08: "CRC sequence", 0x18: "CRC delimiter", 0x19: "ACK slot",
             0x1B: "ACK delimiter", 0x1A: "end of frame", 0x12: "intermission"}
"""data[3] of a PROTOCOL frame (CAN_ERR_PROT_LOC_*); 0: unspecified."""
TRANSCEIVER = {0x04: "CANH no wire", 0x05: "CANH short to BAT", 0x06: "CANH short to VCC",
               0x07: "CANH short to GND", 0x40: "CANL no wire", 0x50: "CANL short to BAT",
               0x60: "CANL short to VCC", 0x70: "CANL short to GND",
               0x80: "CANL short to CANH"}
"""data[4] of a TRANSCEIVER frame (CAN_ERR_TRX_*); 0: unspecified."""


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    """One decoded error frame."""

    classes: ErrorClass
    arbitration_bit: int
    """data[0]: the bit where arbitration was lost (0: unspecified)"""
    controller: Controller
    violation: Violation
    location: int
    """data[3]: where the violation was (:data:`LOCATIONS`)"""
    transceiver: int
    """data[4]: :data:`TRANSCEIVER`"""
    counters: tuple[int, int] | None
    """(TX, RX) error counters, where the frame has CAN_ERR_CNT"""

    @property
    def state(self) -> Controller | None:
        """The error state the controller reports it entered, or None (no state bits)."""
        bits = self.controller & STATE_BITS if self.classes & ErrorClass.CONTROLLER else 0
        return Controller(bits) if bits else None

    def describe(self) -> str:
        """One line, e.g. ``protocol violation (bit stuffing, on transmission; data
        section); bus error; TX errors 128, RX errors 0``."""
        parts = []
        c = self.classes
        if c & ErrorClass.TX_TIMEOUT:
            parts.append("TX timeout")
        if c & ErrorClass.LOST_ARBITRATION:
            parts.append(f"lost arbitration (bit {self.arbitration_bit or '?'})")
        if c & ErrorClass.CONTROLLER:
            parts.append("controller " + (", ".join(
                name for bit, name in CONTROLLER_STATUS.items() if self.controller & bit)
                or "problem (unspecified)"))
        if c & ErrorClass.PROTOCOL:
            kinds = ", ".join(VIOLATIONS[v] for v in VIOLATIONS if self.violation & v)
            where = LOCATIONS.get(self.location, f"location 0x{self.location:02X}") \
                if self.location else "location unspecified"
            parts.append(f"protocol violation ({kinds or 'unspecified'}; {where})")
        if c & ErrorClass.TRANSCEIVER:
            parts.append("transceiver " + TRANSCEIVER.get(
                self.transceiver, f"status 0x{self.transceiver:02X}"))
        parts += [name for flag, name in ((ErrorClass.NO_ACK, "no ACK"),
                                          (ErrorClass.BUS_OFF, "bus off"),
                                          (ErrorClass.BUS_ERROR, "bus error"),
                                          (ErrorClass.RESTARTED, "controller restarted"))
                  if c & flag]
        if self.counters is not None:
            parts.append(f"TX errors {self.counters[0]}, RX errors {self.counters[1]}")
        return "; ".join(parts) or "no class"


def decode(can_id: int, data: bytes) -> ErrorFrame:
    """The error frame with CAN ID ``can_id`` (CAN_ERR_FLAG may be set or not) and ``data``."""
    d = bytes(data[:8]).ljust(8, b"\0")
    classes = ErrorClass(can_id & CAN_ERR_MASK)
    return ErrorFrame(classes, d[0], Controller(d[1]), Violation(d[2]), d[3], d[4],
                      (d[6], d[7]) if classes & ErrorClass.COUNTERS else None)


BUS_ERRORS = ErrorClass.PROTOCOL | ErrorClass.BUS_ERROR | ErrorClass.NO_ACK
"""The classes that count as one bus error (a frame with several counts once)."""


@dataclass(slots=True)
class ErrorCounts:
    """Error frames by class, and CONTROLLER frames by what they report; plain ints (the
    notifier thread counts, others only read)."""

    tx_timeout: int = 0
    lost_arbitration: int = 0
    controller: int = 0
    rx_overflow: int = 0
    """received frames lost in the controller"""
    tx_overflow: int = 0
    warning: int = 0
    """reports of an error counter at the warning level (96)"""
    error_passive: int = 0
    """reports of error-passive (a counter at 128 or more)"""
    error_active: int = 0
    """reports of the return to error-active"""
    protocol: int = 0
    transceiver: int = 0
    no_ack: int = 0
    bus_off: int = 0
    bus_error: int = 0
    restarted: int = 0

    def count(self, frame: ErrorFrame) -> None:
        """Count ``frame`` under each of its classes (and CONTROLLER details)."""
        for flag, name in _CLASS_COUNTS:
            if frame.classes & flag:
                setattr(self, name, getattr(self, name) + 1)
        if frame.classes & ErrorClass.CONTROLLER:
            c = frame.controller
            self.rx_overflow += bool(c & Controller.RX_OVERFLOW)
            self.tx_overflow += bool(c & Controller.TX_OVERFLOW)
            self.warning += bool(c & (Controller.RX_WARNING | Controller.TX_WARNING))
            self.error_passive += bool(c & PASSIVE)
            self.error_active += bool(c & Controller.ACTIVE)

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return dataclasses.asdict(self)


_CLASS_COUNTS = ((ErrorClass.TX_TIMEOUT, "tx_timeout"),
                 (ErrorClass.LOST_ARBITRATION, "lost_arbitration"),
                 (ErrorClass.CONTROLLER, "controller"), (ErrorClass.PROTOCOL, "protocol"),
                 (ErrorClass.TRANSCEIVER, "transceiver"), (ErrorClass.NO_ACK, "no_ack"),
                 (ErrorClass.BUS_OFF, "bus_off"), (ErrorClass.BUS_ERROR, "bus_error"),
                 (ErrorClass.RESTARTED, "restarted"))


class Burst:
    """Events at a rate that faults: more than ``limit`` within ``window`` s."""

    def __init__(self, limit: int, window: float) -> None:
        self.limit = limit
        self.window = window
        self._times: collections.deque[float] = collections.deque(maxlen=limit + 1)
        self._over = False
        self.over_at = -math.inf
        """Time (s) of the last event past the limit."""

    def add(self, t: float) -> bool:
        """One event at ``t`` (s, never before the previous one); True when it takes the
        rate past the limit (once a run: again only after an event within the limit, or
        after a window without events past it; with limit 0 every event is past it)."""
        times = self._times
        times.append(t)
        over = len(times) > self.limit and t - times[0] <= self.window
        tripped = over and (not self._over or t - self.over_at > self.window)
        if over:
            self.over_at = t
        self._over = over
        return tripped

    def span(self) -> float:
        """s from the oldest to the newest of the last ``limit`` + 1 events."""
        return self._times[-1] - self._times[0] if self._times else 0.0


LOG_INTERVAL = 10.0
"""s: at most one episode of a kind is logged this often (a flapping bus); the episodes in
between are summed into the next line."""


class Episode:
    """A run of one kind of error, for the log: a WARNING when it starts, a summary when it
    ends, never a line per error. At most one run per :data:`LOG_INTERVAL` s is logged (its
    start and its end); the others are summed into the next logged start. Times are in s
    of any clock the caller keeps to (only the log depends on them)."""

    def __init__(self, what: str, unit: str = "error frames") -> None:
        self.what = what
        self.unit = unit
        """What is counted, for the summary."""
        self.open = False
        self.count = 0
        """Errors in the current (or last) run."""
        self.last = -math.inf
        """Time of the newest error."""
        self._started = 0.0
        self._logged = False
        self._logged_at = -math.inf
        self._unlogged = [0, 0]  # runs, errors not logged since the last line

    def event(self, t: float, detail: str) -> None:
        """One error at ``t``: counted; a new run is logged with ``detail``."""
        self.last = t
        if not self.open:
            self.open, self.count, self._started = True, 0, t
            self._logged = t - self._logged_at >= LOG_INTERVAL
            if self._logged:
                runs, errors = self._unlogged
                also = (f" ({runs} more runs, {errors} errors, not logged since the last "
                        "line)") if runs else ""
                logger.warning("%s: %s%s; counting, a summary when it ends", self.what,
                               detail, also)
                self._logged_at, self._unlogged = t, [0, 0]
        self.count += 1

    def end(self, t: float) -> None:
        """The run is over at ``t`` (its newest error's time when it ended by going quiet):
        its summary, if its start was logged."""
        if not self.open:
            return
        self.open = False
        if self._logged:
            logger.warning("%s ended after %.3g s: %d %s", self.what,
                           max(0.0, t - self._started), self.count, self.unit)
        else:
            self._unlogged[0] += 1
            self._unlogged[1] += self.count


@dataclass(frozen=True, slots=True)
class ErrorLimits:
    """The rates of error frames that fault the backend (``SocketCanOptions``' fields)."""

    bus_errors: int = 20
    """more than this many bus errors (protocol violation, bus error, no ACK) ... (the
    defaults are ``SocketCanOptions``')"""
    tx_timeouts: int = 0
    """... or TX timeouts ..."""
    window: float = 1.0
    """... within this many s"""


class BusErrors:
    """One bus's error frames: counted by class, the controller's error state (error-
    passive, bus-off), the episodes logged, the rates that fault. Notifier thread only;
    any thread may read the counts, ``bus_off``, ``error_passive``, ``counters`` and
    :meth:`refusal`."""

    def __init__(self, channel: str, limits: ErrorLimits | None = None) -> None:
        self.channel = channel
        self.counts = ErrorCounts()
        self.bus_off = False
        self.error_passive = False
        self.counters: tuple[int, int] | None = None
        """(TX, RX) error counters of the last frame that reported them."""
        self.limits = limits or ErrorLimits()
        self._bus = Burst(self.limits.bus_errors, self.limits.window)
        self._tx = Burst(self.limits.tx_timeouts, self.limits.window)
        self._bus_log = Episode(f"CAN bus errors on {channel}")
        self._tx_log = Episode(f"CAN TX timeouts on {channel}")
        self._overflow_log = Episode(f"CAN controller RX overflow on {channel} (received "
                                     "frames were lost)")
        self._trx_log = Episode(f"CAN transceiver errors on {channel}")
        self._passive_log = Episode(f"CAN controller error-passive on {channel}")
        self._off_log = Episode(f"CAN controller bus-off on {channel}")
        self._quiet = (self._bus_log, self._tx_log, self._overflow_log, self._trx_log)
        self.quiet_after = math.inf
        """Kernel stamp past which an open episode has been quiet for the window (then
        :meth:`tick` ends it)."""

    def frame(self, can_id: int, data: bytes, stamp: float, t: float) -> str | None:
        """One error frame, received at kernel stamp ``stamp`` (s, wall clock: the log) and
        monotonic ``t`` (s: the rates). Returns the cause of the fault it makes, if any."""
        f = decode(can_id, data)
        self.counts.count(f)
        if f.counters is not None:
            self.counters = f.counters
        self._state(f, stamp)
        cause = self._rates(f, stamp, t)
        self._requiet()
        if f.classes & ErrorClass.BUS_OFF:
            self.bus_off = True
            self._off_log.event(stamp, f.describe())
            return "bus off"
        if f.classes & ErrorClass.RESTARTED:
            self.restarted(stamp)
        return cause

    def restarted(self, stamp: float) -> None:
        """The controller restarted at kernel stamp ``stamp`` (s): a RESTARTED frame, or
        the interface up again after going down (which sends none): error-active, not
        bus-off."""
        self.bus_off = self.error_passive = False
        self._off_log.end(stamp)
        self._passive_log.end(stamp)

    def _state(self, f: ErrorFrame, stamp: float) -> None:
        """The controller's error state from a CONTROLLER frame's state bits."""
        state = f.state
        if state is None:
            return
        self.error_passive = bool(state & PASSIVE)
        if self.error_passive:
            self._passive_log.event(stamp, f.describe())
        else:
            self._passive_log.end(stamp)

    def _rates(self, f: ErrorFrame, stamp: float, t: float) -> str | None:
        """The episodes of the frame's classes; the cause of a rate past its limit."""
        cause = None
        if f.classes & ErrorClass.CONTROLLER and f.controller & Controller.RX_OVERFLOW:
            self._overflow_log.event(stamp, f.describe())
        if f.classes & ErrorClass.TRANSCEIVER:
            self._trx_log.event(stamp, f.describe())
        if f.classes & ErrorClass.TX_TIMEOUT:
            self._tx_log.event(stamp, f.describe())
            if self._tx.add(t):
                cause = self._cause("TX timeouts", self._tx, "tx_timeout_limit", f)
        if f.classes & BUS_ERRORS:
            self._bus_log.event(stamp, f.describe())
            if self._bus.add(t):
                cause = self._cause("bus errors", self._bus, "bus_error_limit", f)
        return cause

    def _cause(self, what: str, burst: Burst, option: str, f: ErrorFrame) -> str:
        return (f"CAN {what} on {self.channel}: {burst.limit + 1} within "
                f"{burst.span() * 1e3:.0f} ms (more than socketcan.{option} = {burst.limit} "
                f"within socketcan.error_window = {burst.window:g} s); last: {f.describe()}")

    def tick(self, stamp: float) -> None:
        """Any frame received at ``stamp``: the episodes quiet for the window end."""
        for e in self._quiet:
            if e.open and stamp - e.last > self.limits.window:
                e.end(e.last)
        self._requiet()

    def _requiet(self) -> None:
        self.quiet_after = min((e.last + self.limits.window for e in self._quiet if e.open),
                               default=math.inf)

    def refusal(self, now: float) -> str | None:
        """Why a fault reset must wait at monotonic ``now`` (s): bus-off, or a rate past its
        limit less than the window ago; None when it need not."""
        if self.bus_off:
            return f"{self.channel} is bus-off"
        for what, burst in (("bus errors", self._bus), ("TX timeouts", self._tx)):
            ago = now - burst.over_at
            if ago < burst.window:
                return (f"CAN {what} on {self.channel} past their limit {ago:.2f} s ago "
                        f"(none past it for {burst.window:g} s needed)")
        return None
