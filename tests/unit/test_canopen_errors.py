"""SocketCAN error frames (drivers/canopen/errors.py): decoding every class from crafted
frames (the bit values written out here from linux/can/error.h, so that a wrong constant
fails), counting, the rate that faults, the episodes logged, and the bus monitor that uses
them. Pure: no bus (the driver on python-can's virtual bus: test_canopen_bus_errors.py)."""

from __future__ import annotations

import errno
import logging

import can
import pytest

from drivers.canopen import errors
from drivers.canopen.errors import (
    LOG_INTERVAL,
    Burst,
    BusErrors,
    Controller,
    Episode,
    ErrorClass,
    ErrorLimits,
    Violation,
    decode,
)
from drivers.canopen.network import BusMonitor, transmit_queue_full
from drivers.canopen.stamps import StampClock

CAN_ERR_FLAG = 0x20000000


@pytest.mark.parametrize(("can_id", "data", "expected", "text"), [
    (0x001, b"", {"classes": ErrorClass.TX_TIMEOUT}, "TX timeout"),
    (0x002, bytes((17,)), {"classes": ErrorClass.LOST_ARBITRATION, "arbitration_bit": 17},
     "lost arbitration (bit 17)"),
    (0x004, bytes((0, 0x01)), {"controller": Controller.RX_OVERFLOW}, "controller RX overflow"),
    (0x004, bytes((0, 0x02)), {"controller": Controller.TX_OVERFLOW}, "controller TX overflow"),
    (0x004, bytes((0, 0x04)), {"controller": Controller.RX_WARNING}, "controller RX warning"),
    (0x004, bytes((0, 0x08)), {"controller": Controller.TX_WARNING}, "controller TX warning"),
    (0x004, bytes((0, 0x10)), {"controller": Controller.RX_PASSIVE}, "controller RX passive"),
    (0x004, bytes((0, 0x20)), {"controller": Controller.TX_PASSIVE}, "controller TX passive"),
    (0x004, bytes((0, 0x40)), {"controller": Controller.ACTIVE},
     "controller back to error-active"),
    (0x008, bytes((0, 0, 0x04 | 0x80, 0x0A)),
     {"classes": ErrorClass.PROTOCOL, "violation": Violation.STUFF | Violation.TX,
      "location": 0x0A}, "protocol violation (bit stuffing, on transmission; data section)"),
    (0x008, bytes((0, 0, 0x01, 0x19)), {"violation": Violation.BIT},
     "protocol violation (single bit; ACK slot)"),
    (0x008, bytes((0, 0, 0x02 | 0x08 | 0x10 | 0x20 | 0x40, 0x03)),
     {"violation": Violation.FORM | Violation.BIT0 | Violation.BIT1 | Violation.OVERLOAD
      | Violation.ACTIVE},
     "protocol violation (frame format, dominant bit not sent, recessive bit not sent, bus "
     "overload, active error announcement; start of frame)"),
    (0x008, b"", {"violation": Violation(0)}, "protocol violation (unspecified; location "
     "unspecified)"),
    (0x010, bytes((0, 0, 0, 0, 0x04)), {"transceiver": 0x04}, "transceiver CANH no wire"),
    (0x010, bytes((0, 0, 0, 0, 0x80)), {"transceiver": 0x80}, "transceiver CANL short to CANH"),
    (0x020, b"", {"classes": ErrorClass.NO_ACK}, "no ACK"),
    (0x040, b"", {"classes": ErrorClass.BUS_OFF}, "bus off"),
    (0x080, b"", {"classes": ErrorClass.BUS_ERROR}, "bus error"),
    (0x100, b"", {"classes": ErrorClass.RESTARTED}, "controller restarted"),
    (0x200 | 0x004, bytes((0, 0x20, 0, 0, 0, 0, 136, 5)),
     {"counters": (136, 5), "controller": Controller.TX_PASSIVE},
     "controller TX passive; TX errors 136, RX errors 5"),
    (CAN_ERR_FLAG | 0x080 | 0x008, bytes((0, 0, 0x04, 0x0A, 0, 0, 0, 0)),
     {"classes": ErrorClass.BUS_ERROR | ErrorClass.PROTOCOL, "counters": None},
     "protocol violation (bit stuffing; data section); bus error"),
])
def test_every_class_decodes_from_a_crafted_frame(can_id: int, data: bytes,
                                                  expected: dict[str, object],
                                                  text: str) -> None:
    frame = decode(can_id, data)
    for name, value in expected.items():
        assert getattr(frame, name) == value, name
    assert frame.describe() == text


