"""``SocketCanDriver``: the driver interface over CANopen CiA 402 on SocketCAN.

The parts, one job each: :mod:`~drivers.canopen.startup` (the start-up steps by SDO, the
stop-on-master-loss check, commutation), :mod:`~drivers.canopen.cycle` (the bus cycle:
RPDOs, SYNC, the master's heartbeat, TPDOs, the background clock and stall detection,
state walks), :mod:`~drivers.canopen.supervision` (a pure function from a cycle's frames to
a fault), :mod:`~drivers.canopen.recovery` (a pure function from what supervision left to a
reset's plan) and this thin driver (lifecycle, fault latching, snapshots, the reset carried
out).

Each ``read()`` runs one cycle and returns the snapshot; when the control thread does not
call it (start-up, idle INACTIVE, a stalled loop) the background clock runs the same cycle
with holding setpoints, so SYNC and the master's heartbeat never stop while the process
runs. Faults (a node lost, rebooted or out of NMT operational, an EMCY, a drive in FAULT or
out of Operation Enabled while ACTIVE, persistent send errors, bus-off, a stalled loop)
latch a quick stop that goes out at once and in every following cycle, independently of the
lifecycle lock; the lifecycle's FAULT follows from the control thread (or at once when the
lock is free). Malformed and unexpected frames are counted and ignored.

Threads, and what each may touch:

- **control thread** (the daemon's loop; every public method): the lifecycle (under
  ``Driver._lock``), start-up, walks, ``read()`` (a cycle) and ``write()`` (the nodes' RPDO
  values, under ``BusCycle.lock``).
- **bus clock** (``canopen-sync``, :class:`~drivers.canopen.cycle.BusCycle`): background
  cycles under ``BusCycle.lock`` (an RLock serialising every cycle and every change of RPDO
  values, whoever makes it), the heartbeat-loss check between cycles (outside it).
  Supervision runs at the end of every cycle, in the thread that ran it, under that lock.
- **python-can notifier** (one per bus): callbacks that only store: TPDOs
  (``TpdoCollector``, its own lock), heartbeats (``HeartbeatConsumer``, its own lock),
  EMCYs (the ``_emcy`` deque), the bus monitor (counters, the newest receive time, error
  frames by class in ``errors.BusErrors``, its episodes' log lines: one when a run starts
  and one when it ends, never one a frame). Only this thread converts kernel stamps
  (``StampClock``, unlocked for that reason). A bus-off error frame, and error frames past
  their limit (``bus_error_limit``, ``tx_timeout_limit``), quick-stop from here through
  ``detected`` (which may wait for a cycle to finish: ``BusCycle.lock``).
- **any sender and the notifier**: the frame tap (``open_frame_tap``, :mod:`drivers.tap`),
  one locked append a frame while one is open.
- **start-up pool** (``canopen-startup``, one thread per node; before SYNC, or beside the
  cycle when a reset configures a rebooted node again): the SDO steps of its own node only
  (``startup.configure_node``; its own SDO client; the node's feedback position and state
  are single assignments).

- **the cycle's end** (either thread above): the diagnostics channel
  (:mod:`~drivers.canopen.diagnostics`) settles the last SDO exchange, notes the modules'
  faults and sends at most one request, never waiting; its answers are stored by the
  notifier thread; its notices are drained by the control thread (``notices()``). A reset
  (control thread) sets its ``resetting`` flag and waits until no exchange is in flight
  before the library's SDO clients may be used.

``diagnostics()`` may be called from any thread: it reads plain ints and flags without a
lock (a count may be one behind).

A fault seen by any thread goes through :meth:`SocketCanDriver.detected` (the bus's) or
``_found`` (supervision's findings): the first one quick-stops every drive at once under
``BusCycle.lock`` and opens a :class:`~drivers.canopen.gather.Gathering` (under
``_gather_lock``, held for dictionary updates only) that takes every other node's report
until the end of the next cycle in which every node answered (an E-stop: all eight at once);
the cycle that closes it puts the one event into ``_pending`` (a deque), the lifecycle's
FAULT only if ``Driver._lock`` is free (else the control thread takes it from ``_pending``
at its next ``read()``; a walk the latch ended closes the gathering itself).
``_supervise`` and ``_enabled_expected`` are single assignments (the control thread, the
gathering and the closing cycle write them, the cycle reads them).

Every supervision time is monotonic (:mod:`~drivers.canopen.stamps`).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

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
    FaultKind,
    JointCommand,
    JointSpec,
    LifecycleState,
    Notice,
    Snapshot,
)
from drivers.canopen import cia402, emcy, recovery, startup
from drivers.canopen.cia402 import State
from drivers.canopen.cycle import BusCycle, Counters
from drivers.canopen.diagnostics import DiagnosticsChannel
from drivers.canopen.emcy import EMCY_BASE
from drivers.canopen.errors import ErrorLimits
from drivers.canopen.gather import Gathering
from drivers.canopen.heartbeat import NMT_PRE_OPERATIONAL as HEARTBEAT_PRE_OPERATIONAL
from drivers.canopen.heartbeat import NMT_STOPPED, HeartbeatConsumer, describe
from drivers.canopen.network import (
    NMT_PRE_OPERATIONAL,
    NMT_START,
    NMT_STOP,
    CanNetwork,
)
from drivers.canopen.node import DriveNode
from drivers.canopen.options import SocketCanOptions
from drivers.canopen.profiles import MODE_CSV, PROFILES
from drivers.canopen.stamps import StampClock
from drivers.canopen.startup import NodeStartup
from drivers.canopen.supervision import (
    CycleFrames,
    Expectations,
    Finding,
    reference_time,
    sample,
    silences,
    silent,
    supervise,
)
from drivers.tap import FrameTap

logger = logging.getLogger(__name__)

REST_VELOCITY = 1e-3
"""rad/s (m/s): a quick-stopping joint at most this fast is at rest; shutdown disables it."""
RAMP_DONE_VELOCITY = 1e-4
"""rad/s (m/s): the shutdown's ramp ends when every joint is this slow."""


