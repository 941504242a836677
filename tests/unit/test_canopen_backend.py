"""SocketCanDriver against the in-process emulator on python-can's ``virtual`` bus.

Protocol logic only: the SocketCAN path itself is tested on a real vcan (tests/vcan).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest

from drivers.base import (
    BaseGeometry,
    DriveMode,
    DriverError,
    JointCommand,
    LifecycleState,
)
from drivers.canopen import SocketCanDriver, SocketCanOptions, make_driver
from drivers.canopen.cia402 import State
from sim.emulator.emulator import Emulator, EmulatorOptions, default_joints

_channels = itertools.count()
GEOMETRY = BaseGeometry(0.10, 0.50)


class Bench:
    """An emulator and a driver on one private virtual channel, plus a frame log."""

    def __init__(self, **emulator: object) -> None:
        self.channel = f"wmmd-unit-{next(_channels)}"
        # margins for a shared machine (the process was once seen stalled for 148 ms, which
        # the default 6 x 20 ms sync timeout turned into a quick stop): protocol, not timing
        self.options = SocketCanOptions(channel=self.channel, interface="virtual",
                                        sync_timeout_factor=20, state_timeout=3.0)
        self.emulator = Emulator(EmulatorOptions(bus=self.options, plant="ideal",
                                                 **emulator))  # type: ignore[arg-type]
        self.emulator.start(can.Bus(interface="virtual", channel=self.channel))
        self.tap = can.Bus(interface="virtual", channel=self.channel)
        self.frames = can.BufferedReader()
        self.notifier = can.Notifier(self.tap, [self.frames], timeout=0.05)
        self.driver = make_driver(self.options, default_joints(), GEOMETRY)

    def messages(self) -> list[can.Message]:
        out = []
        while (m := self.frames.get_message(0.0)) is not None:
            out.append(m)
        return out

    def quick_stops(self, nodes: set[int], timeout: float = 2.0) -> set[int]:
        """Nodes whose quick-stop RPDO (controlword 0x0002) the tap has seen, waiting up
        to ``timeout`` s for all of ``nodes`` (the tap's notifier delivers in its thread)."""
        seen: set[int] = set()
        deadline = time.monotonic() + timeout
        while not nodes <= seen and time.monotonic() < deadline:
            m = self.frames.get_message(0.05)
            if m is not None and 0x201 <= m.arbitration_id <= 0x208 and \
                    m.data[:2] == b"\x02\x00":
                seen.add(m.arbitration_id - 0x200)
        return seen

    def cycles(self, n: int, until: object = None) -> None:
        d = self.driver
        for _ in range(n):
            if d.state is LifecycleState.ACTIVE:
                d.write({j.name: JointCommand(position=0.1) if j.mode is DriveMode.POSITION
                         else JointCommand(velocity=0.2) for j in d.joints})
            d.read()
            if callable(until) and until():
                return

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
    bench.cycles(40)
    snap = d.read()
    assert not snap.status.any()
    arm = [i for i, j in enumerate(d.joints) if j.mode is DriveMode.POSITION]
    assert abs(snap.position[arm] - 0.1).max() < 0.01
    assert abs(snap.velocity[0] - 0.2) < 0.02
    d.shutdown()
    assert all(dr.state is State.SWITCH_ON_DISABLED for dr in bench.emulator.drives)
    assert all(dr.local.nmt.state == "STOPPED" for dr in bench.emulator.drives)
    d.shutdown()  # idempotent


def test_heartbeat_loss_quick_stops_every_drive_and_recovers(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    bench.messages()
    bench.emulator.inject("heartbeat-stop", 6)
    t0 = time.monotonic()
    bench.cycles(30, until=lambda: d.state is LifecycleState.FAULT)
    assert d.state is LifecycleState.FAULT
    assert d.quick_stop_at - t0 < 0.150 + 0.040  # the last heartbeat ≤ 40 ms before t0
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_4" and "node 6" in fault.cause
    assert fault.code == 0x8130
    assert bench.quick_stops(set(range(1, 9))) == set(range(1, 9))
    with pytest.raises(DriverError, match=r"node 6 \(arm_4"):
        d.reset_fault()
    bench.emulator.inject("clear", 6)
    bench.cycles(5)
    d.reset_fault()
    d.activate()
    bench.cycles(5)
    assert not d.read().status.any()


def test_emcy_faults_with_schunk_code(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.emulator.inject("emcy", 3, code=0xFF00, schunk_code=0xDF)
    bench.cycles(10, until=lambda: d.state is LifecycleState.FAULT)
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_1" and fault.code == 0xFF00
    assert "SCHUNK error 0xDF (I²t)" in fault.cause
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE


def test_persistent_drive_fault_blocks_reset_until_cleared(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.emulator.inject("fault", 8, code=0x2310, schunk_code=0)
    bench.cycles(10, until=lambda: d.state is LifecycleState.FAULT)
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
    bench.cycles(25)
    assert d.state is LifecycleState.ACTIVE
    assert d.counters.malformed > 0
    assert not d.read().status.any()


def test_control_loop_stall_faults() -> None:
    b = Bench()
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.cycles(3)  # the loop runs, then stops reading
        deadline = time.monotonic() + 1.0
        while d.state is LifecycleState.ACTIVE and time.monotonic() < deadline:
            time.sleep(0.02)  # the control loop is "stalled": nobody calls read()
        assert d.state is LifecycleState.FAULT
        assert d.last_fault is not None and "stalled" in d.last_fault.cause
    finally:
        b.close()


def test_a_late_read_takes_the_background_cycle_instead_of_waiting(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    period = bench.options.sync_period
    taken_over = d.counters.background_cycles
    with d._cycle_done:  # the clock's next cycle: the loop is 1.25 periods late
        d._cycle_done.wait(2.0)
    assert d.counters.background_cycles == taken_over + 1
    cycles = d.counters.cycles
    t0 = time.monotonic()
    snap = d.read()
    assert time.monotonic() - t0 < 0.25 * period  # no bus cycle, no wait
    assert d.counters.cycles == cycles
    assert not snap.status.any()
    d.read()  # the next read runs the next cycle
    assert d.counters.cycles == cycles + 1
    assert d.state is LifecycleState.ACTIVE


def test_no_stall_before_the_loop_first_reads(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()  # the daemon then sets up (mlockall, telemetry) before its loop starts
    target = d.counters.background_cycles + 3 * bench.options.stall_cycles
    while d.counters.background_cycles < target:
        with d._cycle_done:
            d._cycle_done.wait(1.0)
    assert d.state is LifecycleState.ACTIVE, d.last_fault
    bench.cycles(3)
    assert not d.read().status.any()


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
        make_driver(SocketCanOptions(channel="x", interface="virtual"),
                    [replace(s, mode=DriveMode.VELOCITY) if s.name == "arm_1" else s
                     for s in default_joints()], GEOMETRY)
