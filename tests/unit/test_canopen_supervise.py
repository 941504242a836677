"""Supervision frame by frame: the pure function, the heartbeat consumer's queue, and the
monotonic receive times, with hand-written frames and a hand-driven clock (no bus)."""

from __future__ import annotations

import can
import pytest

from drivers.canopen import emcy
from drivers.canopen.heartbeat import HeartbeatConsumer, HeartbeatFrame, NodeHeartbeat
from drivers.canopen.network import BusMonitor
from drivers.canopen.stamps import StampClock
from drivers.canopen.supervision import (
    BEHIND_LIMIT,
    HEARTBEAT_ERROR,
    CycleFrames,
    Expectations,
    fault_event,
    reference_time,
    sample,
    silences,
    silent,
    supervise,
)

NAMES = {3: "arm_1", 5: "arm_3", 6: "arm_4"}
TIMEOUT = 0.12
SUPERVISING = Expectations(supervising=True, enabled=False, heartbeat_timeout=TIMEOUT)
ENABLED = Expectations(supervising=True, enabled=True, heartbeat_timeout=TIMEOUT)
NOW = 100.0
HEARD = {n: NOW - 0.01 for n in NAMES}
"""Every node heard 10 ms ago."""
OPERATION_ENABLED = 0x0237
SWITCH_ON_DISABLED = 0x0250
QUICK_STOP_ACTIVE = 0x0217
FAULT = 0x0208


def frames(heartbeats: tuple[HeartbeatFrame, ...] = (), emcys: tuple[emcy.Emcy, ...] = (),
           statuswords: dict[int, int] | None = None,
           last_heard: dict[int, float] | None = None) -> CycleFrames:
    return CycleFrames(NOW, HEARD if last_heard is None else last_heard, heartbeats, emcys,
                       statuswords or {})


def causes(f: CycleFrames, expect: Expectations = SUPERVISING) -> list[str]:
    return [x.cause for x in supervise(f, expect, NAMES).findings]


class Clocks:
    """A wall clock and a monotonic clock driven by the test."""

    def __init__(self) -> None:
        self.wall_t = 1.8e9
        self.mono_t = 500.0

    def wall(self) -> float:
        return self.wall_t

    def mono(self) -> float:
        return self.mono_t

    def advance(self, dt: float) -> None:
        self.wall_t += dt
        self.mono_t += dt

    def stamp_clock(self) -> StampClock:
        return StampClock(self.wall, self.mono)


# -- the pure function ------------------------------------------------------------------
def test_a_healthy_cycle_has_no_finding() -> None:
    hb = tuple(HeartbeatFrame(n, 0x05, NOW - 0.01) for n in NAMES)
    verdict = supervise(frames(hb, statuswords=dict.fromkeys(NAMES, OPERATION_ENABLED)),
                        ENABLED, NAMES)
    assert verdict.findings == () and verdict.warnings == ()


def test_nothing_is_a_fault_while_not_supervising() -> None:
    f = frames((HeartbeatFrame(5, 0x00, NOW),), statuswords={6: FAULT}, last_heard={3: 0.0})
    assert supervise(f, Expectations(False, True, TIMEOUT), NAMES).findings == ()
    assert causes(f)  # the same frames supervised


def test_a_boot_up_frame_is_a_fault_even_when_operational_follows() -> None:
    # a drive configured to start itself: boot-up, then operational within one cycle; the
    # latest state alone (operational) would hide the reboot and its lost configuration
    hb = (HeartbeatFrame(5, 0x00, NOW - 0.008), HeartbeatFrame(5, 0x05, NOW - 0.004))
    verdict = supervise(frames(hb), SUPERVISING, NAMES)
    assert [(x.node_id, x.code) for x in verdict.findings] == [(5, 0x00)]
    assert verdict.findings[0].cause.startswith("node 5 (arm_3): booted (boot-up heartbeat)")


@pytest.mark.parametrize(("state", "name"), [(0x7F, "pre-operational"), (0x04, "stopped"),
                                             (0x33, "0x33")])
def test_any_nmt_state_but_operational_is_a_fault(state: int, name: str) -> None:
    hb = (HeartbeatFrame(6, 0x05, NOW - 0.01), HeartbeatFrame(6, state, NOW - 0.005),
          HeartbeatFrame(6, 0x05, NOW))
    assert causes(frames(hb)) == [f"node 6 (arm_4): left NMT operational (now {name})"]


def test_leaving_operation_enabled_is_a_fault_only_when_enabled_is_expected() -> None:
    f = frames(statuswords={5: SWITCH_ON_DISABLED})
    assert causes(f, ENABLED) == ["node 5 (arm_3): left Operation Enabled, now switch on "
                                  "disabled (0x6041 statusword 0x0250)"]
    assert causes(f) == []  # INACTIVE, or during the driver's own walk
    assert causes(frames(statuswords={6: QUICK_STOP_ACTIVE}), ENABLED) == [
        "node 6 (arm_4): left Operation Enabled, now quick stop active (0x6041 statusword "
        "0x0217)"]
    assert causes(frames(statuswords={6: OPERATION_ENABLED}), ENABLED) == []


