"""A faulted LWA4 module's detailed error (0x200B:1 ``detail``, 0x200B:3 ``line``), read
once by the diagnostics channel after the module reports FAULT: against the in-process
emulator on python-can's virtual bus (its 0x200B: the fault's error code and the cause's
number, docs/emulator.md), and the channel's rules on a recorded bus (no second request
while one is pending, none during a reset, the answer matched to the object asked for).
"""

from __future__ import annotations

import dataclasses
import itertools
import struct
import threading
from collections.abc import Iterator
from typing import Any

import can
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.base import LifecycleState, Notice
from drivers.canopen.cia402 import State
from drivers.canopen.diagnostics import LATE_ANSWER, DiagnosticsChannel
from drivers.canopen.node import DriveNode
from sim.emulator import device
from sim.emulator.emulator import default_joints
from tests.unit.test_canopen_backend import bench_options, wait_for
from tests.unit.test_canopen_diagnostics import (
    FAST,
    LWA4,
    PERIOD,
    DiagBench,
    requests_between_syncs,
)

ARM_3 = 5
DETAILS = {1: b"\x0b\x20\x01", 3: b"\x0b\x20\x03"}
"""0x200B:1 and :3 as an SDO request names them (index little-endian, sub)."""
SLOW = dataclasses.replace(FAST, interval=5.0)
"""Temperatures once a module every 5 s: the details' requests stand out in the log."""


@pytest.fixture
def bench() -> Iterator[DiagBench]:
    b = DiagBench(SLOW)
    b.driver.configure()
    b.driver.activate()
    yield b
    b.close()


def details_requests(frames: list[can.Message], node: int) -> list[int]:
    """The 0x200B subs asked of ``node``, in order."""
    return [sub for m in frames if m.arbitration_id == 0x600 + node
            for sub, name in DETAILS.items() if bytes(m.data[1:4]) == name]


def notices_until(bench: DiagBench, done: int, timeout: float = 10.0) -> list[Notice]:
    got: list[Notice] = []
    wait_for(lambda: len(got.__iadd__(bench.driver.notices())) >= done, timeout)
    return got


def log_until(bench: DiagBench, done: Any, timeout: float = 10.0) -> list[can.Message]:
    """The tap's frames from now until ``done()`` (then two cycles more)."""
    out: list[can.Message] = []
    deadline = threading.Event()

    def take() -> bool:
        while (m := bench.frames.get_message(0.0)) is not None:
            out.append(m)
        return bool(done())
    while bench.frames.get_message(0.0) is not None:
        pass
    assert wait_for(take, timeout)
    deadline.wait(2 * PERIOD)
    take()
    return out


def details(bench: DiagBench, joint: str = "arm_3") -> dict[str, Any] | None:
    out = bench.drives()[joint]["error_details"]
    assert out is None or isinstance(out, dict)
    return out


def complete(bench: DiagBench, joint: str = "arm_3") -> bool:
    d = details(bench, joint)
    return d is not None and bool(d["complete"])


def test_a_faulted_module_reports_its_error_details_once(bench: DiagBench) -> None:
    assert details(bench) is None  # no fault yet
    cycles = bench.driver.counters.cycles
    bench.emulator.inject("fault", ARM_3, code=0x4310, persistent=True)
    frames = log_until(bench, lambda: complete(bench))
    assert bench.driver.state is LifecycleState.FAULT  # read in the driver's FAULT
    assert bench.driver.counters.cycles - cycles <= 30  # within a few cycles
    notice, = notices_until(bench, 1)
    assert (notice.joint, notice.hold) == ("arm_3", False)
    assert notice.message == "node 5 (arm_3): error details 0x200B: detail 17168, line 100"
    got = details(bench)
    assert got is not None
    assert (got["detail"], got["line"], got["unread"]) == (float(0x4310), 100, {})
    assert details_requests(frames, ARM_3) == [1, 3]
    assert all(details(bench, f"arm_{n - 2}") is None for n in LWA4 if n != ARM_3)
    assert details_requests(bench.log(1.0), ARM_3) == []  # ~50 cycles in FAULT
    bench.cycles(25)  # the control loop's cycles alike
    assert details_requests(bench.log(0.5), ARM_3) == []
    assert bench.driver.notices() == []


def test_asked_again_after_a_reset_and_a_new_fault(bench: DiagBench) -> None:
    bench.emulator.inject("fault", ARM_3, code=0x4310, persistent=False)
    assert wait_for(lambda: complete(bench))
    notices_until(bench, 1)
    bench.driver.reset_fault()
    assert bench.driver.state is LifecycleState.INACTIVE
    assert details(bench) is not None  # the last fault's, kept after its reset
    bench.driver.activate()
    bench.emulator.inject("sto", ARM_3)  # another cause, another code and line
    frames = log_until(bench, lambda: complete(bench) and (details(bench) or {})["line"] == 110)
    notice, = notices_until(bench, 1)
    assert notice.message == "node 5 (arm_3): error details 0x200B: detail 12834, line 110"
    assert details_requests(frames, ARM_3) == [1, 3]