class SocketCanDriver(Driver):
    """CiA 402 drives on a CAN bus; see the module docstring.

    About 400 lines, over the ~300 of the rest: the fault latch (``detected``, ``_pending``,
    the quick stop) is written by three threads and read by the lifecycle hooks, the reset's
    checks and re-configuration and the snapshot, so they share this one object's state;
    what has a job of its own is apart (start-up steps, the bus cycle, supervision, the
    reset's plan, the nodes, the ramp)."""

    command_latency_cycles = 1
    """A cycle's RPDOs go out before the next SYNC, which applies them; the effort they
    produce is what the drives report at the SYNC after (docs/can.md)."""
    INACTIVE_BEHAVIOUR = (
        "every drive is shut down (CiA 402 'ready to switch on'): power stage off, brakes "
        "engaged; SYNC and heartbeats keep running; no command survives leaving ACTIVE. "
        "On activation every drive is enabled holding its measured position for "
        "hold_cycles cycles before commands are taken.")

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry,
                 options: SocketCanOptions, clock: StampClock | None = None) -> None:
        super().__init__(joints, geometry)
        self.options = options
        self.nodes: tuple[DriveNode, ...] = tuple(
            DriveNode(options.joint(j.name), j, options) for j in self.joints)
        self.cycle = BusCycle(self.nodes, options, self)
        self.counters: Counters = self.cycle.counters
        self.clock = clock or StampClock()
        """Monotonic time and kernel-stamp conversion (injectable for tests)."""
        self._names = {n.id: n.name for n in self.nodes}
        self._schunk = frozenset(n.id for n in self.nodes if n.profile.lwa4)
        self._hb = HeartbeatConsumer(self._names, self.clock)
        self._hb_timeout = options.heartbeat_producer_time * options.heartbeat_loss_periods
        self._emcy: collections.deque[emcy.Emcy] = collections.deque(maxlen=256)
        self._pending: collections.deque[FaultEvent] = collections.deque(maxlen=64)
        self._gathering: Gathering | None = None
        """The fault being gathered from every node (between the first report and its end)."""
        self._gather_lock = threading.Lock()
        self._supervise = False
        self._enabled_expected = False
        self._boots: dict[int, int] = {}
        """Boot-up frames seen per node until the end of the start-up."""
        self._odometry = DiffDriveOdometry(geometry)
        self._t0 = time.monotonic()
        self.startup_time = math.nan
        """s from configure() to INACTIVE (the last start-up)."""
        self.quick_stop_at = math.nan
        """Monotonic time the last quick stop was sent."""
        self.diag = DiagnosticsChannel(self.nodes, options.diagnostics, options.sync_period,
                                       self.clock, self._diagnosing, self._watching_faults,
                                       self._now)
        self.cycle.side_channel = self.diag.kick
        self._tap: FrameTap | None = None
        """The frame tap opened last (``open_frame_tap``), given to every bus opened."""

    # -- lifecycle hooks ---------------------------------------------------------------
    def _configure(self) -> None:
        """The start-up sequence (see docs/can.md); raises NodeError naming node + object."""
        o = self.options
        t0 = time.monotonic()
        net = CanNetwork(o.channel, o.interface, self.clock, o.receive_buffer,
                         ErrorLimits(o.bus_error_limit, o.tx_timeout_limit, o.error_window))
        net.tap = self._tap
        net.connect()
        if o.interface == "socketcan":
            logger.log(*startup.receive_buffer_note(net.receive_buffer, o, len(self.nodes)))
        self.cycle.net = net
        try:
            self._startup(net)
        except BaseException:
            self._teardown()
            raise
        self.startup_time = time.monotonic() - t0
        logger.info("start-up of %d nodes on %s took %.3f s", len(self.nodes), o.channel,
                    self.startup_time)

    def _startup(self, net: CanNetwork) -> None:
        startup.subscribe(net, self.nodes, self._hb, self.cycle, self._on_emcy)
        self.diag.subscribe(net)
        net.monitor.on_fault = lambda cause: self.detected(FaultEvent(
            "", cause, 0, self._now(), frozenset((FaultKind.BUS,))))
        net.monitor.on_receive_error = lambda exc: self.detected(FaultEvent(
            "", f"CAN receive failed: {exc}", 0, self._now(), frozenset((FaultKind.RECEIVE,))))
        # 1. every node to pre-operational
        net.nmt(NMT_PRE_OPERATIONAL)
        boots = self._boot_counts()
        try:
            self._start_nodes(net)
        except DriverError as exc:  # a reboot meanwhile is the cause to name
            self._refuse_rebooted(boots, exc)
            raise
        self._refuse_rebooted(boots)
        self._boots = self._boot_counts()
        self._supervise = True

    def _start_nodes(self, net: CanNetwork) -> None:
        """Start-up steps 2-6 (docs/can.md)."""
        o = self.options
        # 2.-3. per node by SDO, in parallel; what each drive accepted of the stop-on-loss
        found = self._set_up(self.nodes)
        for slow in startup.slow_stops(o):
            logger.warning("start-up: %s", slow)
        # 4. NMT start, then the cycle (SYNC + the master's heartbeat)
        self._hb.arm()
        net.nmt(NMT_START)
        self.cycle.start_clock()
        self._wait_operational()
        # 5. LWA4 commutation where it is not done
        startup.commutate([n for n, f in zip(self.nodes, found, strict=True) if f.uncommutated],
                          self.cycle, o, self._walk, self._check_pending)
        # 6. every drive shut down (ready to switch on): INACTIVE
        self._walk(State.READY_TO_SWITCH_ON)

    def _refuse_rebooted(self, boots: dict[int, int], cause: Exception | None = None, *,
                         during: str = "the start-up") -> None:
        """DriverError naming the nodes that booted since ``boots`` (counts taken before
        their configuration: a reboot lost it)."""
        rebooted = [n for n, count in self._boot_counts().items() if count > boots[n]]
        if rebooted:
            raise DriverError(", ".join(f"node {n} ({self._names[n]})" for n in rebooted)
                              + f" rebooted during {during} (its configuration is lost): "
                              "configure again") from cause

    def _activate(self) -> None:
        self._check_pending()
        with self.cycle.lock:
            for node in self.nodes:
                node.hold(node.controlword)
        self._walk(State.OPERATION_ENABLED)
        self.cycle.wait_cycles(self.options.hold_cycles)
        self.cycle.loop_started()
        self._enabled_expected = True

    def _deactivate(self) -> None:
        self._enabled_expected = False
        self._walk(State.READY_TO_SWITCH_ON)

    def _on_fault(self, event: FaultEvent) -> None:
        self._supervise = False
        self._enabled_expected = False
        with self._gather_lock:
            self._gathering = None  # the lifecycle's fault is this one
        self._quick_stop_now()

    def _reset_fault(self) -> None:
        """The reset with the diagnostics channel silent (its ``resetting``), once no
        exchange of it is in flight: the nodes' own SDO clients are used undisturbed."""
        self.diag.resetting = True
        try:
            self.cycle.wait(lambda: self.diag.idle, 3 * self.options.sync_period + 0.5,
                            lambda: "a diagnostics exchange still in flight")
            self._reset()
        finally:
            self.diag.resetting = False

    def _reset(self) -> None:
        """The reset's checks and :func:`~drivers.canopen.recovery.plan`, the nodes
        configured again or started as it says, the latch lifted, then every drive
        fault-reset and shut down (each checked by the walk) and the commutation where a
        rebooted module lost it; each step noted (``recovery``)."""
        counts = self._boot_counts()
        net = self.cycle.net
        if net is not None and net.monitor.failing is not None:
            raise DriverError(f"cannot reset: CAN receive failing: {net.monitor.failing}")
        todo = recovery.plan(counts, self._boots, {n: self._hb.state(n) for n in self._names},
                             dict(self._lost()), self._names)
        if net is not None and (busy := net.monitor.errors.refusal(self.clock.now())):
            raise DriverError(f"cannot reset: {busy}")
        self.step("the cause is gone: every node's heartbeat heard, the bus receiving")
        uncommutated = self._reconfigure(net, todo) if net is not None else []
        self._emcy.clear()
        self._pending.clear()
        with self._gather_lock:
            self._gathering = None
        self.cycle.clear_faults()
        self.step("quick-stop latch lifted")
        try:  # the latch is lifted: whatever fails from here quick-stops every drive again
            startup.commutate(uncommutated, self.cycle, self.options, self._walk,
                              lambda: self._check_pending(walking=True))
            for node in uncommutated:
                self.step("commutation search done (0x2050 bit 0)", node.name)
            self._fault_reset_walk()
            self._check_pending()
            self._refuse_rebooted(counts, during="the reset")
        except BaseException:
            self._quick_stop_now()
            raise
        self.step("every drive fault-reset and shut down (ready to switch on)")
        self._boots = counts
        self._supervise = True

    def _fault_reset_walk(self) -> None:
        """Every drive through the fault reset edge to ready to switch on; a drive still in
        FAULT when the walk times out fails the reset naming every such node (the cause
        persists: an E-stop not released)."""
        try:
            self._walk(State.READY_TO_SWITCH_ON)
        except DriverError as exc:
            faulted = [n for n in self.nodes if n.state is State.FAULT]
            if not faulted:
                raise
            words = "/".join(sorted({f"0x{n.feedback.statusword:04X}" for n in faulted}))
            raise DriverError("cannot reset: " + ", ".join(
                f"node {n.id} ({n.name})" for n in faulted) + " still in fault after the "
                f"fault reset (0x6041 statusword {words}): its cause persists") from exc

    def _reconfigure(self, net: CanNetwork, todo: recovery.ResetPlan) -> list[DriveNode]:
        """The start-up again of the nodes that rebooted since theirs (their configuration
        is lost): pre-operational, configured by SDO (the start-up's own steps), started;
        an NMT start alone for the nodes stopped or pre-operational otherwise; then every
        node operational with new TPDOs. The bus cycle runs on, every drive quick-stopped
        by the fault's latch. Returns the LWA4 modules among the rebooted whose
        commutation is not done. Their boot counts become the baseline only when the whole
        reset succeeded (a reboot meanwhile fails it, and the next reset configures them
        again)."""
        rebooted = [n for n in self.nodes if n.id in todo.reconfigure]
        before = {n.id: n.feedback.position for n in rebooted if n.profile.position_from_boot}
        for node in rebooted:
            logger.warning("reset: node %d (%s) rebooted since the start-up (its "
                           "configuration is lost): configuring it again", node.id, node.name)
            net.nmt(NMT_PRE_OPERATIONAL, node.id)
        found = self._set_up(rebooted) if rebooted else []
        for node in rebooted:
            self.step("rebooted: configured again by SDO", node.name)
        self.cycle.forget(rebooted)
        for node in [*rebooted, *(n for n in self.nodes if n.id in todo.restart)]:
            if node.id in todo.restart:
                self.step(f"{describe(self._hb.state(node.id))} without a reboot: NMT start "
                          "(configuration kept)", node.name)
            net.nmt(NMT_START, node.id)
        if rebooted or todo.restart:
            self._wait_operational()
            self.step(f"nodes {[*todo.reconfigure, *todo.restart]} NMT operational, "
                      "TPDOs coming")
        self._continue_positions([n for n in rebooted if n.id in before], before)
        return [n for n, f in zip(rebooted, found, strict=True) if f.uncommutated]

    def _continue_positions(self, nodes: list[DriveNode], before: dict[int, float]) -> None:
        """The rebooted ``nodes`` that count their position from the boot continue from
        ``before`` (node ID → rad, their last position before it): the odometry runs on
        (what a wheel turned while its drive was down is not counted)."""
        with self.cycle.lock:  # no background cycle decodes a TPDO meanwhile
            shifts = [(n, n.continue_position(before[n.id])) for n in nodes]
        for node, shift in shifts:
            self.step(f"position counted from the boot again: continued at "
                      f"{before[node.id]:.4f} rad (shift {shift:+.4f} rad)", node.name)

    def _set_up(self, nodes: Sequence[DriveNode]) -> list[NodeStartup]:
        """``nodes``' start-up by SDO (in parallel; a module found in FAULT has its 0x200B
        reported), the check of what each accepted of the stop-on-master-loss objects, then
        each held shut down (disabled where in FAULT)."""
        found = startup.configure_nodes(nodes, self.options)
        for node, f in zip(nodes, found, strict=True):
            if f.details is not None:
                self.diag.found_in_fault(node, f.details)
        startup.check_stop_on_loss(nodes, found, self.options.allow_unsupervised_drives)
        with self.cycle.lock:
            for node in nodes:
                node.hold(cia402.CW_SHUTDOWN if node.state is not State.FAULT
                          else cia402.CW_DISABLE_VOLTAGE)
        return found

    def _wait_operational(self) -> None:
        """Wait (``state_timeout``) until every node is NMT operational and its TPDOs come."""
        self.cycle.wait(lambda: not self._describe_not_operational(), self.options.state_timeout,
                        lambda: "; ".join(self._describe_not_operational()))

    def _shutdown(self) -> None:
        try:
            if self.cycle.net is not None and self.cycle.running:
                self._disable()
        finally:
            self._teardown()
            if self._tap is not None:
                self._tap.close()  # the recorder's last frames are the NMT stop's

    def _disable(self) -> None:
        """Shutdown's one path to disabled drives, whatever the state: motion ends first (a
        jerk-limited ramp when ACTIVE, or the latched quick stop runs until the joints rest),
        then disable operation and shut down (as deactivate), then disable voltage (switch
        on disabled: power stage off, brakes engaged). A drive in FAULT has its power stage
        off already: it gets the disabling controlword and keeps its fault for the next
        start-up to report and reset. What fails is logged; the bus closes after."""
        latch = self.cycle.stop_latch
        self._enabled_expected = False
        try:
            if self.state is LifecycleState.ACTIVE and not latch.is_set():
                ramp_to_rest(self.cycle, self.options)
                self._walk(State.READY_TO_SWITCH_ON)
            self._supervise = False
            if latch.is_set():
                self._finish_quick_stop()
            self._walk(State.SWITCH_ON_DISABLED, disable=True)
            self.cycle.wait_cycles(1)  # disable voltage on the bus before NMT stop
        except DriverError as exc:
            logger.error("shutdown: %s", exc)

    def _finish_quick_stop(self) -> None:
        """Let the latched quick stop bring every joint to rest (at most ``stop_timeout``),
        then lift the latch so that the disabling controlwords go out."""
        def resting() -> bool:
            return all(n.state is not State.QUICK_STOP_ACTIVE
                       or abs(n.feedback.velocity) <= REST_VELOCITY for n in self.nodes)

        try:
            self.cycle.wait(resting, self.options.stop_timeout, lambda: "; ".join(
                f"node {n.id} ({n.name}) quick-stopping at {n.feedback.velocity:.3g}"
                for n in self.nodes if n.state is State.QUICK_STOP_ACTIVE))
        except DriverError as exc:
            logger.warning("shutdown: quick stop not finished, disabling anyway: %s", exc)
        self.cycle.stop_latch.clear()

    def _teardown(self) -> None:
        """Stop the clock, NMT stop, close the bus; a fault being gathered is dropped (no
        cycle will end it: ``fault_pending`` must not stay true)."""
        self.cycle.stop_clock()
        with self._gather_lock:
            self._gathering = None
        net, self.cycle.net = self.cycle.net, None
        if net is not None:
            try:
                net.nmt(NMT_STOP)
            except (can.CanError, OSError) as exc:
                logger.warning("NMT stop failed: %s", exc)
            net.close()

    def _walk(self, target: State, nodes: Sequence[DriveNode] | None = None, *,
              disable: bool = False) -> None:
        """The cycle's walk to ``target`` (``state_timeout``). A fault seen on the bus during
        the walk ends it: the lifecycle from INACTIVE or ACTIVE to FAULT; otherwise (starting
        up, resetting) the walk fails with the fault's DriverError."""
        if self.cycle.walk(target, self.options.state_timeout, nodes, disable=disable):
            return
        before = self.state
        event = self._take_gathered(force=True)
        if event is not None:
            self._pending.append(event)
        self._check_pending(walking=True)
        if before is LifecycleState.FAULT or self.state is not LifecycleState.FAULT:
            raise DriverError(f"walk to {target.value} stopped by a quick stop")

    # -- the cycle ---------------------------------------------------------------------
    def _read(self) -> Snapshot:
        if not self.cycle.took_over_recently():
            self.cycle.run(foreground=True)
        self._check_pending()
        return self._snapshot()

    def _write(self, command: Command) -> None:
        if self.cycle.stop_latch.is_set():
            return
        with self.cycle.lock:
            for node in self.nodes:
                node.set_command(cia402.CW_ENABLE_OPERATION | node.profile.enable_bits,
                                 command[node.name])

    @property
    def fault_pending(self) -> bool:
        """A fault's first report quick-stopped every drive; its gathering is open (any
        thread; a single read)."""
        return self._gathering is not None

    # -- CycleOwner: called by the cycle -------------------------------------------------
    def loop_supervised(self) -> bool:
        """A background cycle is a stall while ACTIVE and supervised."""
        return self.state is LifecycleState.ACTIVE and self._supervise

    def supervise_cycle(self) -> None:
        """Every heartbeat and EMCY since the last cycle and this cycle's statuswords
        through :func:`~drivers.canopen.supervision.supervise`."""
        supervising = self._supervise
        heartbeats = self._hb.drain()
        # EMCYs wait for supervision (one sent during start-up faults once it is done)
        emcys = [self._emcy.popleft() for _ in range(len(self._emcy))] if supervising else []
        now, heard = sample(self._reference_time, self._hb.last_heard)
        frames = CycleFrames(now, heard, heartbeats, emcys, self.cycle.statuswords)
        verdict = supervise(frames, Expectations(supervising, self._enabled_expected,
                                                 self._hb_timeout), self._names)
        for warning in verdict.warnings:
            logger.warning("%s", warning)
        if verdict.findings:
            self._found(verdict.findings)
        event = self._take_gathered()
        if event is not None:
            self._deliver(event)

    def _diagnosing(self) -> bool:
        """The diagnostics channel may send: INACTIVE or ACTIVE, no fault latched (the
        nodes' own SDO clients idle)."""
        return self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE) and \
            not self.cycle.stop_latch.is_set()

    def _watching_faults(self) -> bool:
        """The diagnostics channel notes the modules' faults and may read their 0x200B:
        INACTIVE, ACTIVE or FAULT (not while UNCONFIGURED: the start-up's SDO)."""
        return self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE,
                              LifecycleState.FAULT)

    def check_silence(self) -> None:
        """Heartbeat loss between cycles (the clock checks at least every quarter period)."""
        if not self._supervise:
            return
        now, heard = sample(self._reference_time, self._hb.last_heard)
        found = silent(heard, now, self._hb_timeout, self._names)
        if found:
            self._found(found)

    def event_time(self) -> float:
        """The driver's clock (s since it was made)."""
        return self._now()

    def detected(self, event: FaultEvent) -> None:
        """A fault seen on the bus (a stall, send errors, bus-off): see :meth:`_report`."""
        self._report(lambda g: g.add_event(event))

    def _found(self, findings: Sequence[Finding]) -> None:
        """Supervision's findings (one per node): see :meth:`_report`."""
        t = self._now()
        self._report(lambda g: g.add(findings, t))

    def _report(self, add: Callable[[Gathering], None]) -> None:
        """Into the fault being gathered; the first report (no fault latched yet) opens it
        and quick-stops every drive now. Nothing blocks here but the quick stop's wait for
        a cycle in progress (``BusCycle.lock``); nothing is logged."""
        with self._gather_lock:
            gathering = self._gathering
            first = gathering is None
            if gathering is None:
                if self.cycle.stop_latch.is_set():
                    return  # a fault is latched already (or the shutdown's quick stop)
                gathering = self._gathering = Gathering(self.counters.cycles)
            add(gathering)
        if first:
            self._enabled_expected = False  # the quick stop takes every drive out of it
            self._quick_stop_now()

    def _take_gathered(self, *, force: bool = False) -> FaultEvent | None:
        """The gathered fault once it is complete (:meth:`Gathering.complete`; ``force``:
        now, whatever is still missing), ending supervision; None while it is not."""
        with self._gather_lock:
            g = self._gathering
            answered = [n.id for n, fresh in zip(self.nodes, self.cycle.fresh, strict=True)
                        if fresh]
            if g is None or not (force or g.complete(self.counters.cycles, answered,
                                                     self._names)):
                return None
            self._gathering = None
        self._supervise = False
        return g.event(self._names)

    def _deliver(self, event: FaultEvent) -> None:
        """The gathered fault to the lifecycle: at once when ``Driver._lock`` is free, else
        by the control thread from ``_pending``."""
        self._pending.append(event)
        if self._lock.acquire(blocking=False):
            try:
                self.fault(event)
                self._pending.clear()
            finally:
                self._lock.release()

    # -- faults --------------------------------------------------------------------------
    def _lost(self) -> list[tuple[int, float]]:
        """Nodes whose heartbeat is lost, with their silence in s."""
        now, heard = sample(self._reference_time, self._hb.last_heard)
        return list(silences(heard, now, self._hb_timeout).items())

    def _reference_time(self) -> float:
        """See :func:`~drivers.canopen.supervision.reference_time`."""
        now = self.clock.now()
        net = self.cycle.net
        if net is None:
            return now
        return reference_time(now, net.monitor.latest, self._hb_timeout, net.backlog)

    def _quick_stop_now(self) -> None:
        latched = self.cycle.stop_latch.is_set()
        if self.cycle.quick_stop():
            self.quick_stop_at = time.monotonic()
            if not latched:  # a node leaving operational later was stopped by the RPDO
                self._quick_stop_by_sdo()

    def _quick_stop_by_sdo(self) -> None:
        """The quick stop to the nodes last heard out of NMT operational, which process no
        RPDO (a drive enabled there would go on at its last setpoint): 0x6040 by SDO, one
        frame each, not waited for; a stopped node (no SDO either) first sent to
        pre-operational. Any thread: frames only."""
        net = self.cycle.net
        if net is None:
            return
        for node in self.nodes:
            state = self._hb.state(node.id)
            if state not in (NMT_STOPPED, HEARTBEAT_PRE_OPERATIONAL):
                continue
            try:
                if state == NMT_STOPPED:
                    net.nmt(NMT_PRE_OPERATIONAL, node.id)
                net.send(*node.quick_stop_sdo())
            except (can.CanError, OSError) as exc:
                logger.error("node %d (%s): quick stop by SDO not sent: %s", node.id,
                             node.name, exc)

    def _check_pending(self, walking: bool = False) -> None:
        """In the control thread: turn a fault seen by the bus into the lifecycle's FAULT
        (or, starting up or during a walk, into an error)."""
        if not self._pending:
            return
        event = self._pending[0]
        if self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            self._pending.clear()
            self.fault(event)
        elif self.state is LifecycleState.UNCONFIGURED or walking:
            raise DriverError(f"{event.cause} (joint {event.joint or '-'}, code "
                              f"0x{event.code:X})")

    # -- notifier-thread callback (store only) --------------------------------------------
    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        try:
            node_id = can_id - EMCY_BASE
            self._emcy.append(emcy.decode(node_id, bytes(data), self.clock.convert(timestamp),
                                          schunk=node_id in self._schunk))
            self.counters.emcy += 1
        except ValueError:
            self.counters.malformed += 1

    # -- helpers -------------------------------------------------------------------------
    def _boot_counts(self) -> dict[int, int]:
        return {n: self._hb.snapshot(n).boots for n in self._names}

    def _describe_not_operational(self) -> list[str]:
        """Why each node that is not NMT operational with TPDOs is not."""
        return startup.not_operational(self.nodes, self._hb, self.cycle.received_once.tolist())

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _clock(self) -> float:
        return self._now()

    @property
    def reset_timeout(self) -> float:
        """``socketcan.reset_timeout`` (s)."""
        return self.options.reset_timeout

    def _snapshot(self) -> Snapshot:
        with self.cycle.lock:  # one cycle's values: not torn by a background cycle
            fb = [(n.feedback.position, n.feedback.velocity, n.feedback.effort)
                  for n in self.nodes]
            status = self.cycle.status()
        pos, vel, eff = (np.array(column) for column in zip(*fb, strict=True))
        left, right = self.wheels
        odometry = self._odometry.update(float(pos[left]), float(pos[right]))
        return Snapshot(t=self._now(), position=pos, velocity=vel, effort=eff, status=status,
                        odometry=odometry)

    def hold_reasons(self) -> list[str]:
        """The diagnostics channel's modules still at their HOLD temperature (any thread)."""
        return self.diag.hold_reasons()

    def open_frame_tap(self, maxlen: int) -> FrameTap:
        """A tap of every frame from now on: each one received (in the notifier thread, with
        its kernel stamp) and each one sent (RPDOs, SYNC, the master's heartbeat, NMT, SDO:
        the cycle's, the diagnostics channel's and the canopen library's), stamped as
        :class:`~drivers.tap.TappedFrame` says; kept across a failed start-up, closed by
        :meth:`shutdown`. One at a time: ValueError while the last one is open (its consumer
        closes it to open another). Any thread."""
        if self._tap is not None and not self._tap.closed:
            raise ValueError("a frame tap is open already (close it first)")
        if self.state is LifecycleState.FINALIZED:
            raise ValueError("the driver is shut down: no frame will come")
        tap = self._tap = FrameTap(maxlen)
        net = self.cycle.net
        if net is not None:
            net.tap = tap
        return tap

    def notices(self) -> list[Notice]:
        """The diagnostics channel's threshold crossings and faults' error details since
        the last call (control thread, in every state)."""
        queue = self.diag.notices
        return [queue.popleft() for _ in range(len(queue))]

    # -- diagnostics (any thread: reads only) ----------------------------------------------
    def diagnostics(self) -> dict[str, object]:
        """The bus's counters (docs/telemetry.md, ``bus``): the cycle's since the driver
        was made; the monitor's (frames received, error frames by class, the controller's
        state) since the bus was opened, absent while it is not."""
        c = self.counters
        out: dict[str, object] = {
            "channel": self.options.channel, "open": False, "cycles": c.cycles,
            "background_cycles": c.background_cycles, "late_tpdo": c.late_tpdo,
            "malformed": c.malformed, "emcy": c.emcy, "send_errors": c.send_errors,
            "tx_queue_full": c.tx_queue_full, "diagnostics_requests": self.diag.requests,
            "diagnostics_no_slack": self.diag.no_slack, "drives": self.diag.status()}
        net = self.cycle.net
        if net is None:
            return out
        m = net.monitor
        errors = m.errors
        counters = errors.counters
        return out | {
            "open": True, "received": m.received, "unexpected": m.unexpected,
            "receive_errors": m.receive_errors, "error_frames": m.error_frames,
            "errors": errors.counts.as_dict(), "bus_off": errors.bus_off,
            "error_passive": errors.error_passive,
            "tx_error_counter": None if counters is None else counters[0],
            "rx_error_counter": None if counters is None else counters[1]}


