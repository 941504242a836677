"""The gathering of one fault from several nodes (drivers/canopen/gather.py), by hand: when
it ends, and the one FaultEvent it makes."""

from __future__ import annotations

from drivers.base import FaultEvent, FaultKind
from drivers.canopen.gather import GATHER_CYCLES, Gathering
from drivers.canopen.supervision import Finding

NAMES = {1: "wheel_l", 2: "wheel_r", 3: "arm_1", 4: "arm_2"}
NODES = tuple(NAMES)
STARTED = 40
"""The cycle count when the first report came."""


def emcy(node: int, code: int = 0x3222) -> Finding:
    return Finding(node, f"node {node} EMCY 0x{code:04X}", code, FaultKind.EMCY)


def test_it_ends_a_cycle_later_once_every_node_not_named_answered() -> None:
    g = Gathering(STARTED)
    g.add([emcy(3)], 1.0)
    assert not g.complete(STARTED, NODES, NODES)  # the first report's own cycle
    assert not g.complete(STARTED + 1, (1, 2), NODES)  # node 4 did not answer its SYNC
    assert g.complete(STARTED + 1, (1, 2, 4), NODES)
    g.add([emcy(4)], 1.03)
    assert g.complete(STARTED + 1, (1, 2), NODES)  # every node answered or named
    assert not Gathering(STARTED).complete(STARTED + GATHER_CYCLES - 1, (), NODES)


def test_it_ends_after_its_cycles_whatever_is_missing() -> None:
    g = Gathering(STARTED)
    g.add([emcy(3)], 1.0)
    assert g.complete(STARTED + GATHER_CYCLES, (), NODES)


def test_it_ends_at_once_when_every_node_is_named() -> None:
    g = Gathering(STARTED)
    g.add([emcy(n) for n in NODES], 1.0)
    assert g.complete(STARTED, (), NODES)


def test_one_node_names_its_joint_several_name_none_each_node_once_first_report_first() -> None:
    g = Gathering(STARTED)
    g.add([emcy(3)], 1.0)
    emcy_only = frozenset((FaultKind.EMCY,))
    assert g.event(NAMES) == FaultEvent("arm_1", "node 3 EMCY 0x3222", 0x3222, 1.0, emcy_only)
    later = Finding(3, "node 3 (arm_1): drive reports FAULT (0x6041 statusword 0x0208)", 0x208,
                    FaultKind.DRIVE)
    g.add([later, emcy(1, 0x5441)], 1.02)
    assert g.event(NAMES) == FaultEvent(
        "", "node 3 EMCY 0x3222; node 1 EMCY 0x5441", 0x3222, 1.0, emcy_only)


def test_faults_of_the_bus_join_once_each_after_the_nodes() -> None:
    stalled, bus = frozenset((FaultKind.STALL,)), frozenset((FaultKind.BUS,))
    stall = FaultEvent("", "control loop stalled: no read() for 4 cycles", 0, 2.0, stalled)
    g = Gathering(STARTED)
    g.add_event(stall)
    assert g.event(NAMES) is stall
    g.add_event(stall)
    g.add([emcy(4)], 2.01)
    assert g.event(NAMES) == FaultEvent(
        "", "node 4 EMCY 0x3222; control loop stalled: no read() for 4 cycles", 0x3222, 2.0,
        stalled | {FaultKind.EMCY})
    g = Gathering(STARTED)
    g.add_event(stall)
    g.add_event(FaultEvent("", "bus off", 0, 2.1, bus))
    assert g.event(NAMES) == FaultEvent(
        "", "control loop stalled: no read() for 4 cycles; bus off", 0, 2.0, stalled | bus)


def test_a_shutdown_drops_the_fault_being_gathered() -> None:
    """No cycle will end a gathering once the driver is shut down: ``fault_pending`` (which
    the daemon reads to tell a fault's consequences from findings of their own) goes false."""
    from drivers.canopen import make_driver
    from sim.emulator.emulator import default_joints
    from tests.unit.test_canopen_backend import GEOMETRY, bench_options

    driver = make_driver(bench_options("wmmd-unit-gather"), default_joints(), GEOMETRY)
    driver.detected(FaultEvent("", "injected", 0, 0.0, frozenset((FaultKind.BUS,))))
    assert driver.fault_pending  # quick-stopped, gathering: no bus to send on
    driver.shutdown()
    assert not driver.fault_pending
