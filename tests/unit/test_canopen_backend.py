"""SocketCanDriver against the in-process emulator on python-can's ``virtual`` bus.

Protocol logic only: the SocketCAN path itself is tested on a real vcan (tests/vcan).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import can
import pytest

from drivers.base import (
    BaseGeometry,
    DriveMode,
    DriverError,
    FaultKind,
    JointCommand,
    JointStatus,
    LifecycleError,
    LifecycleState,
    Snapshot,
)
from drivers.canopen import SocketCanDriver, SocketCanOptions, make_driver
from sim.emulator.ds402 import State
from sim.emulator.emulator import Emulator, EmulatorOptions, bench_bus, default_joints

logger = logging.getLogger(__name__)
_channels = itertools.count()
GEOMETRY = BaseGeometry(0.10, 0.50)
BAD = JointStatus.FAULT | JointStatus.NOT_ENABLED | JointStatus.MISSING
WAIT = 10.0
"""s: the deadline of anything that takes 0.1-0.5 s on a quiet machine."""


def bench_options(channel: str, sync_period: float = 0.02) -> SocketCanOptions:
    """The bench's options: every supervision time >= 10x what it normally takes, at least
    1 s: heartbeats every 0.1 s, lost after 1 s; the drives' sync timeout and the loop's
    stall limit 1 s of cycles; the master's heartbeat lost after 2 s, its RPDOs (where a
    drive offers the deadline) after 1 s; SDO answers awaited 3 s. Emulator, driver, tap
    and test loop share this process and python-can's in-process bus, where a stall of the
    process (a loaded machine, a first import) stops the emulator's heartbeats, the
    driver's SYNC and the test's reads alike: the production times (0.12 s, 0.08 s,
    3 cycles, 0.08 s, 0.1 s, 0.3 s) would turn it into a real fault, and a late SDO answer
    taken for the next request's. These tests check the protocol; the times are measured on
    vcan (tests/vcan). The drives are the bench's (config/wmmd-vcan.yaml)."""
    cycles_per_s = round(1.0 / sync_period)
    return SocketCanOptions(channel=channel, interface="virtual", sync_period=sync_period,
                            joints=bench_bus().joints,
                            heartbeat_producer_time=0.1, heartbeat_loss_periods=10.0,
                            master_heartbeat_timeout=2.0, rpdo_deadline=1.0,
                            sync_timeout_factor=cycles_per_s,
                            stall_cycles=cycles_per_s, sdo_timeout=3.0, boot_timeout=10.0,
                            state_timeout=3.0)


def healthy(snap: Snapshot) -> bool:
    """No joint missing, faulted or disabled. STALE (a TPDO later than tpdo_deadline, 8 ms)
    is timing, not protocol: on a loaded machine the in-process bus is that late at times."""
    return not (snap.status & BAD).any()