def ramp_to_rest(cycle: BusCycle, o: SocketCanOptions) -> None:
    """Jerk-limited ramp of every joint to rest, then hold (shutdown while ACTIVE), one
    foreground cycle per step; ends at once when the quick stop latches."""
    nodes = cycle.nodes
    dt = cycle.period
    v = np.array([n.feedback.velocity if math.isfinite(n.feedback.velocity) else 0.0
                  for n in nodes])
    for i, n in enumerate(nodes):
        if n.profile.op_mode == MODE_CSV:
            v[i] = n.last_setpoint
    a = np.zeros(len(v))
    q = np.array([n.last_setpoint for n in nodes])
    deadline = time.monotonic() + o.stop_timeout
    while np.any(np.abs(v) > RAMP_DONE_VELOCITY) and time.monotonic() < deadline:
        if cycle.stop_latch.is_set():
            return
        a_want = -np.sign(v) * np.minimum(o.stop_deceleration,
                                          np.sqrt(2.0 * o.stop_jerk * np.abs(v)))
        a += np.clip(a_want - a, -o.stop_jerk * dt, o.stop_jerk * dt)
        v_new = v + a * dt
        v_new[np.sign(v_new) != np.sign(v)] = 0.0
        q += 0.5 * (v + v_new) * dt
        v = v_new
        with cycle.lock:
            for i, n in enumerate(nodes):
                cw = cia402.CW_ENABLE_OPERATION | n.profile.enable_bits
                ramp = {DriveMode.POSITION: q[i], DriveMode.VELOCITY: v[i]}
                n.set_command(cw, JointCommand.for_mode(n.joint.mode,
                                                        float(ramp.get(n.joint.mode, 0.0))))
        cycle.run(foreground=True)