def test_an_estop_of_every_module_reads_each_once_one_request_a_cycle(
        bench: DiagBench) -> None:
    bench.emulator.inject_all("sto", LWA4)
    frames = log_until(bench, lambda: all(complete(bench, f"arm_{n - 2}") for n in LWA4))
    assert max(requests_between_syncs(frames)) == 1
    for n in LWA4:
        assert details_requests(frames, n) == [1, 3], n
        got = details(bench, f"arm_{n - 2}")
        assert got is not None and (got["detail"], got["line"]) == (float(0x3222), 110)
    assert len(notices_until(bench, len(LWA4))) == len(LWA4)


def test_a_module_in_fault_at_power_on_has_its_details_read_before_its_reset() -> None:
    """The start-up resets a module found in FAULT before SYNC starts, so the channel never
    sees that fault: the start-up reads its 0x200B first (the emulator's for a power-on
    fault: the brake's code 0x5441 and line 300) and reports it as the channel would."""
    b = DiagBench(SLOW, start_in_fault=(ARM_3,))
    try:
        b.driver.configure()
        got = details(b)
        assert got is not None and got["complete"]
        assert (got["detail"], got["line"], got["unread"]) == (float(0x5441), 300, {})
        notice, = notices_until(b, 1)
        assert (notice.joint, notice.hold) == ("arm_3", False)
        assert notice.message == "node 5 (arm_3): error details 0x200B: detail 21569, line 300"
        assert all(details(b, f"arm_{n - 2}") is None for n in LWA4 if n != ARM_3)
        b.driver.activate()
        assert b.driver.state is LifecycleState.ACTIVE
        assert details_requests(b.log(0.5), ARM_3) == []  # not asked again by the channel
    finally:
        b.close()


def test_a_module_refusing_0x200b_is_reported_not_supported(
        bench: DiagBench, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: object, sub: int) -> None:
        raise SdoAbortedError(0x06020000)  # object does not exist in the dictionary
    monkeypatch.setattr(device.ErrorDetails, "value", refuse)
    bench.emulator.inject("fault", ARM_3)
    assert wait_for(lambda: complete(bench))
    notice, = notices_until(bench, 1)
    assert notice.message == ("node 5 (arm_3): error details 0x200B: not supported "
                              "(SDO abort 0x06020000)")
    got = details(bench)
    assert got is not None and (got["detail"], got["line"]) == (None, None)
    assert got["unread"] == {"detail": "not supported (SDO abort 0x06020000)",
                             "line": "not supported (SDO abort 0x06020000)"}
    assert bench.driver.state is LifecycleState.FAULT  # nothing raised, nothing else


def test_a_module_in_fault_at_power_on_refusing_0x200b_still_starts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: object, sub: int) -> None:
        raise SdoAbortedError(0x06020000)
    monkeypatch.setattr(device.ErrorDetails, "value", refuse)
    b = DiagBench(SLOW, start_in_fault=(ARM_3,))
    try:
        b.driver.configure()
        notice, = notices_until(b, 1)
        assert notice.message == ("node 5 (arm_3): error details 0x200B: not supported "
                                  "(SDO abort 0x06020000)")
        b.driver.activate()
        assert b.driver.state is LifecycleState.ACTIVE
    finally:
        b.close()


DELAY = 0.1
"""s an SDO answer of the slow module takes: five periods, so that each lands after its
sub was given up (a late answer within a retry's slack would be taken: the same object)."""


def delay_sdo(bench: DiagBench, node: int) -> None:
    """The module's SDO server answers every request ``DELAY`` s late (its heartbeat and
    PDOs on time)."""
    sdo = bench.emulator.drive(node).local.sdo
    bench.emulator.network.unsubscribe(sdo.rx_cobid, sdo.on_request)

    def later(can_id: int, data: bytearray, timestamp: float) -> None:
        threading.Timer(DELAY, sdo.on_request, (can_id, bytes(data), timestamp)).start()
    bench.emulator.network.subscribe(sdo.rx_cobid, later)


def test_a_late_answer_never_delays_sync(bench: DiagBench) -> None:
    delay_sdo(bench, ARM_3)
    bench.emulator.inject("fault", ARM_3)
    frames = log_until(bench, lambda: complete(bench))
    asked = [i for i, m in enumerate(frames) if m.arbitration_id == 0x600 + ARM_3]
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == 0x080]
    gaps = [frames[b].timestamp - frames[a].timestamp for a, b in itertools.pairwise(syncs)
            if any(a < i < b for i in asked)]  # the SYNC after each request
    assert len(gaps) == 6, gaps  # each sub asked 3 times, none answered in its slack
    assert sum(g >= 2.5 * PERIOD for g in gaps) <= 1, gaps  # waiting: every one 120 ms
    got = details(bench)
    assert got is not None and got["unread"] == {"detail": "no answer (3 requests)",
                                                 "line": "no answer (3 requests)"}
    notice, = notices_until(bench, 1)
    assert notice.message.endswith("0x200B: no answer (3 requests)")