def test_the_counters_are_read_only_with_their_class_bit() -> None:
    """data[6] / data[7] without CAN_ERR_CNT are not counters (older drivers filled them)."""
    assert decode(0x004, bytes((0, 0x10, 0, 0, 0, 0, 130, 0))).counters is None


def test_each_class_is_counted_once_per_frame() -> None:
    counts = errors.ErrorCounts()
    for can_id in (0x001, 0x002, 0x008, 0x010, 0x020, 0x040, 0x080, 0x100, 0x088):
        counts.count(decode(can_id, b""))
    for detail in (0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x10 | 0x20):
        counts.count(decode(0x004, bytes((0, detail))))
    assert counts.as_dict() == {
        "tx_timeout": 1, "lost_arbitration": 1, "controller": 8, "rx_overflow": 1,
        "tx_overflow": 1, "warning": 2, "error_passive": 3, "error_active": 1, "protocol": 2,
        "transceiver": 1, "no_ack": 1, "bus_off": 1, "bus_error": 2, "restarted": 1}


@pytest.mark.parametrize("limit", [0, 1, 5])
def test_a_burst_trips_exactly_past_the_limit_within_the_window(limit: int) -> None:
    burst = Burst(limit, 1.0)
    times = [0.1 * i for i in range(limit)]
    assert not any(burst.add(t) for t in times), "the limit itself is allowed"
    assert burst.add(0.1 * limit + 0.05)  # one more within the window
    assert burst.over_at == pytest.approx(0.1 * limit + 0.05)


def test_a_burst_spread_over_more_than_the_window_does_not_trip() -> None:
    burst = Burst(3, 1.0)
    assert not any(burst.add(t) for t in (0.0, 0.4, 0.8, 1.01, 1.5, 2.02, 2.6))
    assert burst.over_at == float("-inf")


def test_a_burst_trips_once_a_run_and_again_after_it_fell_within_the_limit() -> None:
    burst = Burst(2, 1.0)
    trips = [burst.add(t) for t in (0.0, 0.1, 0.2, 0.3, 0.4)]
    assert trips == [False, False, True, False, False]
    assert [burst.add(t) for t in (3.0, 3.1, 3.2)] == [False, False, True]


def test_an_episode_logs_its_start_and_its_end_never_each_error(
        caplog: pytest.LogCaptureFixture) -> None:
    e = Episode("CAN bus errors on can0")
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.errors"):
        for i in range(10_000):
            e.event(100.0 + i * 1e-4, "bus error")
        e.end(101.5)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["CAN bus errors on can0: bus error; counting, a summary when it ends",
                     "CAN bus errors on can0 ended after 1.5 s: 10000 error frames"]


def test_a_flapping_error_is_logged_once_an_interval_the_rest_summed(
        caplog: pytest.LogCaptureFixture) -> None:
    e = Episode("CAN TX timeouts on can0")
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.errors"):
        t = 0.0
        while t < 2 * LOG_INTERVAL:  # a run of 2 errors every 0.5 s
            e.event(t, "TX timeout")
            e.event(t + 0.1, "TX timeout")
            e.end(t + 0.2)
            t += 0.5
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4, lines  # two runs logged (start and end), 38 summed
    assert lines[2] == ("CAN TX timeouts on can0: TX timeout (19 more runs, 38 errors, "
                        "not logged since the last line); counting, a summary when it ends")


def frames(bus: BusErrors, can_id: int, data: bytes, times: list[float]) -> list[str | None]:
    """``bus.frame`` at each of ``times`` (stamp and monotonic alike): the causes."""
    return [bus.frame(can_id, data, t, t) for t in times]


