"""``SocketCanDriver``: the driver interface over CANopen CiA 402 on SocketCAN.

The canopen library does the start-up (SDO, NMT, PDO mapping); the cycle is driven here:
each ``read()`` sends every node's RPDO (the last ``write()``'s setpoints), then SYNC, then
collects the TPDOs against a deadline and returns the snapshot. When the control thread does
not call ``read()`` (during start-up, while INACTIVE and idle, or when the loop stalls), a
background clock runs the same cycle on its own schedule with holding setpoints, so SYNC
never stops while the bus is up; a stall while ACTIVE faults the backend.

Faults (heartbeat lost, EMCY, a drive in FAULT, persistent send errors, bus-off) latch a
quick stop that goes out at once and in every following cycle, independently of the
lifecycle lock; the lifecycle's FAULT follows from the control thread (or at once when the
lock is free). Malformed and unexpected frames are counted and ignored.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import can
import numpy as np

from drivers.base import (
    BaseGeometry,
    Command,
    DiffDriveOdometry,
    DriveMode,
    Driver,
    DriverError,
    FaultEvent,
    JointCommand,
    JointSpec,
    JointStatus,
    LifecycleState,
    Snapshot,
)
from drivers.canopen import cia402, emcy
from drivers.canopen.cia402 import State
from drivers.canopen.heartbeat import (
    HEARTBEAT_BASE,
    NMT_OPERATIONAL,
    NMT_STATE_NAMES,
    HeartbeatConsumer,
)
from drivers.canopen.network import (
    NMT_PRE_OPERATIONAL,
    NMT_START,
    NMT_STOP,
    CanNetwork,
)
from drivers.canopen.node import DriveNode, NodeError
from drivers.canopen.options import SocketCanOptions
from drivers.canopen.pdo import Received, TpdoCollector

logger = logging.getLogger(__name__)

HEARTBEAT_ERROR = 0x8130
"""Code of a heartbeat-loss FaultEvent (the CiA 301 EMCY code for it)."""
REST_VELOCITY = 1e-3
"""rad/s (m/s): a quick-stopping joint at most this fast is at rest; shutdown disables it."""


@dataclass
class Counters:
    """Cycle and bus statistics (for diagnostics and tests)."""

    cycles: int = 0
    background_cycles: int = 0
    late_tpdo: int = 0
    malformed: int = 0
    send_errors: int = 0
    emcy: int = 0


class SocketCanDriver(Driver):
    """CiA 402 drives on a CAN bus; see the module docstring."""

    INACTIVE_BEHAVIOUR = (
        "every drive is shut down (CiA 402 'ready to switch on'): power stage off, brakes "
        "engaged; SYNC and heartbeats keep running; no command survives leaving ACTIVE. "
        "On activation every drive is enabled holding its measured position for "
        "hold_cycles cycles before commands are taken.")

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry,
                 options: SocketCanOptions) -> None:
        super().__init__(joints, geometry)
        self.options = options
        self.nodes: tuple[DriveNode, ...] = tuple(
            DriveNode(options.joint(j.name), j, options) for j in self.joints)
        self.counters = Counters()
        self._period = options.sync_period
        self._net: CanNetwork | None = None
        self._collector = TpdoCollector(
            [n.tpdo1_id for n in self.nodes] + [n.tpdo2_id for n in self.nodes])
        self._sizes = {n.tpdo1_id: n.tpdo1.size for n in self.nodes}
        self._sizes.update({n.tpdo2_id: n.tpdo2.size for n in self.nodes})
        self._decoded: dict[int, Received] = {}  # per COB-ID: the frame decoded last
        self._by_tpdo = {n.tpdo1_id: n for n in self.nodes} | {n.tpdo2_id: n for n in self.nodes}
        self._hb = HeartbeatConsumer([n.id for n in self.nodes],
                                     options.heartbeat_producer_time
                                     * options.heartbeat_loss_periods)
        self._emcy: collections.deque[emcy.Emcy] = collections.deque(maxlen=256)
        self._pending: collections.deque[FaultEvent] = collections.deque(maxlen=64)
        self._cycle_lock = threading.RLock()
        self._cycle_done = threading.Condition(threading.Lock())
        self._stop_latch = threading.Event()
        self._supervise = False
        self._last_sync = 0.0
        self._last_foreground = 0.0
        self._consecutive_send_errors = 0
        self._stalled = 0
        self._loop_reading = False
        self._clock: threading.Thread | None = None
        self._clock_stop = threading.Event()
        self._received_once = np.zeros(len(self.nodes), dtype=bool)
        self._fresh = np.zeros(len(self.nodes), dtype=bool)
        self._commanded = False
        self._odometry = DiffDriveOdometry(geometry)
        self._t0 = time.monotonic()
        self.startup_time = math.nan
        """s from configure() to INACTIVE (the last start-up)."""
        self.quick_stop_at = math.nan
        """Monotonic time the last quick stop was sent."""
        self.on_cycle: Callable[[], None] | None = None
        """Test hook called after every cycle (in the cycle's thread)."""

    # -- lifecycle hooks ---------------------------------------------------------------
    def _configure(self) -> None:
        """The start-up sequence (see docs/can.md); raises NodeError naming node + object."""
        o = self.options
        t0 = time.monotonic()
        net = CanNetwork(o.channel, o.interface)
        net.connect()
        self._net = net
        try:
            self._startup(net)
        except BaseException:
            self._teardown()
            raise
        logger.info("start-up of %d nodes on %s took %.3f s", len(self.nodes), o.channel,
                    time.monotonic() - t0)
        self.startup_time = time.monotonic() - t0

    def _startup(self, net: CanNetwork) -> None:
        o = self.options
        for node in self.nodes:
            node.attach(net.network)
            net.network.subscribe(HEARTBEAT_BASE + node.id, self._hb.on_frame)
            net.network.subscribe(node.emcy_id, self._on_emcy)
            for cob in (node.tpdo1_id, node.tpdo2_id):
                net.network.subscribe(cob, self._on_tpdo)
        net.monitor.known = frozenset(
            {0x080, 0x700 + o.master_node_id}
            | {c for n in self.nodes for c in (n.tpdo1_id, n.tpdo2_id, n.emcy_id,
                                                n.rpdo_id, 0x580 + n.id, 0x600 + n.id,
                                                HEARTBEAT_BASE + n.id)})
        net.monitor.on_bus_off = lambda: self._detected(FaultEvent("", "bus off", 0,
                                                                   self._now()))
        # 1. every node to pre-operational; 2. per node by SDO, in parallel
        net.nmt(NMT_PRE_OPERATIONAL)
        with ThreadPoolExecutor(max_workers=len(self.nodes),
                                thread_name_prefix="canopen-startup") as pool:
            futures = [pool.submit(self._startup_node, n) for n in self.nodes]
            errors = [f.exception() for f in futures]
        failed = [e for e in errors if e is not None]
        if failed:
            for e in failed[1:]:
                logger.error("start-up: %s", e)
            raise failed[0]
        uncommutated = [n for n, f in zip(self.nodes, futures, strict=True) if f.result()]
        # 3. master heartbeat, NMT start, SYNC
        net.start_master_heartbeat(o.master_node_id, o.master_heartbeat_time)
        for node in self.nodes:
            node.hold(cia402.CW_SHUTDOWN if node.state is not State.FAULT
                      else cia402.CW_DISABLE_VOLTAGE)
        self._hb.arm()
        net.nmt(NMT_START)
        self._start_clock()
        self._wait(lambda: all(self._hb.state(n.id) == NMT_OPERATIONAL for n in self.nodes)
                   and bool(self._received_once.all()), o.state_timeout,
                   lambda: "; ".join(self._describe_not_operational()))
        # 4. LWA4 commutation where it is not done
        self._commutate(uncommutated)
        # 5. every drive shut down (ready to switch on): INACTIVE
        self._walk(State.READY_TO_SWITCH_ON, o.state_timeout)
        self._supervise = True

    def _startup_node(self, node: DriveNode) -> bool:
        """One node's start-up by SDO (before SYNC); True when it is an LWA4 module whose
        commutation search is not done (0x2050 bit 0 read here, before SYNC: SDO answers
        get lost or late among the cycle's frames on a loaded machine)."""
        o = self.options
        node.wait_present(o.boot_timeout)
        node.read_identity()
        node.check_modes()
        node.configure_pdos()
        node.configure_drive(o.master_node_id)
        node.feedback.position = node.from_device(
            node.read(0x6064), node.opts.position_scale, node.opts.zero_offset)
        sw = node.read_statusword()
        node.state = cia402.decode(sw)
        if node.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self._fault_reset_sdo(node, sw)
        return node.profile.lwa4 and not node.commutation_done()

    def _fault_reset_sdo(self, node: DriveNode, statusword: int) -> None:
        """Fault reset by SDO before SYNC: 0x6040 = 0, then bit 7 rising, then poll 0x6041."""
        logger.warning("node %d (%s) came up in FAULT (statusword 0x%04X): resetting",
                       node.id, node.name, statusword)
        deadline = time.monotonic() + self.options.state_timeout
        while True:
            node.write(0x6040, 0, cia402.CW_DISABLE_VOLTAGE)
            node.write(0x6040, 0, cia402.CW_FAULT_RESET)
            sw = node.read_statusword()
            node.state = cia402.decode(sw)
            if node.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                node.write(0x6040, 0, cia402.CW_SHUTDOWN)
                return
            if time.monotonic() > deadline:
                raise node.error(f"still in FAULT after fault reset by SDO (0x6041 statusword "
                                 f"0x{sw:04X})")
            time.sleep(0.02)

    def _commutate(self, todo: list[DriveNode]) -> None:
        """LWA4: enable the uncommutated modules ``todo`` (mode 7, setpoint held, SYNC
        running) until the search sets 0x2050 bit 0 (polled by SDO)."""
        if not todo:
            return
        logger.info("commutation search on nodes %s", [n.id for n in todo])
        self._walk(State.OPERATION_ENABLED, self.options.state_timeout, todo)
        deadline = time.monotonic() + self.options.commutation_timeout
        while todo:
            todo = [n for n in todo if not n.commutation_done()]
            if todo and time.monotonic() > deadline:
                raise todo[0].error(
                    f"commutation search not done after {self.options.commutation_timeout:g} s"
                    f" (0x2050 extended status bit 0 clear)")
            self._check_pending()
            time.sleep(self._period * 2.5)

    def _activate(self) -> None:
        self._check_pending()
        for node in self.nodes:
            node.hold(node.controlword)
        self._commanded = False
        self._walk(State.OPERATION_ENABLED, self.options.state_timeout)
        self._wait_cycles(self.options.hold_cycles)
        self._stalled = 0
        self._loop_reading = False  # the stall count starts with the loop's first read()

    def _deactivate(self) -> None:
        self._commanded = False
        self._walk(State.READY_TO_SWITCH_ON, self.options.state_timeout)

    def _on_fault(self, event: FaultEvent) -> None:
        self._supervise = False
        self._commanded = False
        self._quick_stop_now()

    def _reset_fault(self) -> None:
        lost = self._lost()
        if lost:
            raise DriverError("cannot reset: heartbeat still lost from " + ", ".join(
                f"node {n} ({self._node(n).name}, {age * 1e3:.0f} ms)" for n, age in lost))
        bad = [n for n in self.nodes if self._hb.state(n.id) != NMT_OPERATIONAL]
        if bad:
            raise DriverError("cannot reset: " + "; ".join(self._describe_not_operational()))
        if self.options.interface != "virtual" and self._net is not None and \
                self._net.monitor.bus_off:
            raise DriverError(f"cannot reset: {self.options.channel} is bus-off")
        self._emcy.clear()
        self._pending.clear()
        self._consecutive_send_errors = 0
        self._stop_latch.clear()
        self._walk(State.READY_TO_SWITCH_ON, self.options.state_timeout)
        self._check_pending()
        self._supervise = True

    def _shutdown(self) -> None:
        try:
            if self._net is not None and self._clock is not None:
                self._disable()
        finally:
            self._teardown()

    def _disable(self) -> None:
        """Shutdown's one path to disabled drives, whatever the state: motion ends first (a
        jerk-limited ramp when ACTIVE, or the latched quick stop runs until the joints rest),
        then disable operation and shut down (as deactivate), then disable voltage (switch
        on disabled: power stage off, brakes engaged). A drive in FAULT has its power stage
        off already: it gets the disabling controlword and keeps its fault for the next
        start-up to report and reset. What fails is logged; the bus closes after."""
        o = self.options
        try:
            if self.state is LifecycleState.ACTIVE and not self._stop_latch.is_set():
                self._controlled_stop()
                self._walk(State.READY_TO_SWITCH_ON, o.state_timeout)
            self._supervise = False
            if self._stop_latch.is_set():
                self._finish_quick_stop()
            self._walk(State.SWITCH_ON_DISABLED, o.state_timeout, disable=True)
            self._wait_cycles(1)  # disable voltage on the bus before NMT stop, drives there or not
        except DriverError as exc:
            logger.error("shutdown: %s", exc)

    def _finish_quick_stop(self) -> None:
        """Let the latched quick stop bring every joint to rest (at most ``stop_timeout``),
        then lift the latch so that the disabling controlwords go out."""
        def resting() -> bool:
            return all(n.state is not State.QUICK_STOP_ACTIVE
                       or abs(n.feedback.velocity) <= REST_VELOCITY for n in self.nodes)

        try:
            self._wait(resting, self.options.stop_timeout, lambda: "; ".join(
                f"node {n.id} ({n.name}) quick-stopping at {n.feedback.velocity:.3g}"
                for n in self.nodes if n.state is State.QUICK_STOP_ACTIVE))
        except DriverError as exc:
            logger.warning("shutdown: quick stop not finished, disabling anyway: %s", exc)
        self._stop_latch.clear()

    def _teardown(self) -> None:
        self._stop_clock()
        net, self._net = self._net, None
        if net is not None:
            try:
                net.nmt(NMT_STOP)
            except (can.CanError, OSError) as exc:
                logger.warning("NMT stop failed: %s", exc)
            net.close()

    # -- the cycle ---------------------------------------------------------------------
    def _read(self) -> Snapshot:
        if not self._took_over_recently():
            self._cycle(foreground=True)
        self._check_pending()
        return self._snapshot()

    def _took_over_recently(self) -> bool:
        """True when the background clock ran the last cycle less than half a period ago
        (the control loop was late): the caller gets that cycle's feedback at once, and the
        next cycle keeps the bus's period. Waiting instead would make the loop late again."""
        with self._cycle_lock:
            now = time.monotonic()
            background_last = self._last_sync > self._last_foreground + 0.1 * self._period
            if not background_last or now - self._last_sync >= 0.5 * self._period:
                return False
            self._last_foreground = now
            self._stalled = 0
            self._loop_reading = True
            return True

    def _write(self, command: Command) -> None:
        if self._stop_latch.is_set():
            return
        with self._cycle_lock:
            for node in self.nodes:
                node.set_command(cia402.CW_ENABLE_OPERATION | node.profile.enable_bits,
                                 command[node.name])
            self._commanded = True

    def _cycle(self, foreground: bool) -> None:
        """RPDOs, SYNC, TPDOs against the deadline, fault checks: one bus cycle."""
        net = self._net
        if net is None:
            raise DriverError("bus not open")
        with self._cycle_lock:
            now = time.monotonic()
            if foreground:
                early = self._last_sync + 0.5 * self._period - now
                if early > 0:  # called again too soon (a tight loop): SYNCs stay at least
                    time.sleep(early)  # half a period apart; a late loop is not delayed
                self._last_foreground = time.monotonic()
                self._stalled = 0
                self._loop_reading = True
            else:
                self.counters.background_cycles += 1
                if self.state is LifecycleState.ACTIVE and self._supervise and \
                        self._loop_reading and not self._walking:  # a walk: the loop's own
                    self._stalled += 1
                    for node in self.nodes:
                        if node.profile.op_mode != 7:
                            node.hold(node.controlword)
                    if self._stalled > self.options.stall_cycles:
                        self._detected(FaultEvent(
                            "", f"control loop stalled: no read() for {self._stalled} cycles",
                            0, self._now()))
            if self._stop_latch.is_set():
                for node in self.nodes:
                    node.hold(cia402.CW_QUICK_STOP)
            for node in self.nodes:
                self._send(net, node.rpdo_id, node.rpdo_payload())
            cycle = self._collector.begin()
            self._send(net, 0x080, b"")
            self._last_sync = time.monotonic()
            complete = self._collector.wait(self._last_sync + self.options.tpdo_deadline
                                            - time.monotonic())
            if not complete:
                self.counters.late_tpdo += 1
            self._collect(cycle)
            self.counters.cycles += 1
            if self._supervise:
                self._supervise_cycle()
        with self._cycle_done:
            self._cycle_done.notify_all()
        if self.on_cycle is not None:
            self.on_cycle()

    def _send(self, net: CanNetwork, can_id: int, data: bytes) -> None:
        try:
            if can_id == 0x080:
                net.send_sync()
            else:
                net.send(can_id, data)
            self._consecutive_send_errors = 0
        except (can.CanError, OSError) as exc:
            self.counters.send_errors += 1
            self._consecutive_send_errors += 1
            if self._consecutive_send_errors == self.options.send_error_limit:
                self._detected(FaultEvent("", f"{self._consecutive_send_errors} consecutive "
                                          f"send errors on {self.options.channel} (last: "
                                          f"COB-ID 0x{can_id:03X}: {exc})", 0, self._now()))

    def _collect(self, cycle: int) -> None:
        """Decode every TPDO received since the last collection, a late one too (after an
        earlier cycle's deadline: a loaded machine's receiving thread is behind), so that
        the state machine walks see the newest statusword; a node is fresh when both of
        its TPDOs answered this cycle's SYNC, no longer missing once both arrived."""
        fresh = np.zeros(len(self.nodes), dtype=bool)
        for i, node in enumerate(self.nodes):
            ok = seen = True
            for codec, cob in ((node.tpdo1, node.tpdo1_id), (node.tpdo2, node.tpdo2_id)):
                rec = self._collector.get(cob)
                if rec is None:
                    ok = seen = False
                    continue
                if rec is not self._decoded.get(cob):
                    self._decoded[cob] = rec
                    try:
                        node.decode(codec, rec.data)
                    except ValueError:
                        self.counters.malformed += 1
                        ok = False
                ok = ok and rec.cycle == cycle
            fresh[i] = ok
            self._received_once[i] |= seen
        self._fresh = fresh

    def _supervise_cycle(self) -> None:
        now = self._now()
        for node_id, age in self._lost():
            self._detected(self._heartbeat_event(node_id, age))
            return
        for node in self.nodes:
            state = self._hb.state(node.id)
            if state is not None and state != NMT_OPERATIONAL:
                self._detected(FaultEvent(node.name, f"node {node.id}: left NMT operational "
                                          f"(now {NMT_STATE_NAMES.get(state, hex(state))})",
                                          state, now))
                return
        while self._emcy:
            e = self._emcy.popleft()
            if e.is_fault:
                self._detected(FaultEvent(self._node(e.node_id).name, e.describe(), e.code,
                                          now))
                return
            logger.warning("%s", e.describe())
        for node in self.nodes:
            if node.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self._detected(FaultEvent(node.name, f"node {node.id}: drive reports FAULT "
                                          f"(0x6041 statusword 0x{node.feedback.statusword:04X})",
                                          node.feedback.statusword, now))
                return

    def _lost(self) -> list[tuple[int, float]]:
        """Nodes whose heartbeat is lost. When frames still wait in the socket, the
        receiving thread is behind (a loaded machine), not the bus silent: silence is then
        measured up to the newest frame processed only."""
        net = self._net
        if net is None:
            return self._hb.lost()
        latest = net.monitor.latest
        lost = self._hb.lost(latest=latest)
        if lost and net.backlog():
            return self._hb.lost(now=latest, latest=latest)
        return lost

    def _heartbeat_event(self, node_id: int, age: float) -> FaultEvent:
        return FaultEvent(self._node(node_id).name, f"node {node_id}: heartbeat lost (none "
                          f"for {age * 1e3:.0f} ms)", HEARTBEAT_ERROR, self._now())

    def _detected(self, event: FaultEvent) -> None:
        """A fault seen on the bus: quick-stop every drive now, then latch the event."""
        if self._stop_latch.is_set():
            return
        self._supervise = False
        self._quick_stop_now()
        self._pending.append(event)
        if self._lock.acquire(blocking=False):
            try:
                self.fault(event)
                self._pending.clear()
            finally:
                self._lock.release()

    def _quick_stop_now(self) -> None:
        """Latch the quick stop and send it to every drive at once (applied at the next
        SYNC; the cycles after keep sending it)."""
        self._stop_latch.set()
        net = self._net
        if net is None:
            return
        with self._cycle_lock:
            self.quick_stop_at = time.monotonic()
            for node in self.nodes:
                node.hold(cia402.CW_QUICK_STOP)
                try:
                    net.send(node.rpdo_id, node.rpdo_payload())
                except (can.CanError, OSError) as exc:
                    logger.error("node %d (%s): quick stop RPDO not sent: %s", node.id,
                                 node.name, exc)

    def _check_pending(self) -> None:
        """In the control thread: turn a fault seen by the bus into the lifecycle's FAULT
        (or, during a start-up step, into an error)."""
        if not self._pending:
            return
        event = self._pending[0]
        if self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            self._pending.clear()
            self.fault(event)
        elif self.state is LifecycleState.UNCONFIGURED or self._walking:
            raise DriverError(f"{event.cause} (joint {event.joint or '-'}, code "
                              f"0x{event.code:X})")

    _walking = False

    # -- notifier-thread callbacks (store only) ------------------------------------------
    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != self._sizes[can_id]:
            self.counters.malformed += 1
            return
        self._collector.on_frame(can_id, data, timestamp)

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        try:
            self._emcy.append(emcy.decode(can_id - 0x80, bytes(data), time.monotonic()))
            self.counters.emcy += 1
        except ValueError:
            self.counters.malformed += 1

    # -- helpers -------------------------------------------------------------------------
    def _start_clock(self) -> None:
        self._clock_stop.clear()
        self._clock = threading.Thread(target=self._clock_run, name="canopen-sync",
                                       daemon=True)
        self._clock.start()

    def _stop_clock(self) -> None:
        self._clock_stop.set()
        if self._clock is not None and self._clock is not threading.current_thread():
            self._clock.join(timeout=2.0)
        self._clock = None

    def _clock_run(self) -> None:
        """Background clock: a cycle whenever the control thread has not run one for
        1.25 periods (exactly one period after its own last cycle)."""
        p = self._period
        while not self._clock_stop.is_set():
            now = time.monotonic()
            if self._supervise:  # heartbeat loss at 5 ms granularity, not per cycle
                for node_id, age in self._lost():
                    self._detected(self._heartbeat_event(node_id, age))
                    break
            background_last = self._last_sync > self._last_foreground + 0.1 * p
            due = self._last_sync + (p if background_last else 1.25 * p)
            if now >= due:
                try:
                    self._cycle(foreground=False)
                except DriverError:
                    return
                except Exception:
                    logger.exception("background cycle failed")
                continue
            self._clock_stop.wait(max(0.0, min(due - now, 0.25 * p)))

    def _wait_cycles(self, n: int) -> None:
        """Let ``n`` cycles pass (run by the background clock)."""
        target = self.counters.cycles + n
        self._wait(lambda: self.counters.cycles >= target, n * self._period * 3 + 0.5,
                   lambda: f"only {self.counters.cycles} cycles ran")

    def _wait(self, cond: Callable[[], bool], timeout: float,
              why: Callable[[], str]) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if self._clock is None or not self._clock.is_alive():
                raise DriverError("the bus cycle stopped")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DriverError(f"timeout after {timeout:g} s: {why()}")
            with self._cycle_done:
                self._cycle_done.wait(min(remaining, self._period * 2))

    def _walk(self, target: State, timeout: float,
              nodes: Sequence[DriveNode] | None = None, *, disable: bool = False) -> None:
        """Walk the drives' state machines to ``target`` through the cycle's controlwords
        (fault reset edges included), holding their setpoints at the measured position.

        A fault seen on the bus during the walk latches the quick stop, which the walk
        cannot override: it ends at once with the lifecycle in FAULT (or, starting up or
        resetting, with the fault's DriverError). ``disable`` (shutdown): a drive in FAULT
        counts as arrived (power stage off) and gets ``target``'s controlword, no reset."""
        nodes = list(self.nodes if nodes is None else nodes)
        arrived = {target, State.FAULT} if disable else {target}
        self._walking = True

        def step() -> bool:
            if self._stop_latch.is_set() and not disable:
                return True
            done = True
            with self._cycle_lock:
                for node in nodes:
                    if node.state in arrived:
                        cw = cia402.step_towards(target, target, node.profile.enable_bits)
                    else:
                        done = False
                        cw = cia402.step_towards(node.state, target, node.profile.enable_bits)
                        if cw & cia402.CW_FAULT_RESET and node.controlword & 0x80:
                            cw = cia402.CW_DISABLE_VOLTAGE  # a new rising edge next cycle
                    node.hold(cw)
            return done

        try:
            self._wait(step, timeout, lambda: "; ".join(
                f"node {n.id} ({n.name}) in {n.state.value} (0x6041 statusword "
                f"0x{n.feedback.statusword:04X}), not {target.value}"
                for n in nodes if n.state not in arrived))
            if self._stop_latch.is_set() and not disable:
                self._interrupted(target)
        except DriverError as exc:
            bad = [n for n in nodes if n.state not in arrived]
            if bad and not self._stop_latch.is_set():
                raise NodeError(bad[0].id, bad[0].name, str(exc)) from exc
            raise
        finally:
            self._walking = False

    def _interrupted(self, target: State) -> None:
        """A walk to ``target`` met the quick-stop latch: the fault behind it moves the
        lifecycle from INACTIVE or ACTIVE to FAULT; otherwise (starting up, resetting)
        the walk fails with the fault's DriverError."""
        before = self.state
        self._check_pending()
        if before is LifecycleState.FAULT or self.state is not LifecycleState.FAULT:
            raise DriverError(f"walk to {target.value} stopped by a quick stop")

    def _controlled_stop(self) -> None:
        """Jerk-limited ramp of every joint to rest, then hold (shutdown while ACTIVE)."""
        o = self.options
        dt = self._period
        v = np.array([n.feedback.velocity if math.isfinite(n.feedback.velocity) else 0.0
                      for n in self.nodes])
        for i, n in enumerate(self.nodes):
            if n.profile.op_mode == 9:
                v[i] = n.last_setpoint
        a = np.zeros(len(v))
        q = np.array([n.last_setpoint for n in self.nodes])
        deadline = time.monotonic() + o.stop_timeout
        while np.any(np.abs(v) > 1e-4) and time.monotonic() < deadline:
            if self._stop_latch.is_set():
                return
            a_want = -np.sign(v) * np.minimum(o.stop_deceleration,
                                              np.sqrt(2.0 * o.stop_jerk * np.abs(v)))
            a += np.clip(a_want - a, -o.stop_jerk * dt, o.stop_jerk * dt)
            v_new = v + a * dt
            v_new[np.sign(v_new) != np.sign(v)] = 0.0
            q += 0.5 * (v + v_new) * dt
            v = v_new
            with self._cycle_lock:
                for i, n in enumerate(self.nodes):
                    cw = cia402.CW_ENABLE_OPERATION | n.profile.enable_bits
                    if n.profile.op_mode == 7:
                        n.set_command(cw, JointCommand(position=float(q[i])))
                    elif n.profile.op_mode == 9:
                        n.set_command(cw, JointCommand(velocity=float(v[i])))
                    else:
                        n.set_command(cw, JointCommand(effort=0.0))
            self._cycle(foreground=True)

    def _node(self, node_id: int) -> DriveNode:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(node_id)

    def _describe_not_operational(self) -> list[str]:
        out = []
        for i, n in enumerate(self.nodes):
            hb = self._hb.snapshot(n.id)
            if hb.state != NMT_OPERATIONAL:
                state = "no heartbeat" if hb.state is None else \
                    f"NMT {NMT_STATE_NAMES.get(hb.state, hex(hb.state))}"
                out.append(f"node {n.id} ({n.name}): {state} (0x1017 heartbeat)")
            elif not self._received_once[i]:
                out.append(f"node {n.id} ({n.name}): no TPDO (0x1800/0x1801) on SYNC")
        return out

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _snapshot(self) -> Snapshot:
        n = len(self.nodes)
        pos, vel, eff = np.empty(n), np.empty(n), np.empty(n)
        status = np.zeros(n, dtype=np.int32)
        stopping = self._stop_latch.is_set()
        for i, node in enumerate(self.nodes):
            fb = node.feedback
            pos[i], vel[i], eff[i] = fb.position, fb.velocity, fb.effort
            s = 0
            if not self._received_once[i]:
                s |= JointStatus.MISSING
            elif not self._fresh[i]:
                s |= JointStatus.STALE
            if node.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                s |= JointStatus.FAULT
            if node.state is not State.OPERATION_ENABLED or stopping:
                s |= JointStatus.NOT_ENABLED  # quick-stopped: commands no longer apply
            status[i] = s
        left, right = self.wheels
        odometry = self._odometry.update(float(pos[left]), float(pos[right]))
        return Snapshot(t=self._now(), position=pos, velocity=vel, effort=eff, status=status,
                        odometry=odometry)


def make_driver(options: SocketCanOptions, joints: Sequence[JointSpec],
                geometry: BaseGeometry) -> SocketCanDriver:
    """The daemon's factory: a SocketCanDriver for ``joints`` (not yet configured)."""
    if options.tpdo_deadline >= options.sync_period:
        raise ValueError(f"socketcan.tpdo_deadline ({options.tpdo_deadline * 1e3:g} ms) must "
                         f"be shorter than the SYNC period ({options.sync_period * 1e3:g} ms, "
                         f"the loop's period)")
    for joint in joints:
        bus = options.joint(joint.name)
        from drivers.canopen.profiles import PROFILES
        if PROFILES[bus.profile].drive_mode is not joint.mode:
            raise ValueError(f"socketcan.joints[{joint.name}]: profile {bus.profile} does not "
                             f"drive a {joint.mode} joint")
    return SocketCanDriver(joints, geometry, options)


__all__ = ["DriveMode", "SocketCanDriver", "make_driver"]
