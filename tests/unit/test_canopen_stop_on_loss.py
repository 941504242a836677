"""Every drive stops on its own when the master is gone, and every state change of every
drive is seen: the master's heartbeat from the cycle, the stop-on-loss objects written at
start-up (and a drive accepting none refused), faults named within a cycle. Against the
in-process emulator on python-can's ``virtual`` bus (see test_canopen_backend.py)."""

from __future__ import annotations

import itertools
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import can
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.base import DriverError, FaultKind, LifecycleState
from drivers.canopen import SocketCanDriver, SocketCanOptions, cycle, make_driver, od
from drivers.canopen.network import NMT_PRE_OPERATIONAL, NMT_START, NMT_STOP
from sim.emulator.dictionary import EXT_COMMUTATION_DONE
from sim.emulator.ds402 import State
from sim.emulator.emulator import bench_bus, default_joints
from tests.unit.test_canopen_backend import GEOMETRY, WAIT, Bench, healthy, wait_for

MASTER_HEARTBEAT = 0x700 + 127
SYNC = 0x080
SDO_REQUEST = 0x600
EXPEDITED = {0x2F: 1, 0x2B: 2, 0x27: 3, 0x23: 4}
"""Command byte of an expedited SDO download request: its data size."""


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench(commutated=True)
    yield b
    b.close()


def driver(b: Bench, **options: object) -> SocketCanDriver:
    """A driver on the bench with ``options`` changed (the bench closes it)."""
    b.driver.shutdown()
    b.driver = make_driver(replace(b.options, **options), default_joints(),  # type: ignore[arg-type]
                           GEOMETRY)
    return b.driver


def drain(b: Bench) -> list[can.Message]:
    """The tap's frames so far."""
    out = []
    while (m := b.frames.get_message(0.0)) is not None:
        out.append(m)
    return out


