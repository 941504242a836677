"""The SocketCAN backend against the emulator process on a real vcan.

Each test records the bus (``out/can/<test>.log``) and checks the record, independently of
the driver's own counters: SYNC period, one RPDO per node per cycle, SDO before SYNC,
quick-stop controlwords after a fault, disabled drives and NMT stop at shutdown.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import SocketcanBus

from drivers.base import (
    BaseGeometry,
    DriveMode,
    DriverError,
    JointCommand,
    JointStatus,
    LifecycleState,
    Snapshot,
)
from drivers.canopen import SocketCanDriver, SocketCanOptions, make_driver
from sim.emulator.emulator import default_joints
from tests.vcan.procs import (
    NODES,
    PERIOD,
    PLANT,
    TPDO_DEADLINE,
    UML,
    EmulatorProcess,
    bus_options,
    figure,
)
from tests.vcan.record import (
    BusRecorder,
    assert_shutdown,
    frames_between_syncs,
    frames_of,
    quick_stop_window,
    sync_period_stats,
)

pytestmark = pytest.mark.vcan

BAD = JointStatus.FAULT | JointStatus.NOT_ENABLED | JointStatus.MISSING
HANG = 60.0
"""s: the bound of a latency only a hang exceeds (start-up, detection, recovery). Latencies
are recorded as figures (out/can/figures.txt), not asserted: the SYNC loop of these tests
runs in the pytest process, on a loaded machine, and under User-Mode-Linux."""


def driver_options(channel: str) -> SocketCanOptions:
    """The bench's options; under User-Mode-Linux with supervision times >= 10x the guest's
    stalls on a loaded host. There the host deschedules the whole guest for 100-300 ms at a
    time, its kernel timers included: the heartbeats (kernel-timed) then really miss on the
    wire (a false "heartbeat lost (none for 144 ms)" at the bench's 120 ms), and the
    receiving threads fall seconds behind (measured up to 7 s), beyond the SDO client's
    2 x 2 s (0x2050 "No SDO response received" with the answer in the record), and this
    process's loop misses reads (a false "control loop stalled" at 5 cycles). These tests
    check the protocol there; its times are figures."""
    opts = bus_options(channel)
    if not UML:
        return opts
    return replace(opts, heartbeat_producer_time=0.1, heartbeat_loss_periods=10.0,
                   sync_timeout_factor=60, master_heartbeat_timeout=3.0, rpdo_deadline=3.0,
                   sdo_timeout=10.0, boot_timeout=30.0, state_timeout=30.0, stall_cycles=40,
                   reset_timeout=120.0)


@pytest.fixture
def driver(channel: str) -> Iterator[SocketCanDriver]:
    d = make_driver(driver_options(channel), default_joints(), BaseGeometry(0.10, 0.50))
    yield d
    d.shutdown()


def motion(driver: SocketCanDriver, start: Snapshot, k: int) -> dict[str, JointCommand]:
    """A small sinusoid about the start pose (arm) and a slow drive (wheels)."""
    out = {}
    for i, j in enumerate(driver.joints):
        s = math.sin(2 * math.pi * 0.5 * k * PERIOD)
        if j.mode is DriveMode.POSITION:
            out[j.name] = JointCommand(position=float(start.position[i]) + 0.05 * s)
        else:
            out[j.name] = JointCommand(velocity=0.5 * s)
    return out


def run(driver: SocketCanDriver, cycles: int,
        until: Callable[[SocketCanDriver], bool] | None = None) -> list[Snapshot]:
    """Read/write ``cycles`` times (or until ``until``), commanding while ACTIVE, on an
    absolute 20 ms schedule as the daemon's loop does (late cycles are skipped, never
    caught up)."""
    snaps = [driver.read()]
    start = snaps[0]
    deadline = time.monotonic()
    for k in range(cycles):
        if driver.state is LifecycleState.ACTIVE:
            driver.write(motion(driver, start, k))
        deadline += PERIOD
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
        else:
            deadline = now
        snaps.append(driver.read())
        if until is not None and until(driver):
            break
    return snaps


def test_startup_cycle_and_shutdown(emulator_factory: Callable[..., EmulatorProcess],
                                    recorder: BusRecorder, driver: SocketCanDriver) -> None:
    emulator_factory(plant=PLANT)
    t0 = time.monotonic()
    driver.configure()
    driver.activate()
    startup = time.monotonic() - t0
    assert startup < HANG, f"start-up took {startup:.2f} s"
    # the receive buffer asked for (root may pass net.core.rmem_max): seconds of frames
    net = driver.cycle.net
    assert net is not None and isinstance(net.bus, SocketcanBus)
    granted = net.bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    assert granted == net.receive_buffer
    assert granted >= driver.options.receive_buffer or os.geteuid() != 0
    t_run = time.time()
    snaps = run(driver, 250)
    t_end = time.time()
    assert driver.state is LifecycleState.ACTIVE, driver.last_fault
    status = np.array([s.status for s in snaps[5:]])
    assert not (status & BAD).any(), f"joint status bits set: {np.unique(status)}"
    stale = float((status & JointStatus.STALE).any(axis=1).mean())
    figure(f"cycles with a STALE joint: {stale:.1%} (tpdo_deadline {TPDO_DEADLINE * 1e3:g} ms)")
    last = snaps[-1]
    assert np.all(np.isfinite(last.position))
    driver.shutdown()
    frames = recorder.stop()

    # start-up: SDO before SYNC (except the commutation check 0x2050), NMT start before SYNC
    first_sync = next(i for i, m in enumerate(frames) if m.arbitration_id == 0x80)
    nmt_start = [i for i, m in enumerate(frames) if m.arbitration_id == 0 and
                 bytes(m.data[:1]) == b"\x01"]
    assert nmt_start and nmt_start[0] < first_sync
    late_sdo = [m for m in frames[first_sync:] if 0x601 <= m.arbitration_id <= 0x67F
                and bytes(m.data[:4]) != b"\x40\x0d\x20\x01"]  # the diagnostics channel's
    assert late_sdo, "the commutation check should read 0x2050 after SYNC started"
    assert all(m.data[0] == 0x40 and bytes(m.data[1:3]) == b"\x50\x20" for m in late_sdo), \
        "only 0x2050 uploads (and 0x200D:1 ones, docs/can.md \"Diagnostics channel\") may " \
        "follow the first SYNC"
    # the cycle (while ACTIVE under the control loop): SYNC period, one RPDO per node
    everything = sync_period_stats(frames[first_sync:], PERIOD)
    stats = sync_period_stats([m for m in frames if t_run <= m.timestamp <= t_end], PERIOD)
    on_target = abs(stats.mean - PERIOD) <= 0.0002 and stats.p99_deviation <= 0.002
    figure(f"SYNC while ACTIVE: {stats} (target mean ±0.2 ms, p99 ±2 ms: "
           f"{'met' if on_target else 'missed'}); whole record incl. start-up and "
           f"shutdown: {everything}; start-up to Operation Enabled {startup:.3f} s "
           f"(target 2 s)")
    assert PERIOD / 2 <= stats.mean <= 3 * PERIOD, stats  # a hang or a runaway loop only
    for node in NODES:
        counts = frames_between_syncs(frames[first_sync:], 0x200 + node)
        assert min(counts) >= 1, f"node {node} missed its RPDO in a cycle"
    assert_shutdown(frames, NODES)  # every drive disabled, reported so, then NMT stop


FAULTS = {
    "heartbeat-stop": "heartbeat lost",
    "emcy": "EMCY 0xFF00",
    "fault": "EMCY 0xFF00",
    "silence": "heartbeat lost",
}


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_fault_detected_quick_stop_and_reset(
        kind: str, emulator_factory: Callable[..., EmulatorProcess], recorder: BusRecorder,
        driver: SocketCanDriver) -> None:
    emu = emulator_factory(plant="ideal")
    driver.configure()
    driver.activate()
    run(driver, 20)
    t_inject = time.time()
    emu.inject(f"{kind} 5")
    run(driver, round(HANG / PERIOD), until=lambda d: d.state is LifecycleState.FAULT)
    assert driver.state is LifecycleState.FAULT
    fault = driver.last_fault
    assert fault is not None
    assert fault.joint == "arm_3" and "node 5" in fault.cause and FAULTS[kind] in fault.cause, \
        fault
    snaps = run(driver, 10)
    assert snaps[-1].status[0] & JointStatus.NOT_ENABLED
    if kind == "fault":
        with pytest.raises(DriverError, match="node 5"):
            driver.reset_fault()
    emu.inject("clear 5")
    deadline = time.monotonic() + HANG
    while True:  # the heartbeat comes back within a producer period or two
        try:
            driver.reset_fault()
            break
        except DriverError:
            if time.monotonic() > deadline:
                raise
            run(driver, 2)
    assert driver.state is LifecycleState.INACTIVE
    driver.activate()
    snaps = run(driver, 20)
    assert not any((s.status & BAD).any() for s in snaps[-5:])
    driver.shutdown()
    frames = recorder.stop()
    # causality and order, from the record: the injection, then the quick stop to every
    # node, all of it before the next SYNC
    t_qs, t_next_sync, nodes = quick_stop_window(frames, NODES)
    assert t_qs > t_inject - 0.001
    assert nodes == set(NODES), f"quick stop missing for nodes {set(NODES) - nodes}"
    line = f"{kind}: quick stop on all nodes {(t_next_sync - t_qs) * 1e3:.1f} ms before " \
           f"the next SYNC"
    if kind in ("heartbeat-stop", "silence"):
        timeout = driver.options.heartbeat_producer_time * driver.options.heartbeat_loss_periods
        beats = [m.timestamp for m in frames_of(frames, 0x705) if m.timestamp < t_qs]
        latency = t_qs - beats[-1]
        line += f"; heartbeat loss detected {latency * 1e3:.1f} ms after the last heartbeat " \
                f"(timeout {timeout * 1e3:.0f} ms, target 150 ms)"
        assert latency >= timeout - 0.001, "declared lost before its timeout"
        assert latency < HANG
    figure(line)


def test_a_stalled_emulator_counts_silence_on_the_bus_not_its_own(
        emulator_factory: Callable[..., EmulatorProcess], recorder: BusRecorder,
        driver: SocketCanDriver) -> None:
    """The emulator is stopped (SIGSTOP) for 1.5x its drives' sync timeout, master
    heartbeat timeout and RPDO deadline while the driver keeps the bus running, as a loaded
    machine stalls a process. SYNC and heartbeats wait in its socket: after SIGCONT no drive
    quick-stops or faults (a real drive's timers count silence on the wire, not in a
    stalled process)."""
    emu = emulator_factory(plant="ideal")
    driver.configure()
    driver.activate()
    run(driver, 10)
    opts = driver.options
    stall = 1.5 * max(opts.sync_timeout_factor * PERIOD, opts.master_heartbeat_timeout,
                      opts.rpdo_deadline)
    t_stop = time.time()
    os.kill(emu.proc.pid, signal.SIGSTOP)
    try:
        run(driver, round(stall / PERIOD))
    finally:
        os.kill(emu.proc.pid, signal.SIGCONT)
    snaps = run(driver, round(2.0 / PERIOD))
    assert driver.state is LifecycleState.ACTIVE, driver.last_fault
    assert not (snaps[-1].status & BAD).any(), snaps[-1].status
    frames = recorder.stop()
    emcy = [f"0x{m.arbitration_id:03X} {bytes(m.data).hex()}" for m in frames
            if 0x81 <= m.arbitration_id <= 0x88 and m.timestamp > t_stop]
    assert not emcy, f"EMCY after the stall: {emcy}"
    figure(f"emulator stopped {stall:.2f} s (sync timeout "
           f"{opts.sync_timeout_factor * PERIOD:.2f} s): no quick stop, no fault")


def test_malformed_flood_is_counted_not_fatal(
        emulator_factory: Callable[..., EmulatorProcess], recorder: BusRecorder,
        driver: SocketCanDriver) -> None:
    emu = emulator_factory(plant="ideal")
    driver.configure()
    driver.activate()
    emu.inject("flood 5 duration=1.0")
    snaps = run(driver, 75)
    assert driver.state is LifecycleState.ACTIVE
    assert driver.counters.malformed > 0
    assert not (snaps[-1].status & BAD).any()
    frames = recorder.stop()
    assert len(frames_of(frames, 0x185)) > 75 + 10  # the flood is on the bus


def test_start_in_fault_is_reset_by_sdo_before_sync(
        emulator_factory: Callable[..., EmulatorProcess], recorder: BusRecorder,
        driver: SocketCanDriver) -> None:
    emulator_factory("--start-in-fault", "5", "--start-in-fault", "6", plant="ideal")
    driver.configure()
    driver.activate()
    assert not (run(driver, 10)[-1].status & BAD).any()
    frames = recorder.stop()
    first_sync = next(i for i, m in enumerate(frames) if m.arbitration_id == 0x80)
    for node in (5, 6):
        resets = [m for m in frames[:first_sync] if m.arbitration_id == 0x600 + node
                  and bytes(m.data[1:4]) == b"\x40\x60\x00" and m.data[4] == 0x80]
        assert resets, f"no fault reset of node {node} by SDO before SYNC"


def test_unsupported_mode_refuses_to_start(
        emulator_factory: Callable[..., EmulatorProcess], channel: str) -> None:
    emulator_factory(plant="ideal")
    opts = driver_options(channel)
    joints = tuple(replace(j, profile="cia402_csv") if j.name == "arm_1" else j
                   for j in opts.joints)
    specs = [replace(s, mode=DriveMode.VELOCITY) if s.name == "arm_1" else s
             for s in default_joints()]
    d = make_driver(replace(opts, joints=joints), specs, BaseGeometry(0.1, 0.5))
    try:
        with pytest.raises(DriverError, match=r"node 3 \(arm_1\).*mode 9.*0x6502"):
            d.configure()
    finally:
        d.shutdown()