def wait_for(done: Callable[[], bool], timeout: float = WAIT) -> bool:
    """Poll ``done`` (every 10 ms) until true; False after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            return False
        threading.Event().wait(0.01)
    return True


def is_quick_stop(m: can.Message) -> bool:
    """An RPDO1 (0x201...0x208) whose controlword is quick stop (0x0002)."""
    return 0x201 <= m.arbitration_id <= 0x208 and bytes(m.data[:2]) == b"\x02\x00"


class Bench:
    """An emulator and a driver on one private virtual channel, plus a frame log."""

    def __init__(self, sync_period: float = 0.02, **emulator: object) -> None:
        self.channel = f"wmmd-unit-{next(_channels)}"
        self.options = bench_options(self.channel, sync_period)
        self.emulator = Emulator(EmulatorOptions(bus=self.options, plant="ideal",
                                                 **emulator))  # type: ignore[arg-type]
        self.emulator.start(can.Bus(interface="virtual", channel=self.channel))
        self.tap = can.Bus(interface="virtual", channel=self.channel)
        self.frames = can.BufferedReader()
        self.notifier = can.Notifier(self.tap, [self.frames], timeout=0.05)
        self.driver = make_driver(self.options, default_joints(), GEOMETRY)

    def frames_until_quick_stop(self, nodes: set[int], timeout: float = 10.0
                                ) -> list[can.Message]:
        """The tap's frames not yet taken until the quick-stop RPDO of every node in ``nodes``
        was among them (waiting up to ``timeout`` s: the tap's notifier delivers in its
        thread)."""
        out: list[can.Message] = []
        seen: set[int] = set()
        deadline = time.monotonic() + timeout
        while not nodes <= seen and time.monotonic() < deadline:
            m = self.frames.get_message(0.05)
            if m is not None:
                out.append(m)
                if is_quick_stop(m):
                    seen.add(m.arbitration_id - 0x200)
        return out

    def cycles(self, n: int) -> Snapshot:
        """``n`` cycles of a loop commanding arm 0.1 rad, wheels 0.2 rad/s; the last read."""
        snap = self.driver.read()
        for _ in range(n):
            snap = self._cycle()
        return snap

    def cycles_until(self, done: Callable[[Snapshot], bool], timeout: float = WAIT) -> bool:
        """Cycles as :meth:`cycles` until ``done(snapshot)``; False after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if done(self._cycle()):
                return True
        return False

    def _cycle(self) -> Snapshot:
        d = self.driver
        if d.state is LifecycleState.ACTIVE:
            try:
                d.write({j.name: JointCommand(position=0.1) if j.mode is DriveMode.POSITION
                         else JointCommand(velocity=0.2) for j in d.joints})
            except LifecycleError:  # the bus's thread faulted it since the check (a loss)
                assert d.state is LifecycleState.FAULT
        return d.read()

    def close(self) -> None:
        self.driver.shutdown()
        self.notifier.stop()
        self.tap.shutdown()
        self.emulator.close()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    yield b
    b.close()