def frames_until(b: Bench, last: Callable[[can.Message], bool], what: str,
                 timeout: float = 10.0) -> list[can.Message]:
    """The tap's frames up to the first one ``last`` holds for (waiting up to ``timeout``
    s: the tap's notifier delivers in its thread)."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = b.frames.get_message(0.05)
        if m is not None:
            out.append(m)
            if last(m):
                return out
    raise AssertionError(f"no {what} on the bus within {timeout:g} s")


def until_nmt_stop(b: Bench, timeout: float = 10.0) -> list[can.Message]:
    """The tap's frames up to the driver's last one, the NMT stop."""
    return frames_until(b, lambda m: m.arbitration_id == 0 and bytes(m.data[:1]) == b"\x02",
                        "NMT stop", timeout)


def downloads(frames: list[can.Message]) -> dict[tuple[int, int, int], int]:
    """(node, index, subindex) -> value of every expedited SDO download the master asked."""
    out = {}
    for m in frames:
        if SDO_REQUEST < m.arbitration_id <= SDO_REQUEST + 127 and m.data[0] in EXPEDITED:
            index, sub = struct.unpack_from("<HB", m.data, 1)
            raw = bytes(m.data[4:4 + EXPEDITED[m.data[0]]])
            out[(m.arbitration_id - SDO_REQUEST, index, sub)] = int.from_bytes(
                raw, "little", signed=index == od.ABORT_CONNECTION_OPTION)
    return out


def refuse(b: Bench, node_id: int, index: int, subindex: int = 0) -> None:
    """The emulated drive ``node_id`` answers a write of ``index:subindex`` with an SDO
    abort."""
    def abort(index: int, subindex: int, od: object, data: bytes) -> None:
        if (index, subindex) == refused:
            raise SdoAbortedError(0x06090030)

    refused = (index, subindex)
    b.emulator.drive(node_id).local.add_write_callback(abort)  # type: ignore[no-untyped-call]


def test_the_master_heartbeat_follows_every_sync_and_stops_with_the_cycle(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(10)
    d.shutdown()
    frames = [m for m in until_nmt_stop(bench) if m.arbitration_id in (SYNC, MASTER_HEARTBEAT)]
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == SYNC]
    assert len(syncs) >= 10
    for i in syncs:  # one heartbeat (operational) right after each SYNC, none elsewhere
        assert frames[i + 1].arbitration_id == MASTER_HEARTBEAT
        assert bytes(frames[i + 1].data) == b"\x05"
    assert len(frames) == 2 * len(syncs)
    assert frames[0].arbitration_id == SYNC  # none before the first cycle


def test_drives_stop_on_their_own_when_the_master_stops_cycling(bench: Bench) -> None:
    """The process stops cycling (hung): no SYNC, no heartbeat, no RPDO; every drive stops
    by itself (the bench's times: 1-2 s): the wheels quick-stop (0x6007 = 3), the LWA4
    modules on their SYNC timeout or their heartbeat consumer."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    d.cycle.stop_clock()  # as if the process hung: no read(), no background cycle
    drives = [bench.emulator.drive(n) for n in range(1, 9)]
    assert wait_for(lambda: not any(w.state is State.OPERATION_ENABLED for w in drives))
    stopped = (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)
    assert all(w.state in stopped for w in drives[:2]), [w.state for w in drives]


def test_startup_writes_the_stop_on_loss_objects_and_logs_what_each_drive_accepted(
        bench: Bench, caplog: pytest.LogCaptureFixture) -> None:
    d = bench.driver
    with caplog.at_level(logging.INFO, logger="drivers.canopen"):
        d.configure()
    o = bench.options
    asked = downloads(drain(bench))
    consumer = (127 << 16) | round(o.master_heartbeat_timeout * 1000)
    for node in range(1, 9):
        assert asked[(node, od.CONSUMER_HEARTBEAT, 1)] == consumer
        assert asked[(node, od.ABORT_CONNECTION_OPTION, 0)] == od.ABORT_QUICK_STOP
        assert asked[(node, od.RPDO_COMM, od.RPDO_EVENT_TIMER)] == round(o.rpdo_deadline * 1e3)
        assert ((node, od.SYNC_TIMEOUT_FACTOR, 0) in asked) is (node >= 3)
        assert asked[(node, od.QUICK_STOP_OPTION, 0)] == od.QUICK_STOP_THEN_DISABLED
    assert asked[(3, od.SYNC_TIMEOUT_FACTOR, 0)] == o.sync_timeout_factor
    drive = bench.emulator.drive(1)  # a wheel drive offers everything, keeps what was written
    assert drive.value(od.ABORT_CONNECTION_OPTION) == od.ABORT_QUICK_STOP
    assert drive.value(od.RPDO_COMM, od.RPDO_EVENT_TIMER) == round(o.rpdo_deadline * 1e3)
    said = {r.getMessage() for r in caplog.records}
    on_loss = "stops on its own when the master is gone: "
    assert f"node 1 (wheel_l) {on_loss}heartbeat consumer 0x1016 (reaction: quick stop, " \
           "0x6007 = 3), RPDO deadline 0x1400 sub5" in said
    assert f"node 2 (wheel_r) {on_loss}heartbeat consumer 0x1016 (reaction: quick stop, " \
           "0x6007 = 3), RPDO deadline 0x1400 sub5" in said
    assert f"node 3 (arm_1) {on_loss}heartbeat consumer 0x1016 (reaction: the drive's own, " \
           "0x6007 not offered), SYNC timeout 0x200E" in said
    assert d.state is LifecycleState.INACTIVE


def test_a_drive_accepting_no_stop_on_loss_object_is_refused(bench: Bench) -> None:
    refuse(bench, 2, od.CONSUMER_HEARTBEAT, 1)
    refuse(bench, 2, od.RPDO_COMM, od.RPDO_EVENT_TIMER)
    d = bench.driver
    with pytest.raises(DriverError, match=r"^node 2 \(wheel_r\): accepted none of the "
                                          r"objects that stop a drive on its own"):
        d.configure()
    assert d.state is LifecycleState.UNCONFIGURED


def test_unsupervised_drives_run_only_when_allowed_with_a_warning_each(
        bench: Bench, caplog: pytest.LogCaptureFixture) -> None:
    off = {"master_heartbeat_timeout": 0.0, "sync_timeout_factor": 0, "rpdo_deadline": 0.0}
    d = driver(bench, **off)
    with pytest.raises(DriverError, match=r"^node 1 \(wheel_l\), node 2 \(wheel_r\), node 3 "
                                          r"\(arm_1\), .*, node 8 \(arm_6\): accepted none.*"
                                          r"refusing to enable them"):
        d.configure()
    d = driver(bench, allow_unsupervised_drives=True, **off)
    with caplog.at_level(logging.WARNING, logger="drivers.canopen"):
        d.configure()
    assert d.state is LifecycleState.INACTIVE
    warned = [r.getMessage() for r in caplog.records
              if r.levelno == logging.WARNING and "accepted none" in r.getMessage()]
    assert [w.split(" (")[0] for w in warned] == [f"node {n}" for n in range(1, 9)]


def test_a_drive_leaving_operation_enabled_faults_and_two_make_one_event(
        bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)

    dropped: list[int] = []

    def both_drop() -> bool:
        """Both drives drop out between two SYNCs: under the cycle's lock (no SYNC goes
        out) once every drive has answered the last SYNC (its TPDOs fresh)."""
        with d.cycle.lock:
            if not d.cycle.fresh.all():
                return False
            for node in (5, 6):
                bench.emulator.drive(node).state = State.SWITCH_ON_DISABLED
            dropped.append(d.counters.cycles)
            return True

    assert bench.cycles_until(lambda _: both_drop())
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    # the next cycle normally; a bound that only a hang breaks (a TPDO may come late)
    assert d.counters.cycles - dropped[0] <= 10
    fault = d.last_fault
    assert fault is not None and fault.joint == "", fault  # several: the cause names each
    assert fault.cause == (
        "node 5 (arm_3): left Operation Enabled, now switch on disabled (0x6041 statusword "
        "0x0240); node 6 (arm_4): left Operation Enabled, now switch on disabled (0x6041 "
        "statusword 0x0240)")


def test_a_node_that_rebooted_faults_though_it_is_operational_again(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    for state in (b"\x00", b"\x05"):  # boot-up, then operational (it starts itself)
        bench.tap.send(can.Message(arbitration_id=0x705, data=state, is_extended_id=False))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.joint == "arm_3"
    assert d.last_fault.cause.startswith("node 5 (arm_3): booted (boot-up heartbeat)")


def reboot_and_reset(b: Bench, operational: bool) -> list[can.Message]:
    """Node 5 rebooted while the drives follow: FAULT, then one reset; the tap's frames of
    the reset."""
    d = b.driver
    b.emulator.inject("reboot", 5, operational=operational)
    assert b.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.cause.startswith("node 5 (arm_3): booted")
    assert d.last_fault.kinds == {FaultKind.REBOOT}
    drain(b)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE
    return drain(b)


@pytest.mark.parametrize("operational", [False, True], ids=["pre-operational", "operational"])
def test_one_reset_configures_a_rebooted_node_again(bench: Bench, operational: bool,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    """The reboot lost the node's configuration (the emulator's dictionary back at its
    defaults): the reset writes it again by SDO, to that node only (held pre-operational
    meanwhile), and the drives enable; after a second reboot a second reset does it again."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    for _ in range(2):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="drivers.canopen.backend"):
            frames = reboot_and_reset(bench, operational)
        asked = downloads(frames)
        assert asked[(5, od.CONSUMER_HEARTBEAT, 1)] == (
            d.options.master_node_id << 16 | round(d.options.master_heartbeat_timeout * 1e3))
        assert {node for node, _, _ in asked} == {5}
        assert [tuple(m.data) for m in frames if m.arbitration_id == 0] == [
            (NMT_PRE_OPERATIONAL, 5), (NMT_START, 5)]
        assert "reset: node 5 (arm_3) rebooted since the start-up (its configuration is " \
               "lost): configuring it again" in caplog.messages
        assert [(s.joint, s.what) for s in d.recovery] == [
            ("", "the cause is gone: every node's heartbeat heard, the bus receiving"),
            ("arm_3", "rebooted: configured again by SDO"),
            ("", "nodes [5] NMT operational, TPDOs coming"),
            ("", "quick-stop latch lifted"),
            ("", "every drive fault-reset and shut down (ready to switch on)")]
        assert all(a.t <= b.t for a, b in itertools.pairwise(d.recovery))
        d.activate()
        assert bench.cycles_until(lambda snap: healthy(snap)
                                  and d.state is LifecycleState.ACTIVE)


@pytest.mark.parametrize("name", ["master_heartbeat_timeout", "rpdo_deadline"])
def test_a_loss_timeout_within_one_cycle_is_refused(name: str) -> None:
    """The heartbeat and the RPDOs come once a cycle: a timeout not longer than the SYNC
    period would stop the drives every cycle."""
    def options(value: float) -> SocketCanOptions:
        return SocketCanOptions(channel="x", interface="virtual", sync_period=0.05,
                                joints=bench_bus().joints, **{name: value})  # type: ignore[arg-type]

    make_driver(options(0.0), default_joints(), GEOMETRY)  # off
    make_driver(options(0.06), default_joints(), GEOMETRY)
    with pytest.raises(ValueError, match=rf"socketcan.{name} \(50 ms\) must be longer"):
        make_driver(options(0.05), default_joints(), GEOMETRY)


def test_the_drives_loop_gains_are_written_where_they_may_be(bench: Bench) -> None:
    """The master writes each drive's gains (thousandths) unless they are fixed; the
    emulated drive's servo then runs on them."""
    joints = tuple(replace(j, gains=(1500.0, 45.0)) if j.node_id == 3
                   else replace(j, gains=(900.0, 20.0), write_gains=False) if j.node_id == 4
                   else j for j in bench.options.joints)
    d = driver(bench, joints=joints)
    drain(bench)
    d.configure()
    asked = downloads(drain(bench))
    assert asked[(3, od.POSITION_GAINS, 1)] == 1_500_000
    assert asked[(3, od.POSITION_GAINS, 2)] == 45_000
    assert (4, od.POSITION_GAINS, 1) not in asked and (4, od.POSITION_GAINS, 2) not in asked
    assert bench.emulator.drive(3).value(od.POSITION_GAINS, 1) == 1_500_000


def test_an_error_emcy_of_a_wheel_drive_faults_whatever_its_vendor_bytes(bench: Bench) -> None:
    """0x89 is a SCHUNK warning class only on a SCHUNK module: on the wheel drive it is that
    vendor's byte, and the EMCY an error."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    bench.tap.send(can.Message(arbitration_id=0x81, data=bytes((0x10, 0x23, 0x03, 0x89, 1, 0,
                                                                0, 0)), is_extended_id=False))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.cause.startswith("node 1 EMCY 0x2310")


def test_a_failing_receive_is_a_named_fault_and_reception_goes_on(bench: Bench) -> None:
    """python-can ends its receiving thread at the first error no listener takes: every
    frame after it would be lost for good, and each reset refused for eight heartbeat
    losses. The monitor takes the error: one named fault, reset refused while receiving
    fails, reception goes on once it works again, and reset recovers."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    net = d.cycle.net
    assert net is not None
    receive = net.bus._recv_internal
    down = threading.Event()
    down.set()

    def failing(timeout: float | None) -> tuple[can.Message | None, bool]:
        if down.is_set():
            raise can.CanOperationError("network is down")
        return receive(timeout)

    net.bus._recv_internal = failing  # type: ignore[method-assign]
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause == "CAN receive failed: network is down"
    with pytest.raises(DriverError, match=r"^cannot reset: CAN receive failing: network is "
                                          r"down$"):
        d.reset_fault()
    assert [s.what for s in d.recovery] == [
        "reset failed: cannot reset: CAN receive failing: network is down"]
    errors = net.monitor.receive_errors
    down.clear()
    assert wait_for(lambda: net.monitor.failing is None), "no frame received since"
    assert net.monitor.receive_errors >= errors > 0
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE
    d.activate()
    bench.cycles(3)
    assert d.state is LifecycleState.ACTIVE


def test_consecutive_send_errors_fault_and_reset_recovers_once_sending_works(
        bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    net = d.cycle.net
    assert net is not None and net._send is not None
    send = net._send
    full = threading.Event()
    full.set()

    def failing(can_id: int, data: bytes) -> None:
        if full.is_set():
            raise can.CanOperationError("No buffer space available")
        send(can_id, data)

    net._send = failing
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    limit = bench.options.send_error_limit
    assert d.last_fault.cause.startswith(f"{limit} consecutive send errors on "
                                         f"{bench.channel} (last: COB-ID 0x")
    assert d.last_fault.cause.endswith(": No buffer space available)")
    full.clear()
    bench.cycles(3)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE


def error_frame(error_class: int) -> can.Message:
    """A SocketCAN error frame of ``error_class`` (linux/can/error.h)."""
    return can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False,
                       data=bytes(8))


def test_bus_off_faults_and_reset_waits_for_the_controller_to_restart(bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    bench.tap.send(error_frame(0x40))  # CAN_ERR_BUSOFF
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.cause == "bus off"
    with pytest.raises(DriverError, match=rf"^cannot reset: {bench.channel} is bus-off$"):
        d.reset_fault()
    net = d.cycle.net
    assert net is not None
    bench.tap.send(error_frame(0x100))  # CAN_ERR_RESTARTED
    assert wait_for(lambda: not net.monitor.bus_off)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE


def test_a_node_rebooting_during_the_start_up_is_refused(
        bench: Bench, monkeypatch: pytest.MonkeyPatch) -> None:
    """A node that reboots once its objects are written loses them (0x1016, 0x6007, ...):
    the start-up names it instead of going on with a drive that does not stop by itself."""
    from drivers.canopen import startup

    configure_nodes = startup.configure_nodes

    def then_reboot(*args: object, **kwargs: object) -> object:
        found = configure_nodes(*args, **kwargs)  # type: ignore[arg-type]
        bench.emulator.inject("reboot", 5, operational=True)
        return found

    monkeypatch.setattr(startup, "configure_nodes", then_reboot)
    with pytest.raises(DriverError, match=r"^node 5 \(arm_3\) rebooted during the start-up "
                                          r"\(its configuration is lost\): configure again$"):
        bench.driver.configure()
    assert bench.driver.state is LifecycleState.UNCONFIGURED


def test_a_loop_that_never_reads_after_activation_is_a_stall(
        bench: Bench, monkeypatch: pytest.MonkeyPatch) -> None:
    """Activated, then no read(): the drives would hold enabled for ever on the background
    clock's cycles; after the first read's grace (0.3 s here) the driver faults."""
    monkeypatch.setattr(cycle, "FIRST_READ_GRACE", 0.3)
    d = bench.driver
    d.configure()
    d.activate()
    assert wait_for(lambda: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause.startswith("control loop stalled: no read() for ")
    assert d.last_fault.cause.endswith(" cycles since the activation")


def test_stop_times_above_the_goal_are_named_with_their_options() -> None:
    from drivers.canopen.startup import slow_stops

    bench_defaults = bench_bus()
    assert slow_stops(bench_defaults) == []  # 80 ms and 4 x 20 ms
    slow = replace(bench_defaults, master_heartbeat_timeout=1.0, sync_timeout_factor=20,
                   sync_period=0.05)
    assert slow_stops(slow) == [
        "0x1016 master heartbeat consumer (socketcan.master_heartbeat_timeout): 1000 ms, "
        "above the 100 ms goal for a drive's own stop when the master is gone",
        "LWA4 0x200E SYNC timeout (socketcan.sync_timeout_factor 20 x 50 ms): 1000 ms, "
        "above the 100 ms goal for a drive's own stop when the master is gone"]


def test_nodes_that_never_answer_fail_the_start_up_each_named(bench: Bench) -> None:
    for node in (4, 6):
        bench.emulator.inject("silence", node)
    d = driver(bench, boot_timeout=0.5, sdo_timeout=0.3)
    with pytest.raises(DriverError) as raised:
        d.configure()
    message = str(raised.value)
    assert message.startswith("start-up failed on 2 nodes: node 4 (arm_2): no SDO answer "
                              "within 0.5 s"), message
    assert "; node 6 (arm_4): no SDO answer within 0.5 s" in message


@pytest.fixture
def rebooted_uncommutated() -> Iterator[Bench]:
    """A bench of uncommutated LWA4 modules (the start-up searches on each), the drives
    following, then node 5 rebooted: FAULT, its commutation to be searched again."""
    b = Bench()
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.cycles(3)
        b.emulator.inject("reboot", 5)
        assert b.cycles_until(lambda _: d.state is LifecycleState.FAULT)
        assert not b.emulator.drive(5).ext_status & EXT_COMMUTATION_DONE
        yield b
    finally:
        b.close()


def test_a_reset_commutates_a_rebooted_lwa4_module_again(rebooted_uncommutated: Bench) -> None:
    """After a reboot an LWA4 module searches its commutation again (0x2050 bit 0 clear,
    as at power-on): the reset runs the search for that module, then the drives enable."""
    b = rebooted_uncommutated
    d = b.driver
    d.reset_fault()
    assert b.emulator.drive(5).ext_status & EXT_COMMUTATION_DONE
    d.activate()
    assert b.cycles_until(lambda snap: healthy(snap) and d.state is LifecycleState.ACTIVE)


def test_a_rebooted_wheel_drive_counts_from_zero_and_the_odometry_runs_on(
        bench: Bench) -> None:
    """A wheel drive's position restarts at its boot (an incremental encoder); the reset
    continues the joint's angle from where it was, so the odometry does not jump back."""
    d = bench.driver
    d.configure()
    d.activate()
    moved = bench.cycles(40)  # the wheels at 0.2 rad/s: about 0.16 rad
    assert moved.position[0] > 0.05 and moved.odometry.x > 0.005
    bench.emulator.inject("reboot", 1)  # wheel_l
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    # the drive counts from its boot: near 0, the wheel rolling on a little since (a cycle
    # or two of it before the fault is seen), far from the 0.16 rad it had counted
    counted = bench.emulator.drive(1).position_raw / bench.options.joints[0].position_scale
    assert abs(counted) < moved.position[0] / 4, (counted, moved.position[0])
    assert bench.cycles_until(lambda snap: abs(snap.velocity[1]) < 1e-4)  # wheel_r stopped
    at_fault = d.read()
    d.reset_fault()
    after = d.read()
    assert after.position[0] == pytest.approx(at_fault.position[0], abs=1e-3)
    assert after.odometry.x == pytest.approx(at_fault.odometry.x, abs=1e-4)
    assert after.odometry.theta == pytest.approx(at_fault.odometry.theta, abs=1e-3)
    assert [s.what for s in d.recovery if s.joint == "wheel_l"][-1].startswith(
        f"position counted from the boot again: continued at {at_fault.position[0]:.4f} rad")
    d.activate()
    turned = bench.cycles(20)
    assert turned.position[0] > after.position[0] + 0.03  # it goes on from there
    assert turned.odometry.x > after.odometry.x


def test_a_later_reset_leaves_a_reconfigured_node_alone(bench: Bench) -> None:
    """The reset that configured the rebooted node made its boot count the baseline: the
    next fault's reset sends it neither SDO nor NMT."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    reboot_and_reset(bench, operational=False)
    d.activate()
    bench.emulator.inject("disable", 4)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    bench.emulator.inject("clear", 4)
    drain(bench)
    d.reset_fault()
    frames = drain(bench)
    assert not [m for m in frames if m.arbitration_id in (0, SDO_REQUEST + 5)]


def until_sdo_quick_stop(b: Bench, node: int) -> list[can.Message]:
    """The tap's frames up to the SDO request writing the quick stop to ``node``'s 0x6040."""
    want = bytes((0x2B, 0x40, 0x60, 0x00, 0x02, 0x00, 0x00, 0x00))
    return frames_until(b, lambda m: m.arbitration_id == 0x600 + node
                        and bytes(m.data) == want, f"SDO quick stop to node {node}", WAIT)


@pytest.mark.parametrize("command", [NMT_STOP, NMT_PRE_OPERATIONAL],
                         ids=["stopped", "pre-operational"])
def test_a_node_sent_out_of_operational_is_started_again_by_the_reset(bench: Bench,
                                                                     command: int) -> None:
    """An NMT command from elsewhere (the tap here) takes node 5 out of operational without a
    reboot: FAULT naming it; its configuration is kept, so the reset sends it an NMT start
    and no SDO, and the drives enable again."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    bench.tap.send(can.Message(arbitration_id=0, data=bytes((command, 5)),
                               is_extended_id=False))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause.startswith("node 5 (arm_3): left NMT operational"), d.last_fault
    # no RPDO reaches it out of operational: its quick stop went by SDO (a stopped node sent
    # to pre-operational first, where SDO works)
    fault_frames = until_sdo_quick_stop(bench, 5)
    nmt = [tuple(m.data) for m in fault_frames if m.arbitration_id == 0 and m.data[1] == 5]
    assert nmt == ([(0x80, 5)] if command == NMT_STOP else [])
    assert bench.emulator.drive(5).state is not State.OPERATION_ENABLED
    drain(bench)
    d.reset_fault()
    frames = drain(bench)
    assert [tuple(m.data) for m in frames if m.arbitration_id == 0] == [(NMT_START, 5)]
    assert not downloads(frames)
    assert ("arm_3", f"NMT {'stopped' if command == NMT_STOP else 'pre-operational'} without "
            "a reboot: NMT start (configuration kept)") in [(s.joint, s.what) for s in d.recovery]
    d.activate()
    assert bench.cycles_until(lambda snap: healthy(snap) and d.state is LifecycleState.ACTIVE)


def test_a_failed_commutation_in_a_reset_quick_stops_again_and_the_next_reset_retries(
        rebooted_uncommutated: Bench) -> None:
    """After the latch is lifted the reset's commutation search enables the module: when it
    fails, every drive is quick-stopped again, and the module is still the next reset's."""
    b = rebooted_uncommutated
    d = b.driver
    patient = d.options
    d.options = replace(patient, commutation_timeout=0.0)
    with pytest.raises(DriverError, match=r"commutation search not done after 0 s"):
        d.reset_fault()
    assert d.state is LifecycleState.FAULT
    assert d.cycle.stop_latch.is_set()
    assert wait_for(lambda: b.emulator.drive(5).state is not State.OPERATION_ENABLED)
    d.options = patient
    drain(b)
    d.reset_fault()
    assert (5, od.CONSUMER_HEARTBEAT, 1) in downloads(drain(b))
    assert b.emulator.drive(5).ext_status & EXT_COMMUTATION_DONE