# -- the channel's rules, frame by frame (no bus) --------------------------------------
class Clock:
    """The channel's clock: monotonic s set by the test; stamps are already monotonic."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def convert(self, stamp: float) -> float:
        return stamp


class Net:
    """Records the frames sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, can_id: int, data: bytes) -> None:
        self.sent.append((can_id, data))


def channel(state: list[str]) -> tuple[DiagnosticsChannel, Clock]:
    """The channel over the bench's nodes, node 5 in FAULT; ``state[0]``: "running"
    (INACTIVE or ACTIVE), "faulted" (FAULT) or "off" (UNCONFIGURED)."""
    options = bench_options("unused", PERIOD)
    nodes = [DriveNode(options.joint(j.name), j, options) for j in default_joints()]
    clock = Clock()
    ch = DiagnosticsChannel(nodes, SLOW, PERIOD, clock,  # type: ignore[arg-type]
                            lambda: state[0] == "running", lambda: state[0] != "off",
                            lambda: clock.t)
    for d in ch.drives:
        d.due = 1e9  # no temperature due: the details alone
    next(n for n in nodes if n.id == ARM_3).state = State.FAULT
    return ch, clock


def answer(sub: int, payload: bytes) -> bytearray:
    """An expedited upload answer of 0x200B ``sub``."""
    size = len(payload)
    return bytearray(struct.pack("<BHB", 0x43 | (4 - size) << 2, 0x200B, sub)
                     + payload.ljust(4, b"\0"))


def test_one_request_while_pending_each_answer_matched_to_its_object() -> None:
    state = ["faulted"]
    ch, clock = channel(state)
    net = Net()
    ch.kick(net, sync_time=clock.t)  # type: ignore[arg-type]
    assert net.sent == [(0x605, b"\x40\x0b\x20\x01\0\0\0\0")]
    clock.t += 0.001
    ch.kick(net, sync_time=clock.t - 0.001)  # type: ignore[arg-type]
    assert len(net.sent) == 1  # the exchange is pending: nothing more in its slack
    temperature = bytearray(b"\x43\x0d\x20\x01") + struct.pack("<f", 30.0)
    ch.on_response(0x585, temperature, clock.t)  # the library's, another object
    ch.on_response(0x585, answer(3, struct.pack("<H", 7)), clock.t)  # not what was asked
    ch.on_response(0x585, answer(1, struct.pack("<f", 2.5)), clock.t)
    clock.t += 0.02
    ch.kick(net, sync_time=clock.t - 0.001)  # type: ignore[arg-type]
    assert net.sent[-1] == (0x605, b"\x40\x0b\x20\x03\0\0\0\0")
    ch.on_response(0x585, answer(3, struct.pack("<H", 412)), clock.t)
    clock.t += 0.02
    ch.kick(net, sync_time=clock.t - 0.001)  # type: ignore[arg-type]
    assert len(net.sent) == 2  # done: not asked again for this fault
    notice, = ch.notices
    assert notice.message == "node 5 (arm_3): error details 0x200B: detail 2.5, line 412"


def test_nothing_is_asked_during_a_reset_or_before_the_start_up_is_done() -> None:
    state = ["off"]  # UNCONFIGURED: the start-up's SDO
    ch, clock = channel(state)
    net = Net()
    ch.kick(net, sync_time=clock.t)  # type: ignore[arg-type]
    assert net.sent == []
    state[0] = "faulted"
    ch.resetting = True
    for _ in range(3):
        clock.t += 0.02
        ch.kick(net, sync_time=clock.t - 0.001)  # type: ignore[arg-type]
    assert net.sent == []
    ch.resetting = False
    clock.t += 0.02
    ch.kick(net, sync_time=clock.t - 0.001)  # type: ignore[arg-type]
    assert [cob for cob, _ in net.sent] == [0x605]
    assert not ch.idle


def test_no_request_without_the_slack() -> None:
    ch, clock = channel(["faulted"])
    net = Net()
    ch.kick(net, sync_time=clock.t - PERIOD + 0.005)  # type: ignore[arg-type]
    assert net.sent == [] and ch.no_slack == 1


def test_a_reset_waits_for_an_answer_that_may_still_come() -> None:
    """``idle`` (what a reset waits for before the nodes' own SDO): no exchange pending, and
    none unanswered within the last ``LATE_ANSWER`` s."""
    ch, clock = channel(["faulted"])
    net = Net()
    ch.kick(net, sync_time=clock.t)  # type: ignore[arg-type]
    assert not ch.idle  # pending
    clock.t += PERIOD
    ch.resetting = True
    ch.kick(net, sync_time=clock.t)  # type: ignore[arg-type]  # its slack over, no answer
    assert len(net.sent) == 1 and not ch.idle
    clock.t += LATE_ANSWER
    assert ch.idle