def test_startup_activate_track_and_shutdown(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    assert d.state is LifecycleState.INACTIVE
    assert all(dr.state is State.READY_TO_SWITCH_ON for dr in bench.emulator.drives)
    d.activate()
    arm = [i for i, j in enumerate(d.joints) if j.mode is DriveMode.POSITION]

    def tracking(snap: Snapshot) -> bool:  # ~40 cycles (the emulator's ideal plant)
        return healthy(snap) and abs(snap.position[arm] - 0.1).max() < 0.01 and \
            abs(snap.velocity[0] - 0.2) < 0.02

    assert bench.cycles_until(tracking), d.read()
    d.shutdown()
    assert d.last_fault is None  # the shutdown's own walk is no drive leaving Operation Enabled
    assert all(dr.state is State.SWITCH_ON_DISABLED for dr in bench.emulator.drives)
    # the NMT stop is the driver's last frame: the emulator's notifier takes it in its time
    assert wait_for(lambda: all(dr.local.nmt.state == "STOPPED"
                                for dr in bench.emulator.drives))
    d.shutdown()  # idempotent


def test_heartbeat_loss_quick_stops_every_drive_and_recovers(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    bench.emulator.inject("heartbeat-stop", 6)
    timeout = bench.options.heartbeat_producer_time * bench.options.heartbeat_loss_periods
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT, 10 * timeout)
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_4" and "node 6" in fault.cause
    assert fault.code == 0x8130 and fault.kinds == {FaultKind.HEARTBEAT}
    # from the tap's record since the start: node 6's last heartbeat, then (no sooner than the loss
    # timeout) the quick stop to all 8 nodes, all of it before the next SYNC
    frames = bench.frames_until_quick_stop(set(range(1, 9)))
    beats = [m.timestamp for m in frames if m.arbitration_id == 0x706]
    assert beats, "node 6's heartbeat before the injection is in the record"
    stops = [i for i, m in enumerate(frames) if is_quick_stop(m)]
    assert {frames[i].arbitration_id - 0x200 for i in stops} == set(range(1, 9))
    assert not [m for m in frames[stops[0]:stops[-1]] if m.arbitration_id == 0x080], \
        "a SYNC between the quick stops of two nodes"
    latency = frames[stops[0]].timestamp - beats[-1]
    assert latency >= timeout  # not declared lost before its timeout
    assert latency < timeout + 5.0  # only a hang breaks this bound
    logger.info("heartbeat loss: quick stop %.0f ms after the last heartbeat (timeout "
                "%.0f ms)", latency * 1e3, timeout * 1e3)
    with pytest.raises(DriverError, match=r"node 6 \(arm_4"):
        d.reset_fault()
    bench.emulator.inject("clear", 6)
    assert bench.cycles_until(lambda _: not d._lost())  # node 6's heartbeat is back
    d.reset_fault()
    d.activate()
    assert healthy(bench.cycles(5))


def test_emcy_faults_with_schunk_code(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.emulator.inject("emcy", 3, code=0xFF00, schunk_code=0xDF)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_1" and fault.code == 0xFF00
    assert "SCHUNK error 0xDF (I²t)" in fault.cause
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE


def test_a_drive_fault_sends_its_emcy_before_its_statusword_shows_fault(bench: Bench) -> None:
    """A drive's error handler sends the EMCY on the event; a SYNC answered at that moment
    must not show FAULT without the EMCY before it (the daemon then names the cause)."""
    drive = bench.emulator.drive(5)
    seen: list[int] = []
    send = drive.send_emcy

    def send_and_note(code: int, register: int, manufacturer: bytes = b"") -> None:
        seen.append(drive.statusword)  # what a TPDO built now would carry
        send(code, register, manufacturer)

    drive.send_emcy = send_and_note  # type: ignore[method-assign]
    drive.fall_into_fault(0xFF00, 0xDD)
    assert len(seen) == 1 and not seen[0] & 0x0008, [hex(s) for s in seen]
    assert drive.statusword & 0x0008


def test_persistent_drive_fault_blocks_reset_until_cleared(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.emulator.inject("fault", 8, code=0x2310, schunk_code=0)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.joint == "arm_6"
    with pytest.raises(DriverError, match=r"node 8 \(arm_6\).*fault"):
        d.reset_fault()
    bench.emulator.inject("clear", 8)
    d.reset_fault()
    d.activate()
    assert d.state is LifecycleState.ACTIVE


def test_malformed_flood_is_counted_and_ignored(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.emulator.inject("flood", 4, duration=0.3)
    assert bench.cycles_until(lambda _: d.counters.malformed > 0)
    bench.cycles(25)
    assert d.state is LifecycleState.ACTIVE
    assert healthy(d.read())


def test_control_loop_stall_faults() -> None:
    b = Bench()
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.cycles(3)  # the loop runs, then stops reading: nobody calls read()
        assert wait_for(lambda: d.state is LifecycleState.FAULT)  # after ~6 cycles
        assert d.last_fault is not None and "stalled" in d.last_fault.cause
    finally:
        b.close()


def test_a_late_read_takes_the_background_cycle_instead_of_waiting() -> None:
    # The loop is 1.25 periods late: the clock has run the cycle. The late read is made
    # right after that cycle, from the clock's on_cycle hook (a read from the test thread
    # would come whenever the machine's load lets it, and the driver rightly runs a cycle
    # of its own for a read more than half a period late). A 200 ms period leaves 100 ms
    # for the hook's read against the ~8 ms a cycle takes.
    b = Bench(sync_period=0.2, commutated=True)
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.cycles(3)
        late: list[tuple[int, int, Snapshot]] = []

        def read_late() -> None:
            if not late and d.counters.background_cycles > taken_over:
                cycles = d.counters.cycles
                snap = d.read()
                late.append((cycles, d.counters.cycles, snap))

        taken_over = d.counters.background_cycles
        d.cycle.on_cycle = read_late
        assert wait_for(lambda: bool(late))
        d.cycle.on_cycle = None
        before, after, snap = late[0]
        assert after == before  # no bus cycle of its own: no wait for one
        assert healthy(snap)
        cycles = d.counters.cycles
        d.read()  # the loop's next read runs the next cycle
        assert d.counters.cycles == cycles + 1
        assert d.state is LifecycleState.ACTIVE
    finally:
        b.close()


def test_no_stall_before_the_loop_first_reads(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()  # the daemon then sets up (mlockall, telemetry) before its loop starts
    target = d.counters.background_cycles + 3 * bench.options.stall_cycles
    while d.counters.background_cycles < target:
        with d.cycle.done:
            d.cycle.done.wait(1.0)
    assert d.state is LifecycleState.ACTIVE, d.last_fault
    assert healthy(bench.cycles(3))


def test_start_in_fault_is_reset_at_startup() -> None:
    b = Bench(start_in_fault=(4, 7))
    try:
        b.driver.configure()
        b.driver.activate()
        assert all(dr.state is State.OPERATION_ENABLED for dr in b.emulator.drives)
    finally:
        b.close()


def test_profile_with_unsupported_mode_refuses_to_start() -> None:
    b = Bench()
    try:
        opts = replace(b.options, joints=tuple(
            replace(j, profile="cia402_cst") if j.name == "arm_2" else j
            for j in b.options.joints))
        specs = [replace(s, mode=DriveMode.EFFORT) if s.name == "arm_2" else s
                 for s in default_joints()]
        d: SocketCanDriver = make_driver(opts, specs, GEOMETRY)
        with pytest.raises(DriverError, match=r"node 4 \(arm_2\).*mode 10.*0x6502"):
            d.configure()
        assert d.state is LifecycleState.UNCONFIGURED
        d.shutdown()
    finally:
        b.close()


def test_profile_must_match_the_joint_mode() -> None:
    with pytest.raises(ValueError, match="arm_1"):
        make_driver(SocketCanOptions(channel="x", interface="virtual", joints=bench_bus().joints),
                    [replace(s, mode=DriveMode.VELOCITY) if s.name == "arm_1" else s
                     for s in default_joints()], GEOMETRY)


def test_every_joint_needs_a_drive_on_the_bus() -> None:
    with pytest.raises(ValueError, match=r"^socketcan.joints: no drive for robot joint\(s\) "
                                         r"wheel_r, arm_6:"):
        make_driver(SocketCanOptions(channel="x", interface="virtual", joints=tuple(
            j for j in bench_bus().joints if j.name not in ("wheel_r", "arm_6"))),
            default_joints(), GEOMETRY)


def test_a_deactivation_is_no_stalled_loop() -> None:
    # stall_cycles 1: the deactivation's walk (>= 4 background cycles: the TPDO of a SYNC
    # reports the state before that SYNC's RPDO) would fault if its cycles were a stall
    b = Bench(commutated=True)
    try:
        b.driver = d = make_driver(replace(b.options, stall_cycles=1), default_joints(),
                                   GEOMETRY)
        d.configure()
        d.activate()
        b.cycles(3)
        d.deactivate()
        assert d.state is LifecycleState.INACTIVE, d.last_fault
        assert all(dr.state is State.READY_TO_SWITCH_ON for dr in b.emulator.drives)
    finally:
        b.close()


def test_shutdown_after_a_drive_fault_disables_every_drive_and_keeps_the_fault() -> None:
    b = Bench(commutated=True)
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.emulator.inject("fault", 8, code=0x2310, schunk_code=0)
        assert b.cycles_until(lambda _: d.state is LifecycleState.FAULT)
        d.shutdown()
        states = {dr.id: dr.state for dr in b.emulator.drives}
        assert states.pop(8) is State.FAULT
        assert set(states.values()) == {State.SWITCH_ON_DISABLED}
        assert all(dr.controlword == 0 for dr in b.emulator.drives)
    finally:
        b.close()
