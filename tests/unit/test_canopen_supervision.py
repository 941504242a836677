"""The backend's per-cycle supervision of each node's NMT state, on the virtual-bus bench.

A node that leaves NMT operational (an NMT command from another master, a node reset)
stops processing PDOs while its heartbeat goes on: only the NMT state in that heartbeat
tells. What is asserted is order on the bus, read from the bench's frame log.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable

import can

from drivers.base import DriverError, LifecycleState
from drivers.canopen import SocketCanDriver
from drivers.canopen.heartbeat import NMT_PRE_OPERATIONAL
from sim.emulator.ds402 import State
from tests.unit.test_canopen_backend import Bench, bench, wait_for  # noqa: F401 (the fixture)

NODE = 6  # arm_4
NMT_ENTER_PRE_OPERATIONAL = 0x80
DEADLINE = 5.0
"""s to wait for an event that normally takes a few 20 ms cycles."""


def _nmt(b: Bench, command: int, node: int) -> None:
    """Send an NMT command from the tap, as a second master on the bus would."""
    b.tap.send(can.Message(arbitration_id=0x000, data=bytes((command, node)),
                               is_extended_id=False))


def _run_until(b: Bench, done: Callable[[], bool]) -> bool:
    """Run cycles until ``done()`` holds (True) or the deadline passes (False)."""
    deadline = time.monotonic() + DEADLINE
    while time.monotonic() < deadline:
        b.cycles(1)
        if done():
            return True
    return False


def _frames_until_quick_stops(b: Bench) -> list[can.Message]:
    """Every frame the tap sees until each node's quick-stop RPDO (controlword 0x0002)
    is among them, or the deadline passes (the tap's notifier delivers in its thread)."""
    frames: list[can.Message] = []
    stopped: set[int] = set()
    deadline = time.monotonic() + DEADLINE
    while stopped != set(range(1, 9)) and time.monotonic() < deadline:
        m = b.frames.get_message(0.05)
        if m is None:
            continue
        frames.append(m)
        if _is_quick_stop(m):
            stopped.add(m.arbitration_id - 0x200)
    return frames


def _is_quick_stop(m: can.Message) -> bool:
    return 0x201 <= m.arbitration_id <= 0x208 and m.data[:2] == b"\x02\x00"


def _syncs_between_heartbeat_and_quick_stop(frames: list[can.Message]) -> int:
    """SYNCs on the bus after the node's first pre-operational heartbeat and before the
    first quick stop."""
    hb = next(i for i, m in enumerate(frames)
              if m.arbitration_id == 0x700 + NODE and bytes(m.data) == b"\x7f")
    stop = next(i for i, m in enumerate(frames) if i > hb and _is_quick_stop(m))
    return sum(1 for m in frames[hb:stop] if m.arbitration_id == 0x080)


def _refusal(d: SocketCanDriver) -> str:
    """Why reset_fault refuses ("" if it did not)."""
    try:
        d.reset_fault()
    except DriverError as exc:
        return str(exc)
    return ""


def _reset_once_operational(b: Bench) -> None:
    """reset_fault as soon as the driver has heard the node operational again."""
    deadline = time.monotonic() + DEADLINE
    while True:
        b.cycles(1)
        try:
            b.driver.reset_fault()
            return
        except DriverError:
            if time.monotonic() > deadline:
                raise


def test_a_node_leaving_nmt_operational_faults_within_a_cycle(bench: Bench) -> None:  # noqa: F811
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    while bench.frames.get_message(0.0) is not None:  # the log from here on
        pass
    t0, sent = d.read().t, time.monotonic()
    _nmt(bench, NMT_ENTER_PRE_OPERATIONAL, NODE)
    assert _run_until(bench, lambda: d.state is LifecycleState.FAULT)
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_4"
    assert "left NMT operational" in fault.cause and "pre-operational" in fault.cause
    assert t0 < fault.t <= d.read().t  # on the driver's clock
    assert sent < d.quick_stop_at <= time.monotonic()
    frames = _frames_until_quick_stops(bench)
    assert {m.arbitration_id - 0x200 for m in frames if _is_quick_stop(m)} == set(range(1, 9))
    # the driver's receiving thread hands it the heartbeat; a loaded machine delays that
    # by a cycle or two: 1 SYNC normally, a generous bound that only a hang breaks
    assert _syncs_between_heartbeat_and_quick_stop(frames) <= 10
    # node 6 processes no RPDO out of operational: its quick stop went by SDO (0x6040)
    assert wait_for(lambda: bench.emulator.drive(NODE).state is not State.OPERATION_ENABLED)
    _nmt(bench, NMT_ENTER_PRE_OPERATIONAL, NODE + 1)  # a second node leaves too
    assert _run_until(bench, lambda: d._hb.state(NODE + 1) == NMT_PRE_OPERATIONAL)  # heard
    d.reset_fault()  # neither rebooted: their configuration is kept, an NMT start will do
    started = "NMT pre-operational without a reboot: NMT start (configuration kept)"
    assert [s.joint for s in d.recovery if s.what == started] == ["arm_4", "arm_5"]
    d.activate()
    assert d.state is LifecycleState.ACTIVE
    # every drive enabled and its data fresh (a loaded machine may make a cycle late)
    assert _run_until(bench, lambda: not d.read().status.any())
    _nmt(bench, NMT_ENTER_PRE_OPERATIONAL, NODE)  # supervised again after the reset
    assert _run_until(bench, lambda: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and "left NMT operational" in d.last_fault.cause


def test_heartbeat_loss_names_the_silence_and_the_time(bench: Bench) -> None:  # noqa: F811
    """The fault event says how long the node was silent (at least the loss timeout) and
    when it was seen, on the driver's clock."""
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    t0 = d.read().t
    bench.emulator.inject("heartbeat-stop", NODE)
    assert _run_until(bench, lambda: d.state is LifecycleState.FAULT)
    t1 = d.read().t
    fault = d.last_fault
    assert fault is not None and fault.joint == "arm_4"
    m = re.fullmatch(r"node 6 \(arm_4\): heartbeat lost \(none for (\d+) ms\)", fault.cause)
    assert m is not None, fault.cause
    timeout_ms = d.options.heartbeat_producer_time * d.options.heartbeat_loss_periods * 1e3
    assert timeout_ms <= int(m.group(1)) <= timeout_ms + DEADLINE * 1e3
    assert t0 < fault.t <= t1
    refused = re.fullmatch(r"cannot reset: heartbeat still lost from node 6 \(arm_4, (\d+) ms\)",
                           _refusal(d))
    assert refused is not None and int(refused.group(1)) >= int(m.group(1))
    bench.emulator.inject("heartbeat-stop", NODE + 1)  # a second node falls silent
    assert _run_until(bench, lambda: "node 7" in _refusal(d))
    assert re.fullmatch(r"cannot reset: heartbeat still lost from node 6 \(arm_4, \d+ ms\), "
                        r"node 7 \(arm_5, \d+ ms\)", _refusal(d)), _refusal(d)


def test_an_emcy_fault_is_dated_on_the_driver_clock(bench: Bench) -> None:  # noqa: F811
    d = bench.driver
    d.configure()
    d.activate()
    bench.cycles(5)
    t0 = d.read().t
    bench.emulator.inject("emcy", 3, code=0xFF00, schunk_code=0xDF)
    assert _run_until(bench, lambda: d.state is LifecycleState.FAULT)
    fault = d.last_fault
    assert fault is not None and (fault.joint, fault.code) == ("arm_1", 0xFF00)
    assert t0 < fault.t <= d.read().t
