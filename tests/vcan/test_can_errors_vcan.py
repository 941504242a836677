"""CAN errors over a real SocketCAN vcan: the daemon (``wmmd run``) and the emulator as
processes, error frames sent by this test.

The error frames are **synthetic**: no controller makes any on vcan. This test sends them
from a user-space raw socket (python-can's socketcan bus, ``can.Message(is_error_frame=True)``:
CAN_ERR_FLAG in the CAN ID, the classes of linux/can/error.h), and vcan delivers them to
every other raw socket on the interface that asks for error frames, the daemon's among them,
as a controller's driver would. What is checked is the daemon's side: the counts by class on
``wmmd status`` (``bus``), a warning once an episode, the faults past the limits and after
bus-off, and the reset once the interface is back (a synthetic CAN_ERR_RESTARTED stands for
``restart-ms`` on a real adapter). A full transmit queue (ENOBUFS) is not tested here: vcan
never returns it (tests/unit/test_canopen_bus_errors.py, through the sender seam).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from tests.vcan.conftest import CHANNEL
from tests.vcan.procs import (
    BENCH,
    NODES,
    PLANT,
    RECORD_DIR,
    RESET_RETRY,
    START_TIMEOUT,
    UML_DETECTION,
    DaemonProcess,
    EmulatorProcess,
    ask,
    bus_options,
    command,
    reset_until_hold,
)
from tests.vcan.record import BusRecorder, quick_stop_window

pytestmark = pytest.mark.vcan

COUNT_TIMEOUT = 30.0
"""s: for a count to show on the status (the daemon's receiving thread may be seconds behind
in a loaded guest; normally within a cycle)."""
POLL = 0.5
"""s between two status queries while waiting for a count (each opens a Zenoh session on
the guest's one CPU, which the daemon needs)."""
OPTIONS = bus_options(CHANNEL)
"""The bench's driver options: its error limits are the defaults (20 bus errors, the first
TX timeout, within 1 s)."""

LOST_ARBITRATION = 0x002
CONTROLLER = 0x004
BUS_ERROR = 0x080 | 0x008  # CAN_ERR_BUSERROR | CAN_ERR_PROT
TX_TIMEOUT = 0x001
BUS_OFF = 0x040
RESTARTED = 0x100
COUNTERS = 0x200


def error_frame(classes: int, data: bytes = b"") -> can.Message:
    """A synthetic error frame of ``classes`` (the kernel always sends 8 data bytes)."""
    return can.Message(arbitration_id=classes, is_error_frame=True, is_extended_id=False,
                       data=data.ljust(8, b"\0"))


class Bench:
    """The shared daemon of this module, its emulator and the socket the test sends on."""

    def __init__(self, emu: EmulatorProcess, daemon: DaemonProcess, cfg: Path,
                 sender: can.BusABC) -> None:
        self.emu, self.daemon, self.cfg, self.sender = emu, daemon, cfg, sender

    def send(self, frame: can.Message, times: int = 1) -> None:
        """Send ``frame`` ``times`` times, back to back."""
        for _ in range(times):
            self.sender.send(frame, timeout=1.0)

    def status(self) -> dict[str, Any]:
        """``wmmd status`` as JSON."""
        return dict(json.loads(command(self.cfg, "status")))

    def bus(self) -> dict[str, Any]:
        """The status's ``bus`` (the driver's diagnostics)."""
        return dict(self.status()["bus"])

    def wait_bus(self, done: Any, what: str) -> dict[str, Any]:
        """The status's ``bus`` once ``done(bus)`` (polled within :data:`COUNT_TIMEOUT`)."""
        deadline = time.monotonic() + COUNT_TIMEOUT
        while True:
            bus = self.bus()
            if done(bus):
                return bus
            assert time.monotonic() < deadline, f"{what}: {bus}"
            time.sleep(POLL)  # a polling interval, not a wait for an event


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    tmp = tmp_path_factory.mktemp("can-errors")
    emu = EmulatorProcess(CHANNEL, RECORD_DIR / "can-errors.emulator.log", plant=PLANT)
    cfg = tmp / "can-errors.yaml"
    cfg.write_text(f"base: {BENCH}\ntelemetry:\n  enabled: true\n  listen: "
                   "[tcp/127.0.0.1:7568]\n  commands: {enabled: true}\n")
    daemon = DaemonProcess(cfg, RECORD_DIR / "daemon-can-errors.log")
    sender = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False)
    try:
        daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        yield Bench(emu, daemon, cfg, sender)
    finally:
        sender.shutdown()
        daemon.stop(timeout=60)
        emu.stop()