def test_a_drive_in_fault_is_a_fault_whatever_is_expected() -> None:
    for expect in (SUPERVISING, ENABLED):
        verdict = supervise(frames(statuswords={3: FAULT}), expect, NAMES)
        assert [(x.node_id, x.code) for x in verdict.findings] == [(3, FAULT)]
        assert verdict.findings[0].cause == \
            "node 3 (arm_1): drive reports FAULT (0x6041 statusword 0x0208)"


def test_every_fault_emcy_is_a_fault_and_warnings_are_only_logged() -> None:
    warning = emcy.decode(3, emcy.encode(0xFF00, 0x80, bytes((0x89, 0xDF))))
    error = emcy.decode(5, emcy.encode(0x8130, 0x11))
    verdict = supervise(frames(emcys=(warning, error)), SUPERVISING, NAMES)
    assert [(x.node_id, x.code) for x in verdict.findings] == [(5, 0x8130)]
    assert verdict.warnings == (warning.describe(),)


def test_a_silent_node_is_a_fault_after_the_timeout() -> None:
    heard = HEARD | {6: NOW - TIMEOUT + 0.001}
    assert causes(frames(last_heard=heard)) == []
    heard = HEARD | {6: NOW - TIMEOUT - 0.003}
    found = supervise(frames(last_heard=heard), SUPERVISING, NAMES).findings
    assert [(x.node_id, x.code, x.cause) for x in found] == [
        (6, HEARTBEAT_ERROR, "node 6 (arm_4): heartbeat lost (none for 123 ms)")]
    assert silences(heard, NOW, TIMEOUT) == {6: pytest.approx(0.123)}


class Preempted:
    """A world where the checking thread loses the CPU for 1.5 timeouts after each of its
    reads, while the receiving thread takes a heartbeat of every node (one every 10 ms)."""

    def __init__(self) -> None:
        self.t = NOW
        self.heard = dict(HEARD)

    def _preempted(self) -> None:
        self.t += 1.5 * TIMEOUT
        self.heard = {n: self.t - 0.01 for n in HEARD}

    def reference(self) -> float:
        t = self.t
        self._preempted()
        return t

    def last_heard(self) -> dict[int, float]:
        heard = dict(self.heard)
        self._preempted()
        return heard


def test_a_thread_preempted_between_its_two_reads_sees_no_silence() -> None:
    world = Preempted()
    now, heard = sample(world.reference, world.last_heard)
    assert now == NOW and silences(heard, now, TIMEOUT) == {}
    # the other order: the heartbeats from before the preemption, the time from after it
    assert len(silences(world.last_heard(), world.reference(), TIMEOUT)) == len(NAMES)


def test_two_nodes_failing_in_one_cycle_make_one_event_naming_both() -> None:
    hb = (HeartbeatFrame(6, 0x7F, NOW),)
    found = supervise(frames(hb, statuswords={5: SWITCH_ON_DISABLED, 6: FAULT}), ENABLED,
                      NAMES).findings
    assert [x.node_id for x in found] == [6, 5]  # one finding per node, first seen first
    event = fault_event(found, NAMES, 12.5)
    assert event.joint == "" and event.t == 12.5 and event.code == 0x7F  # several: each named
    assert event.cause == ("node 6 (arm_4): left NMT operational (now pre-operational); "
                           "node 5 (arm_3): left Operation Enabled, now switch on disabled "
                           "(0x6041 statusword 0x0250)")


def test_silences_are_measured_to_the_newest_frame_while_the_receiver_is_behind() -> None:
    def no_backlog() -> bool:
        return False

    def backlog() -> bool:
        return True

    # frames arrive: measured to the newest one processed, even 0.1 s behind now
    assert reference_time(10.2, 10.1, TIMEOUT, no_backlog) == 10.1
    # nothing at all for longer than the timeout: a silent bus, measured to now
    assert reference_time(10.3, 10.1, TIMEOUT, no_backlog) == 10.3
    # ... unless frames wait in the socket: the receiving thread is behind
    assert reference_time(10.3, 10.1, TIMEOUT, backlog) == 10.1
    assert silent({3: 10.0}, reference_time(10.3, 10.1, TIMEOUT, backlog), TIMEOUT,
                  NAMES) == []
    # ... but a receiver stuck for more than BEHIND_LIMIT timeouts loses the nodes
    late = 10.1 + (BEHIND_LIMIT + 2) * TIMEOUT
    assert reference_time(late, 10.1, TIMEOUT, backlog) == pytest.approx(
        late - BEHIND_LIMIT * TIMEOUT)
    assert [f.node_id for f in silent({3: 10.1}, reference_time(late, 10.1, TIMEOUT, backlog),
                                      TIMEOUT, NAMES)] == [3]


