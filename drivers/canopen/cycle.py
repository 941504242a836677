"""The bus cycle: RPDOs, SYNC, the master's heartbeat, TPDO collection, and the background
clock that keeps the cycle running (with stall detection) when the control thread does not.

One cycle: every node's RPDO (its current RPDO values), SYNC, the master's heartbeat (the
only place it is produced: when the process stops cycling, the drives' consumers time out),
then the TPDOs of that SYNC collected until ``tpdo_deadline``, every TPDO received since
the last cycle decoded, then the owner's supervision. Thread rules: see
:mod:`drivers.canopen.backend`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np
import numpy.typing as npt

from drivers.base import DriverError, FaultEvent, FaultKind, JointStatus
from drivers.canopen import cia402
from drivers.canopen.cia402 import State
from drivers.canopen.heartbeat import HEARTBEAT_BASE, NMT_OPERATIONAL
from drivers.canopen.network import SYNC_ID, CanNetwork, transmit_queue_full
from drivers.canopen.node import DriveNode, NodeError
from drivers.canopen.options import SocketCanOptions
from drivers.canopen.pdo import Received, TpdoCollector
from drivers.canopen.profiles import MODE_INTERPOLATED_POSITION

logger = logging.getLogger(__name__)

STALL = frozenset((FaultKind.STALL,))

FIRST_READ_GRACE = 5.0
"""s the control loop may take after activation before its first read() (the daemon's
set-up in between, mlockall among it, took 6 cycles once); a loop that never reads is then
a stall (the background clock would keep the drives enabled for ever)."""


@dataclass
class Counters:
    """Cycle and bus statistics (for diagnostics and tests)."""

    cycles: int = 0
    background_cycles: int = 0
    late_tpdo: int = 0
    malformed: int = 0
    send_errors: int = 0
    """failed sends in all (``tx_queue_full`` among them)"""
    tx_queue_full: int = 0
    """sends refused on a full transmit queue (ENOBUFS)"""
    emcy: int = 0


class CycleOwner(Protocol):
    """What the cycle asks of the driver that owns it."""

    def loop_supervised(self) -> bool:
        """Whether a background cycle counts as a stall of the control loop."""

    def supervise_cycle(self) -> None:
        """Examine the cycle's frames (called in the cycle, under its lock)."""

    def check_silence(self) -> None:
        """Heartbeat-loss check between cycles (the clock's thread)."""

    def detected(self, event: FaultEvent) -> None:
        """A fault the cycle saw (stall, send errors)."""

    def event_time(self) -> float:
        """The driver's clock (s) for a FaultEvent."""