@pytest.fixture
def bench(shared: Bench) -> Bench:
    """The shared daemon in HOLD, whatever the test before it left (a synthetic restart
    first: a test that failed while bus-off leaves it so)."""
    if shared.daemon.proc.poll() is None and shared.status()["state"] != "hold":
        shared.send(error_frame(RESTARTED))
        reset_until_hold(shared.cfg, 120.0)
    return shared


def test_synthetic_error_frames_are_counted_by_class_on_the_status(bench: Bench) -> None:
    before = bench.bus()["errors"]
    bench.send(error_frame(LOST_ARBITRATION, bytes((12,))), 3)
    passive = error_frame(CONTROLLER | COUNTERS, bytes((0, 0x20, 0, 0, 0, 0, 130, 4)))
    bench.send(passive, 5)
    bus = bench.wait_bus(lambda b: b["errors"]["error_passive"] >= before["error_passive"] + 5,
                         "five error-passive reports")
    assert bus["error_passive"] is True
    assert (bus["tx_error_counter"], bus["rx_error_counter"]) == (130, 4)
    assert bus["errors"]["lost_arbitration"] == before["lost_arbitration"] + 3
    bench.send(error_frame(CONTROLLER, bytes((0, 0x40))))  # back to error-active
    bench.send(error_frame(CONTROLLER, bytes((0, 0x01))), 2)  # RX overflow
    bus = bench.wait_bus(lambda b: b["errors"]["rx_overflow"] >= before["rx_overflow"] + 2,
                         "two RX overflows")
    assert bus["error_passive"] is False and bus["bus_off"] is False
    assert bench.status()["state"] == "hold", "error-passive, lost arbitration and an RX " \
        "overflow are no fault"
    for line in (f"CAN controller error-passive on {CHANNEL}: controller TX passive; TX "
                 "errors 130, RX errors 4",
                 f"CAN controller error-passive on {CHANNEL} ended after ",
                 f"CAN controller RX overflow on {CHANNEL} (received frames were lost)"):
        bench.daemon.expect(line, COUNT_TIMEOUT)
    assert bench.daemon.log.read_text().count(
        f"CAN controller error-passive on {CHANNEL}: ") == 1, \
        "one warning for the episode, not one a frame"


@pytest.mark.parametrize(("classes", "count", "named"), [
    (BUS_ERROR, OPTIONS.bus_error_limit + 1, "CAN bus errors"),
    (TX_TIMEOUT, OPTIONS.tx_timeout_limit + 1, "CAN TX timeouts"),
], ids=["bus-errors", "tx-timeout"])
def test_synthetic_error_frames_past_their_limit_fault_and_reset_recovers(
        classes: int, count: int, named: str, bench: Bench, recorder: BusRecorder) -> None:
    bench.send(error_frame(classes, bytes((0, 0, 0x04, 0x0A))), count - 1)
    t0 = time.time()
    bench.send(error_frame(classes, bytes((0, 0, 0x04, 0x0A))))
    line = bench.daemon.expect("-> FAULT", UML_DETECTION + COUNT_TIMEOUT)
    assert f"{named} on {CHANNEL}: {count} within " in line, line
    frames = recorder.stop()
    _, _, nodes = quick_stop_window([m for m in frames if m.timestamp >= t0], NODES)
    assert nodes == set(NODES), f"no quick stop for nodes {set(NODES) - nodes}"
    assert bench.bus()["errors"]["tx_timeout" if classes == TX_TIMEOUT else "bus_error"] >= count
    reset_until_hold(bench.cfg, 120.0)  # once none came for error_window


def test_synthetic_bus_off_faults_and_reset_waits_for_the_restart(bench: Bench) -> None:
    before = bench.bus()["errors"]
    bench.send(error_frame(BUS_OFF))
    line = bench.daemon.expect("-> FAULT", UML_DETECTION + COUNT_TIMEOUT)
    assert "bus off" in line, line
    bench.wait_bus(lambda b: b["bus_off"], "bus-off on the status")
    refusal = f"cannot reset: {CHANNEL} is bus-off"
    deadline = time.monotonic() + COUNT_TIMEOUT
    while True:  # refused first for a heartbeat the lagging guest still counts as lost
        replies = ask(bench.cfg, "reset")
        if any(refusal in text for _, text in replies):
            break
        assert time.monotonic() < deadline, f"no reset refused for bus-off: {replies}"
        time.sleep(RESET_RETRY)
    assert bench.status()["state"] == "fault"
    bench.send(error_frame(RESTARTED))  # as the kernel sends after restart-ms
    bus = bench.wait_bus(lambda b: not b["bus_off"], "the restart on the status")
    assert bus["errors"]["restarted"] == before["restarted"] + 1
    assert bus["errors"]["bus_off"] == before["bus_off"] + 1
    reset_until_hold(bench.cfg, 120.0)