def make_driver(options: SocketCanOptions, joints: Sequence[JointSpec],
                geometry: BaseGeometry) -> SocketCanDriver:
    """The daemon's factory: a SocketCanDriver for ``joints`` (not yet configured); every
    joint needs its entry in ``options.joints`` (ValueError naming the ones without)."""
    on_bus = {bus.name for bus in options.joints}
    missing = [joint.name for joint in joints if joint.name not in on_bus]
    if missing:
        raise ValueError(f"socketcan.joints: no drive for robot joint(s) {', '.join(missing)}: "
                         "list each with its node_id and profile (config/wmmd-vcan.yaml has "
                         "the bench's)")
    if options.tpdo_deadline >= options.sync_period:
        raise ValueError(f"socketcan.tpdo_deadline ({options.tpdo_deadline * 1e3:g} ms) must "
                         f"be shorter than the SYNC period ({options.sync_period * 1e3:g} ms, "
                         f"the loop's period)")
    d = options.diagnostics
    if d.enabled and options.tpdo_deadline + d.answer_time + d.sync_margin > options.sync_period:
        raise ValueError(
            f"socketcan.diagnostics: tpdo_deadline ({options.tpdo_deadline * 1e3:g} ms) + "
            f"answer_time ({d.answer_time * 1e3:g} ms) + sync_margin ({d.sync_margin * 1e3:g} "
            f"ms) exceed the SYNC period ({options.sync_period * 1e3:g} ms, the loop's): no "
            "cycle would have the slack for an exchange (shorten them, or enabled: false)")
    for name in ("master_heartbeat_timeout", "rpdo_deadline"):
        value = getattr(options, name)
        if 0 < value <= options.sync_period:
            raise ValueError(f"socketcan.{name} ({value * 1e3:g} ms) must be longer than the "
                             f"SYNC period ({options.sync_period * 1e3:g} ms): the master's "
                             f"heartbeat and RPDOs come once a cycle (0 disables)")
    for joint in joints:
        bus = options.joint(joint.name)
        if PROFILES[bus.profile].drive_mode is not joint.mode:
            raise ValueError(f"socketcan.joints[{joint.name}]: profile {bus.profile} does not "
                             f"drive a {joint.mode} joint")
    return SocketCanDriver(joints, geometry, options)


__all__ = ["DriveMode", "SocketCanDriver", "make_driver"]