class BusCycle:
    """The cycle of ``nodes`` on the bus for ``owner``; see the module docstring."""

    def __init__(self, nodes: Sequence[DriveNode], options: SocketCanOptions,
                 owner: CycleOwner) -> None:
        self.nodes = tuple(nodes)
        self.options = options
        self.owner = owner
        self.period = options.sync_period
        self.net: CanNetwork | None = None
        self.counters = Counters()
        self.collector = TpdoCollector(
            [n.tpdo1_id for n in nodes] + [n.tpdo2_id for n in nodes])
        self._sizes = {n.tpdo1_id: n.tpdo1.size for n in nodes} | {
            n.tpdo2_id: n.tpdo2.size for n in nodes}
        self._decoded: dict[int, Received] = {}  # per COB-ID: the frame decoded last
        self._heartbeat = (HEARTBEAT_BASE + options.master_node_id, bytes((NMT_OPERATIONAL,)))
        self.lock = threading.RLock()
        """Held for a cycle and for every change of the nodes' RPDO values."""
        self.done = threading.Condition(threading.Lock())
        """Notified after every cycle."""
        self.stop_latch = threading.Event()
        """Set: every RPDO carries the quick stop."""
        self.received_once = np.zeros(len(nodes), dtype=bool)
        self.fresh = np.zeros(len(nodes), dtype=bool)
        self.statuswords: dict[int, int] = {}
        """Per node ID, the statusword decoded in the last cycle."""
        self.walking = False
        self.on_cycle: Callable[[], None] | None = None
        """Test hook called after every cycle (in the cycle's thread)."""
        self.side_channel: Callable[[CanNetwork, float], None] | None = None
        """Called at the end of every cycle, under the lock, with the bus and the SYNC's
        monotonic time: the diagnostics channel's one exchange in the slack (it sends one
        frame at most and never waits)."""
        self._last_sync = 0.0
        self._last_foreground = 0.0
        self._consecutive_send_errors = 0
        self._stalled = 0
        self._loop_reading = False
        self._unread = 0  # background cycles since activation before the loop's first read
        self._clock: threading.Thread | None = None
        self._clock_stop = threading.Event()

    # -- notifier thread ---------------------------------------------------------------
    def on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier-thread callback: store a TPDO of the expected size."""
        if len(data) != self._sizes[can_id]:
            self.counters.malformed += 1
            return
        self.collector.on_frame(can_id, data, timestamp)

    # -- the cycle ---------------------------------------------------------------------
    def loop_started(self) -> None:
        """The stall count starts with the control loop's next read(), which must come
        within :data:`FIRST_READ_GRACE` s."""
        self._stalled = 0
        self._unread = 0
        self._loop_reading = False

    def took_over_recently(self) -> bool:
        """True when the background clock ran the last cycle less than half a period ago
        (the control loop was late): the caller gets that cycle's feedback at once, and the
        next cycle keeps the bus's period. Waiting instead would make the loop late again."""
        with self.lock:
            now = time.monotonic()
            background_last = self._last_sync > self._last_foreground + 0.1 * self.period
            if not background_last or now - self._last_sync >= 0.5 * self.period:
                return False
            self._mark_foreground(now)
            return True

    def _mark_foreground(self, now: float) -> None:
        self._last_foreground = now
        self._stalled = 0
        self._loop_reading = True

    def run(self, foreground: bool) -> None:
        """One bus cycle (see the module docstring)."""
        net = self.net
        if net is None:
            raise DriverError("bus not open")
        with self.lock:
            if foreground:
                early = self._last_sync + 0.5 * self.period - time.monotonic()
                if early > 0:  # called again too soon (a tight loop): SYNCs stay at least
                    time.sleep(early)  # half a period apart; a late loop is not delayed
                self._mark_foreground(time.monotonic())
            else:
                self._background()
            if self.stop_latch.is_set():
                for node in self.nodes:
                    node.hold(cia402.CW_QUICK_STOP)
            for node in self.nodes:
                self._send(net, node.rpdo_id, node.rpdo_payload())
            cycle = self.collector.begin()
            self._send(net, SYNC_ID, b"")
            self._last_sync = time.monotonic()
            self._send(net, *self._heartbeat)
            if not self.collector.wait(self._last_sync + self.options.tpdo_deadline
                                       - time.monotonic()):
                self.counters.late_tpdo += 1
            self._collect(cycle)
            self.counters.cycles += 1
            self.owner.supervise_cycle()
            if self.side_channel is not None:
                self.side_channel(net, self._last_sync)
        with self.done:
            self.done.notify_all()
        if self.on_cycle is not None:
            self.on_cycle()

    def _background(self) -> None:
        """A cycle the control loop did not run: while it is supervised (ACTIVE, reading,
        not walking), a stall; more than ``stall_cycles`` in a row fault."""
        self.counters.background_cycles += 1
        if not self.owner.loop_supervised() or self.walking:
            return
        if not self._loop_reading:
            self._unread += 1
            if self._unread * self.period > FIRST_READ_GRACE:
                self.owner.detected(FaultEvent(
                    "", f"control loop stalled: no read() for {self._unread} cycles since "
                    "the activation", 0, self.owner.event_time(), STALL))
            return
        self._stalled += 1
        for node in self.nodes:
            if node.profile.op_mode != MODE_INTERPOLATED_POSITION:
                node.hold(node.controlword)
        if self._stalled > self.options.stall_cycles:
            self.owner.detected(FaultEvent(
                "", f"control loop stalled: no read() for {self._stalled} cycles", 0,
                self.owner.event_time(), STALL))

    def _send(self, net: CanNetwork, can_id: int, data: bytes) -> None:
        """Send one frame. A failure (a full transmit queue, ENOBUFS, among them) is
        counted, its run logged once (``net.send_failures``), and not fatal: the
        ``send_error_limit``-th in a row faults the backend; a frame sent ends the run."""
        try:
            net.send(can_id, data)
        except (can.CanError, OSError) as exc:
            full = transmit_queue_full(exc)
            self.counters.send_errors += 1
            self.counters.tx_queue_full += full
            self._consecutive_send_errors += 1
            last = (f"COB-ID 0x{can_id:03X}: {'transmit queue full (ENOBUFS): ' if full else ''}"
                    f"{exc}")
            net.send_failures.event(time.monotonic(), last)
            if self._consecutive_send_errors == self.options.send_error_limit:
                self.owner.detected(FaultEvent(
                    "", f"{self._consecutive_send_errors} consecutive send errors on "
                    f"{self.options.channel} (last: {last})", 0, self.owner.event_time(),
                    frozenset((FaultKind.SEND,))))
            return
        if net.send_failures.open:
            net.send_failures.end(time.monotonic())
        self._consecutive_send_errors = 0

    def _collect(self, cycle: int) -> None:
        """Decode every TPDO received since the last collection, a late one too (after an
        earlier cycle's deadline: a loaded machine's receiving thread is behind), so that
        the state machine walks see the newest statusword; a node is fresh when both of
        its TPDOs answered this cycle's SYNC, no longer missing once both arrived."""
        fresh = np.zeros(len(self.nodes), dtype=bool)
        statuswords: dict[int, int] = {}
        for i, node in enumerate(self.nodes):
            ok = seen = True
            for codec, cob in ((node.tpdo1, node.tpdo1_id), (node.tpdo2, node.tpdo2_id)):
                rec = self.collector.get(cob)
                if rec is None:
                    ok = seen = False
                    continue
                if rec is not self._decoded.get(cob):
                    self._decoded[cob] = rec
                    try:
                        if node.decode(codec, rec.data):
                            statuswords[node.id] = node.feedback.statusword
                    except ValueError:
                        self.counters.malformed += 1
                        ok = False
                ok = ok and rec.cycle == cycle
            fresh[i] = ok
            self.received_once[i] |= seen
        self.fresh = fresh
        self.statuswords = statuswords

    def status(self) -> npt.NDArray[np.int32]:
        """Every node's JointStatus bits: missing, stale, fault, not enabled (or
        quick-stopped: commands no longer apply)."""
        status = np.zeros(len(self.nodes), dtype=np.int32)
        stopping = self.stop_latch.is_set()
        for i, node in enumerate(self.nodes):
            s = 0
            if not self.received_once[i]:
                s |= JointStatus.MISSING
            elif not self.fresh[i]:
                s |= JointStatus.STALE
            if node.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                s |= JointStatus.FAULT
            if node.state is not State.OPERATION_ENABLED or stopping:
                s |= JointStatus.NOT_ENABLED
            status[i] = s
        return status

    def quick_stop(self) -> bool:
        """Latch the quick stop and send it to every drive at once (applied at the next
        SYNC; the cycles after keep sending it); False when the bus is not open."""
        self.stop_latch.set()
        net = self.net
        if net is None:
            return False
        with self.lock:
            for node in self.nodes:
                node.hold(cia402.CW_QUICK_STOP)
                try:
                    net.send(node.rpdo_id, node.rpdo_payload())
                except (can.CanError, OSError) as exc:
                    logger.error("node %d (%s): quick stop RPDO not sent: %s", node.id,
                                 node.name, exc)
        return True

    def forget(self, nodes: Sequence[DriveNode]) -> None:
        """Forget the TPDOs ``nodes`` sent so far (a rebooted node's: its next ones answer
        its new configuration); until new ones come, each is MISSING."""
        with self.lock:
            for node in nodes:
                self.received_once[self.nodes.index(node)] = False
                for cob in (node.tpdo1_id, node.tpdo2_id):
                    self._decoded.pop(cob, None)
                    self.collector.forget(cob)

    def clear_faults(self) -> None:
        """Lift the quick-stop latch and the send-error count (a fault reset)."""
        self._consecutive_send_errors = 0
        self.stop_latch.clear()

    # -- the background clock ----------------------------------------------------------
    @property
    def running(self) -> bool:
        """The background clock was started and not stopped."""
        return self._clock is not None

    def start_clock(self) -> None:
        """Start the background clock's thread."""
        self._clock_stop.clear()
        self._clock = threading.Thread(target=self._clock_run, name="canopen-sync",
                                       daemon=True)
        self._clock.start()

    def stop_clock(self) -> None:
        """Stop it (and wait for it, unless called from it)."""
        self._clock_stop.set()
        if self._clock is not None and self._clock is not threading.current_thread():
            self._clock.join(timeout=2.0)
        self._clock = None

    def _clock_run(self) -> None:
        """A cycle whenever the control thread has not run one for 1.25 periods (exactly
        one period after the clock's own last cycle); between cycles a heartbeat-loss check
        at least every quarter period."""
        p = self.period
        while not self._clock_stop.is_set():
            now = time.monotonic()
            self.owner.check_silence()
            background_last = self._last_sync > self._last_foreground + 0.1 * p
            due = self._last_sync + (p if background_last else 1.25 * p)
            if now >= due:
                try:
                    self.run(foreground=False)
                except DriverError:
                    return
                except Exception:
                    logger.exception("background cycle failed")
                continue
            self._clock_stop.wait(max(0.0, min(due - now, 0.25 * p)))

    # -- waiting on cycles -------------------------------------------------------------
    def wait_cycles(self, n: int) -> None:
        """Let ``n`` cycles pass (run by the background clock)."""
        target = self.counters.cycles + n
        self.wait(lambda: self.counters.cycles >= target, n * self.period * 3 + 0.5,
                  lambda: f"only {self.counters.cycles} cycles ran")

    def wait(self, cond: Callable[[], bool], timeout: float, why: Callable[[], str]) -> None:
        """Wait (cycle by cycle) until ``cond()``; DriverError with ``why()`` after
        ``timeout`` s, or at once when the clock has stopped."""
        deadline = time.monotonic() + timeout
        while not cond():
            if self._clock is None or not self._clock.is_alive():
                raise DriverError("the bus cycle stopped")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DriverError(f"timeout after {timeout:g} s: {why()}")
            with self.done:
                self.done.wait(min(remaining, self.period * 2))

    def walk(self, target: State, timeout: float, nodes: Sequence[DriveNode] | None = None,
             *, disable: bool = False) -> bool:
        """Walk the drives' state machines to ``target`` through the cycle's controlwords
        (fault reset edges included), holding their setpoints at the measured position.
        False when the quick-stop latch ended the walk (it cannot override the latch).
        ``disable`` (shutdown): a drive in FAULT counts as arrived (power stage off) and
        gets ``target``'s controlword, no reset, and the latch does not end the walk."""
        todo = list(self.nodes if nodes is None else nodes)
        arrived = {target, State.FAULT} if disable else {target}
        self.walking = True

        def step() -> bool:
            if self.stop_latch.is_set() and not disable:
                return True
            done = True
            with self.lock:
                for node in todo:
                    state = target if node.state in arrived else node.state
                    done = done and node.state in arrived
                    cw = cia402.step_towards(state, target, node.profile.enable_bits)
                    if cw & cia402.CW_FAULT_RESET and node.controlword & cia402.CW_FAULT_RESET:
                        cw = cia402.CW_DISABLE_VOLTAGE  # a new rising edge next cycle
                    node.hold(cw)
            return done

        try:
            self.wait(step, timeout, lambda: "; ".join(
                f"node {n.id} ({n.name}) in {n.state.value} (0x6041 statusword "
                f"0x{n.feedback.statusword:04X}), not {target.value}"
                for n in todo if n.state not in arrived))
        except DriverError as exc:
            bad = [n for n in todo if n.state not in arrived]
            if bad and not self.stop_latch.is_set():
                raise NodeError(bad[0].id, bad[0].name, str(exc)) from exc
            raise
        finally:
            self.walking = False
        return disable or not self.stop_latch.is_set()
