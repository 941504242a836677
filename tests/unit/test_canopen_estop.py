"""The E-stop chain: every drive's power stage cut at once (the emulator's ``sto``), one
FAULT naming every node, the reset refused while the cut holds, one reset after the release
bringing every drive back without commutation. Against the in-process emulator on
python-can's ``virtual`` bus (see test_canopen_backend.py)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import can
import numpy as np
import pytest

from drivers.base import DriveMode, DriverError, LifecycleState
from sim.emulator.ds402 import State
from tests.unit.test_canopen_backend import Bench, healthy, is_quick_stop
from tests.unit.test_canopen_stop_on_loss import SDO_REQUEST, drain
from wmmd.build import build_app
from wmmd.options import load_config
from wmmd.states import DaemonState

ROOT = Path(__file__).resolve().parents[2]
NODES = list(range(1, 9))
LWA4_CUT = "EMCY 0x3222 (DC link under-voltage No.2), register 0x05, SCHUNK error 0x74 " \
           "(motor voltage low)"
WHEEL_STO = "EMCY 0x5441 (brake / safety input), register 0x01"
HANG = 10
"""Cycles between the cut and the FAULT that only a hang exceeds (normally 0 or 1)."""


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench(commutated=True)
    yield b
    b.close()


def details_request(m: can.Message) -> bool:
    """The diagnostics channel's upload of a faulted module's 0x200B (not the reset's)."""
    return bytes(m.data[:3]) == b"\x40\x0b\x20"


def named_once_each(cause: str) -> dict[int, str]:
    """Node ID -> what it reported, from a fault's cause (each node exactly once)."""
    parts = cause.split("; ")
    nodes = [int(p.split()[1]) for p in parts]
    assert sorted(nodes) == NODES, cause
    return dict(zip(nodes, parts, strict=True))


def test_an_estop_of_every_drive_is_one_fault_naming_every_node_and_one_reset_after_it(
        bench: Bench) -> None:
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    drain(bench)
    cut_at = d.counters.cycles
    bench.emulator.inject_all("sto", NODES)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.counters.cycles - cut_at <= HANG
    fault = d.last_fault
    assert fault is not None and fault.joint == "", fault
    reports = named_once_each(fault.cause)
    assert reports == {n: f"node {n} {WHEEL_STO if n <= 2 else LWA4_CUT}" for n in NODES}
    assert fault.code == 0x5441  # node 1's, the first
    # every drive quick-stopped at once: the eight RPDOs with 0x0002 before the next SYNC
    frames = bench.frames_until_quick_stop(set(NODES))
    stops = [i for i, m in enumerate(frames) if is_quick_stop(m)]
    assert {frames[i].arbitration_id - 0x200 for i in stops[:8]} == set(NODES)
    assert not [m for m in frames[stops[0]:stops[7]] if m.arbitration_id == 0x080]
    assert bench.cycles_until(lambda _: all(dr.state is State.FAULT
                                            for dr in bench.emulator.drives))
    arm = [i for i, j in enumerate(d.joints) if j.mode is DriveMode.POSITION]
    held = d.read().position[arm]

    # the cut holds: the reset is refused naming every node still in FAULT
    with pytest.raises(DriverError, match=r"^cannot reset: node 1 \(wheel_l\), node 2 "
                                          r"\(wheel_r\), node 3 \(arm_1\), .*, node 8 "
                                          r"\(arm_6\) still in fault after the fault reset "
                                          r"\(0x6041 statusword 0x0208\): its cause persists$"):
        d.reset_fault()
    assert d.state is LifecycleState.FAULT and d.cycle.stop_latch.is_set()

    # released: one reset brings every drive back, no SDO (no commutation; the diagnostics
    # channel's 0x200B uploads of the faulted modules apart), no NMT
    bench.emulator.inject_all("sto-release", NODES)
    drain(bench)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE
    assert all(dr.state is State.READY_TO_SWITCH_ON for dr in bench.emulator.drives)
    assert [s.what for s in d.recovery] == [
        "the cause is gone: every node's heartbeat heard, the bus receiving",
        "quick-stop latch lifted",
        "every drive fault-reset and shut down (ready to switch on)"]
    d.activate()
    snap = d.read()
    assert healthy(snap) and d.state is LifecycleState.ACTIVE
    np.testing.assert_allclose(snap.position[arm], held, atol=1e-3)  # positions kept
    frames = drain(bench)
    assert not [m for m in frames if (SDO_REQUEST < m.arbitration_id <= SDO_REQUEST + 127
                and not details_request(m)) or m.arbitration_id == 0]
    assert bench.cycles_until(lambda s: healthy(s) and d.state is LifecycleState.ACTIVE)


def test_an_estop_whose_reports_straddle_a_cycle_is_still_one_fault() -> None:
    """Half the drives report in one cycle, the other half right after it (their DC links
    decaying at their own rates): the quick stop goes out at the first report, and the one
    FAULT names all eight. Without the gathering it would name nodes 1-4 only."""
    b = Bench(sync_period=0.05, commutated=True)  # 50 ms: the second half is not late
    try:
        d = b.driver
        d.configure()
        d.activate()
        b.cycles(3)
        second: list[tuple[int, LifecycleState]] = []

        def then_the_rest() -> None:  # after the cycle that saw the first half
            if not second and d.cycle.stop_latch.is_set():
                second.append((d.counters.cycles, d.state))
                b.emulator.inject_all("sto", NODES[4:])

        d.cycle.on_cycle = then_the_rest
        b.emulator.inject_all("sto", NODES[:4])
        assert b.cycles_until(lambda _: d.state is LifecycleState.FAULT)
        d.cycle.on_cycle = None
        assert second, "the first half never latched the quick stop"
        latched_at, state = second[0]
        assert state is LifecycleState.ACTIVE  # quick-stopped, the fault still gathered
        assert d.counters.cycles - latched_at <= HANG
        fault = d.last_fault
        assert fault is not None and fault.joint == ""
        reports = named_once_each(fault.cause)
        assert all(reports[n] == f"node {n} {WHEEL_STO if n <= 2 else LWA4_CUT}"
                   for n in NODES[:4]), reports
        assert all("0x3222" in reports[n] or "drive reports FAULT" in reports[n]
                   for n in NODES[4:]), reports
    finally:
        b.close()


def test_one_drive_faulting_alone_is_named_with_its_joint(bench: Bench) -> None:
    """The gathering waits for the other nodes' answers to the next SYNC, then names the one
    node that reported, with its joint."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(3)
    cut_at = d.counters.cycles
    bench.emulator.inject("sto", 6)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.counters.cycles - cut_at <= HANG
    assert d.last_fault is not None and d.last_fault.joint == "arm_4"
    assert d.last_fault.cause == f"node 6 {LWA4_CUT}"
    bench.emulator.inject("sto-release", 6)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE


@pytest.mark.parametrize("on_violation", ["fault", "hold"])
def test_the_daemon_names_the_drives_fault_not_the_quick_stop_it_caused(
        on_violation: Literal["fault", "hold"]) -> None:
    """An EMCY quick-stops every drive at once; until its gathering ends (the next SYNC's
    answers) the snapshots show every drive out of operation. The daemon's FAULT names the
    EMCY's node, not "drive not enabled" (a consequence, which the safety check took for a
    finding of its own and latched first under ``on_violation: fault``)."""
    bench = Bench(commutated=True)
    bench.driver.shutdown()
    cfg = load_config(ROOT / "config" / "wmmd-vcan.yaml")
    cfg = dataclasses.replace(
        cfg, socketcan=dataclasses.replace(bench.options, joints=cfg.socketcan.joints),
        safety=dataclasses.replace(cfg.safety, on_violation=on_violation))
    app = build_app(cfg)
    try:
        app.daemon.start()
        app.loop.run(max_cycles=5)
        assert app.daemon.state is DaemonState.HOLD
        bench.emulator.inject("emcy", 5)
        app.loop.run(max_cycles=5 + HANG)
        assert app.daemon.state is DaemonState.FAULT, app.daemon.sm.reason
        assert "node 5" in app.daemon.sm.reason and "EMCY 0xFF00" in app.daemon.sm.reason, \
            app.daemon.sm.reason
        assert app.daemon.last_violation is None
    finally:
        app.daemon.close()
        bench.close()