def test_bus_errors_past_the_limit_fault_once_naming_the_class_and_the_count() -> None:
    bus = BusErrors("can0", ErrorLimits(bus_errors=3, tx_timeouts=0, window=1.0))
    causes = frames(bus, 0x088, bytes((0, 0, 0x04, 0x0A)), [0.0, 0.1, 0.2, 0.3, 0.4])
    assert causes[:3] == [None] * 3 and causes[4] is None
    assert causes[3] == ("CAN bus errors on can0: 4 within 300 ms (more than "
                         "socketcan.bus_error_limit = 3 within socketcan.error_window = 1 s); "
                         "last: protocol violation (bit stuffing; data section); bus error")
    assert bus.counts.bus_error == 5 and bus.counts.protocol == 5


def test_no_ack_counts_as_a_bus_error_and_lost_arbitration_never_faults() -> None:
    bus = BusErrors("can0", ErrorLimits(bus_errors=1, tx_timeouts=0, window=1.0))
    assert frames(bus, 0x002, b"", [0.0, 0.01, 0.02]) == [None] * 3
    assert frames(bus, 0x020, b"", [0.1, 0.2])[1] is not None


def test_the_first_tx_timeout_faults_with_the_default_limit() -> None:
    bus = BusErrors("can0")
    assert bus.frame(0x001, b"", 5.0, 5.0) == (
        "CAN TX timeouts on can0: 1 within 0 ms (more than socketcan.tx_timeout_limit = 0 "
        "within socketcan.error_window = 1 s); last: TX timeout")


def test_tx_timeouts_fault_again_after_a_quiet_window_with_the_default_limit() -> None:
    bus = BusErrors("can0")
    causes = frames(bus, 0x001, b"", [5.0, 5.5, 6.4, 7.5, 7.6])
    assert [c is not None for c in causes] == [True, False, False, True, False]


def test_a_rate_past_its_limit_faults_again_after_a_window_within_it() -> None:
    bus = BusErrors("can0", ErrorLimits(bus_errors=1, tx_timeouts=0, window=1.0))
    causes = frames(bus, 0x080, b"", [0.0, 0.1, 0.2, 1.5, 1.6])
    assert [c is not None for c in causes] == [False, True, False, False, True]


def test_error_passive_is_a_warning_once_an_episode_not_a_fault(
        caplog: pytest.LogCaptureFixture) -> None:
    bus = BusErrors("can0")
    passive = bytes((0, 0x20, 0, 0, 0, 0, 128, 0))
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.errors"):
        assert frames(bus, 0x204, passive, [0.0, 0.1, 0.2]) == [None] * 3
        assert bus.error_passive and bus.counters == (128, 0)
        assert bus.frame(0x004, bytes((0, 0x40)), 0.5, 0.5) is None  # back to error-active
    assert not bus.error_passive
    assert [r.getMessage() for r in caplog.records] == [
        "CAN controller error-passive on can0: controller TX passive; TX errors 128, RX "
        "errors 0; counting, a summary when it ends",
        "CAN controller error-passive on can0 ended after 0.5 s: 3 error frames"]
    assert bus.counts.error_passive == 3 and bus.counts.error_active == 1


def test_a_warning_level_report_ends_error_passive_and_an_overflow_leaves_it() -> None:
    bus = BusErrors("can0")
    bus.frame(0x004, bytes((0, 0x10)), 0.0, 0.0)
    bus.frame(0x004, bytes((0, 0x01)), 0.1, 0.1)  # RX overflow: no state reported
    assert bus.error_passive
    bus.frame(0x004, bytes((0, 0x04)), 0.2, 0.2)  # down to the warning level
    assert not bus.error_passive


def test_an_rx_overflow_says_frames_were_lost_and_ends_when_quiet(
        caplog: pytest.LogCaptureFixture) -> None:
    bus = BusErrors("can0", ErrorLimits(window=0.5))
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.errors"):
        frames(bus, 0x004, bytes((0, 0x01)), [10.0, 10.1])
        assert bus.quiet_after == pytest.approx(10.6)
        bus.tick(10.5)  # quiet for less than the window
        bus.tick(10.7)
    assert [r.getMessage() for r in caplog.records] == [
        "CAN controller RX overflow on can0 (received frames were lost): controller RX "
        "overflow; counting, a summary when it ends",
        "CAN controller RX overflow on can0 (received frames were lost) ended after 0.1 s: "
        "2 error frames"]
    assert bus.quiet_after == float("inf") and bus.counts.rx_overflow == 2