# -- the consumer ---------------------------------------------------------------------
def test_the_consumer_queues_every_frame_and_keeps_what_it_knows() -> None:
    c = Clocks()
    hb = HeartbeatConsumer([5, 6], c.stamp_clock())
    assert hb.last_heard() == {5: c.mono_t, 6: c.mono_t}  # silent since it was made
    assert hb.drain() == []
    for data in (b"\x00", b"\x00", b"\x7f", b"\x85"):  # boot-up twice, pre-op, op + toggle
        c.advance(0.01)
        hb.on_frame(0x705, bytearray(data), c.wall_t)
    hb.on_frame(0x705, bytearray(b"\x05\x05"), c.wall_t)  # malformed: ignored, counted
    hb.on_frame(0x705, bytearray(), c.wall_t)
    hb.on_frame(0x707, bytearray(b"\x05"), c.wall_t)  # not supervised
    assert [(f.node_id, f.state) for f in hb.drain()] == [(5, 0), (5, 0), (5, 0x7F), (5, 5)]
    assert hb.drain() == []
    known = hb.snapshot(5)
    assert known.last == pytest.approx(c.mono_t)
    assert (known.state, known.boots, known.count) == (0x05, 2, 4)
    assert hb.snapshot(6) == NodeHeartbeat()
    assert hb.state(5) == 0x05 and hb.state(6) is None and hb.malformed == 2
    c.advance(1.0)
    hb.arm()  # supervision starts now: an older heartbeat counts from here
    assert hb.last_heard() == {5: c.mono_t, 6: c.mono_t}


# -- monotonic receive times ------------------------------------------------------------
def test_stamps_convert_to_monotonic_receive_times() -> None:
    c = Clocks()
    clock = c.stamp_clock()
    stamp = c.wall_t
    c.advance(0.05)  # processed 50 ms after receipt: the receipt time is kept
    assert clock.convert(stamp) == pytest.approx(c.mono_t - 0.05)
    assert clock.convert(c.wall_t + 5.0) == c.mono_t  # never in the future
    assert clock.convert(stamp) == c.mono_t  # never before a previous one


@pytest.mark.parametrize("step", [2.0, -10.0])
def test_a_wall_clock_step_changes_nothing(step: float) -> None:
    """Node 5 beats every 40 ms throughout, node 6 falls silent; the wall clock steps by
    ``step`` with a frame of node 5 in flight: node 5 is never lost, node 6 exactly on
    time."""
    c = Clocks()
    hb = HeartbeatConsumer([5, 6], c.stamp_clock())
    hb.arm()
    silent_since = c.mono_t + 0.45  # lost 0.12 s later: after the step
    lost_at: list[float] = []
    for k in range(1, 1001):  # 1 ms steps for 1 s
        c.advance(0.001)
        if k == 500:  # a frame of node 5 received, then the step before it is processed
            stamp = c.wall_t
            c.wall_t += step
            hb.on_frame(0x705, bytearray(b"\x05"), stamp)
        elif k % 40 == 0:
            hb.on_frame(0x705, bytearray(b"\x05"), c.wall_t)
            if c.mono_t < silent_since:
                hb.on_frame(0x706, bytearray(b"\x05"), c.wall_t)
        lost = silences(hb.last_heard(), c.mono_t, TIMEOUT)
        assert 5 not in lost
        if 6 in lost and not lost_at:
            lost_at.append(c.mono_t)
    last_of_6 = hb.snapshot(6).last
    assert last_of_6 is not None
    assert last_of_6 == pytest.approx(silent_since - 0.01, abs=1e-5)  # its last beat
    assert lost_at == [pytest.approx(last_of_6 + TIMEOUT + 0.001, abs=1e-5)]


@pytest.mark.parametrize("step", [2.0, -10.0])
def test_a_step_while_the_receiver_is_behind_keeps_every_receive_time(step: float) -> None:
    """Frames every 20 ms, handled 1.5 s late (more than a heartbeat timeout of frames
    queued in the socket); the wall clock steps with that backlog in flight. Every frame
    still gets its receive time: converting the queued ones to the moment of conversion
    made every node look silent for as long as the receiver was behind."""
    c = Clocks()
    clock = c.stamp_clock()
    queue: list[tuple[float, float]] = []  # (stamp, true monotonic receive time)
    converted: list[tuple[float, float]] = []
    for k in range(1, 301):  # 6 s
        c.advance(0.020)
        if k == 150:
            c.wall_t += step
        queue.append((c.wall_t, c.mono_t))
        while queue and queue[0][1] <= c.mono_t - 1.5:
            stamp, received = queue.pop(0)
            converted.append((clock.convert(stamp), received))
    assert len(converted) > 200
    assert all(t == pytest.approx(received, abs=1e-4) for t, received in converted)
    assert clock.at(queue[0][0]) == pytest.approx(queue[0][1], abs=1e-4)


def test_the_bus_monitor_dates_its_newest_frame_on_the_monotonic_clock() -> None:
    """Converted when asked (no clock read per frame), never in the future."""
    c = Clocks()
    monitor = BusMonitor(c.stamp_clock())
    assert monitor.latest == c.mono_t  # nothing yet: since it was made
    c.advance(1.0)
    monitor.on_message_received(can.Message(arbitration_id=0x181, timestamp=c.wall_t - 0.05))
    assert monitor.latest == pytest.approx(c.mono_t - 0.05)
    c.wall_t -= 10.0  # a step back: the stamp would lie 10 s ahead
    assert monitor.latest == c.mono_t