def test_restarted_clears_bus_off_and_error_passive() -> None:
    bus = BusErrors("can0")
    bus.frame(0x004, bytes((0, 0x20)), 0.0, 0.0)
    assert bus.frame(0x040, b"", 0.1, 0.1) == "bus off"
    assert bus.bus_off and bus.refusal(0.2) == "can0 is bus-off"
    assert bus.frame(0x100, b"", 0.3, 0.3) is None
    assert not bus.bus_off and not bus.error_passive and bus.refusal(0.3) is None


def test_a_reset_waits_until_the_rate_was_within_its_limit_for_the_window() -> None:
    bus = BusErrors("can0", ErrorLimits(bus_errors=1, tx_timeouts=0, window=1.0))
    frames(bus, 0x080, b"", [0.0, 0.2])
    assert bus.refusal(1.1) == ("CAN bus errors on can0 past their limit 0.90 s ago (none "
                                "past it for 1 s needed)")
    assert bus.refusal(1.21) is None
    bus.frame(0x001, b"", 2.0, 2.0)
    assert bus.refusal(2.5) is not None and "TX timeouts" in str(bus.refusal(2.5))


class Clocks:
    """A wall and a monotonic clock the test sets (s)."""

    def __init__(self) -> None:
        self.wall = 1000.0
        self.mono = 50.0


def test_the_monitor_passes_a_rate_past_its_limit_to_on_fault_once() -> None:
    clocks = Clocks()
    monitor = BusMonitor(StampClock(lambda: clocks.wall, lambda: clocks.mono), "vcan9",
                         ErrorLimits(bus_errors=2, tx_timeouts=0, window=1.0))
    causes: list[str] = []
    monitor.on_fault = causes.append
    for i in range(6):
        clocks.wall += 0.01
        clocks.mono += 0.01
        monitor.on_message_received(can.Message(
            arbitration_id=0x080, is_error_frame=True, is_extended_id=False,
            timestamp=clocks.wall, data=bytes(8)))
        monitor.on_message_received(can.Message(arbitration_id=0x181, timestamp=clocks.wall,
                                                is_extended_id=False))
        assert len(causes) == (i >= 2)
    assert causes[0].startswith("CAN bus errors on vcan9: 3 within 20 ms ")
    assert monitor.error_frames == 6 and monitor.received == 12
    assert monitor.unexpected == 6 and monitor.errors.counts.bus_error == 6


def test_the_monitor_keeps_bus_off_until_the_restart() -> None:
    monitor = BusMonitor(StampClock(), "vcan9")
    causes: list[str] = []
    monitor.on_fault = causes.append
    for can_id in (0x040, 0x004, 0x100):
        monitor.on_message_received(can.Message(arbitration_id=can_id, is_error_frame=True,
                                                is_extended_id=False, data=bytes(8)))
        assert monitor.bus_off is (can_id != 0x100)
    assert causes == ["bus off"]


@pytest.mark.parametrize(("code", "restarted"), [(errno.ENETDOWN, True), (errno.EIO, False)])
def test_the_interface_up_again_after_down_clears_bus_off(code: int, restarted: bool) -> None:
    """Down and up restarts the controller without a RESTARTED frame; the raw socket's
    receive fails with ENETDOWN meanwhile (python-can: CanOperationError with the errno)."""
    monitor = BusMonitor(StampClock(), "vcan9")
    monitor.on_message_received(can.Message(arbitration_id=0x044, is_error_frame=True,
                                            is_extended_id=False, data=bytes((0, 0x20))))
    assert monitor.bus_off and monitor.errors.error_passive
    monitor.on_error(can.CanOperationError("Error receiving", code))
    monitor.on_message_received(can.Message(arbitration_id=0x181, is_extended_id=False))
    assert monitor.failing is None
    assert monitor.bus_off is not restarted and monitor.errors.error_passive is not restarted


def test_a_full_queue_is_recognised_from_python_cans_error_and_the_raw_socket() -> None:
    assert transmit_queue_full(can.CanOperationError("Failed to transmit", errno.ENOBUFS))
    assert transmit_queue_full(OSError(errno.ENOBUFS, "No buffer space available"))
    assert not transmit_queue_full(can.CanOperationError("Failed to transmit", errno.EIO))
    assert not transmit_queue_full(OSError(errno.ENETDOWN, "Network is down"))
