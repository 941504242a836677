"""CAN errors through the real driver and the in-process emulator on python-can's
``virtual`` bus (see test_canopen_backend.py): error frames crafted by the test and sent
from the tap (the virtual bus delivers them as a controller's would reach the socket;
synthetic, no controller makes them here), a full transmit queue through the network's
sender seam (ENOBUFS, which neither vcan nor the virtual bus ever returns), reset after
recovery, and the counters on the driver's diagnostics and the daemon's status."""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import can
import pytest

from drivers.base import DriverError, LifecycleState
from drivers.canopen import SocketCanDriver, SocketCanOptions, make_driver
from drivers.canopen.errors import ErrorLimits
from drivers.canopen.network import CanNetwork
from sim.emulator.emulator import default_joints
from tests.unit.test_canopen_backend import GEOMETRY, Bench, wait_for
from wmmd.build import build_app
from wmmd.config import ConfigError, build
from wmmd.options import load_config
from wmmd.states import DaemonState

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench(commutated=True)
    yield b
    b.close()


def driver(b: Bench, **options: object) -> SocketCanDriver:
    """A driver on the bench with ``options`` changed (the bench closes it)."""
    b.driver.shutdown()
    b.options = dataclasses.replace(b.options, **options)  # type: ignore[arg-type]
    b.driver = make_driver(b.options, default_joints(), GEOMETRY)
    return b.driver


def active(b: Bench, **options: object) -> tuple[SocketCanDriver, CanNetwork]:
    """The bench's driver with ``options``, configured and active, and its network."""
    d = driver(b, **options)
    d.configure()
    d.activate()
    b.cycles(3)
    assert d.cycle.net is not None
    return d, d.cycle.net


def error_frame(classes: int, data: bytes = b"") -> can.Message:
    """A synthetic SocketCAN error frame (linux/can/error.h classes in the CAN ID)."""
    return can.Message(arbitration_id=classes, is_error_frame=True, is_extended_id=False,
                       data=data.ljust(8, b"\0"))


def error_counts(d: SocketCanDriver) -> dict[str, int]:
    """The driver's error frames by class, as its diagnostics give them."""
    return cast(dict[str, int], d.diagnostics()["errors"])


STUFF_ERROR = error_frame(0x088, bytes((0, 0, 0x04, 0x0A)))
"""CAN_ERR_PROT | CAN_ERR_BUSERROR: bit stuffing in the data section."""


def test_a_bus_error_storm_faults_naming_the_class_and_the_count_and_reset_waits(
        bench: Bench) -> None:
    d, net = active(bench, bus_error_limit=5, error_window=0.3)
    for _ in range(6):
        bench.tap.send(STUFF_ERROR)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause.startswith(f"CAN bus errors on {bench.channel}: 6 within ")
    assert "(more than socketcan.bus_error_limit = 5 within socketcan.error_window = 0.3 s); " \
        "last: protocol violation (bit stuffing; data section); bus error" in d.last_fault.cause
    assert wait_for(lambda: net.monitor.errors.refusal(d.clock.now()) is None)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE
    assert error_counts(d)["bus_error"] == 6


def test_a_reset_during_a_bus_error_storm_is_refused(bench: Bench) -> None:
    d, _ = active(bench, bus_error_limit=2, error_window=60.0)
    for _ in range(3):
        bench.tap.send(error_frame(0x080))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    with pytest.raises(DriverError, match=rf"^cannot reset: CAN bus errors on {bench.channel} "
                                          r"past their limit [\d.]+ s ago \(none past it for "
                                          r"60 s needed\)$"):
        d.reset_fault()
    assert d.state is LifecycleState.FAULT


def test_bus_errors_within_the_limit_are_counted_not_fatal(bench: Bench) -> None:
    d, net = active(bench, bus_error_limit=5, error_window=60.0)
    for _ in range(5):
        bench.tap.send(STUFF_ERROR)
    assert wait_for(lambda: net.monitor.errors.counts.bus_error == 5)
    bench.cycles(5)
    assert d.state is LifecycleState.ACTIVE and d.last_fault is None


def test_tx_timeouts_past_the_configured_limit_fault(bench: Bench) -> None:
    d, net = active(bench, tx_timeout_limit=2, error_window=60.0)
    for _ in range(2):
        bench.tap.send(error_frame(0x001))
    assert wait_for(lambda: net.monitor.errors.counts.tx_timeout == 2)
    bench.cycles(3)
    assert d.state is LifecycleState.ACTIVE
    bench.tap.send(error_frame(0x001))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause.startswith(f"CAN TX timeouts on {bench.channel}: 3 within ")
    assert "(more than socketcan.tx_timeout_limit = 2 " in d.last_fault.cause


def test_error_passive_is_counted_and_warned_once_not_a_fault(
        bench: Bench, caplog: pytest.LogCaptureFixture) -> None:
    d, net = active(bench)
    passive = error_frame(0x204, bytes((0, 0x20, 0, 0, 0, 0, 128, 3)))  # TX passive, counters
    with caplog.at_level(logging.WARNING, logger="drivers.canopen"):
        for _ in range(4):
            bench.tap.send(passive)
        assert wait_for(lambda: net.monitor.errors.counts.error_passive == 4)
        bench.cycles(5)
        assert d.state is LifecycleState.ACTIVE
        diag = d.diagnostics()
        assert diag["error_passive"] is True
        assert (diag["tx_error_counter"], diag["rx_error_counter"]) == (128, 3)
        bench.tap.send(error_frame(0x004, bytes((0, 0x40))))  # back to error-active
        assert wait_for(lambda: d.diagnostics()["error_passive"] is False)
    said = [r.getMessage() for r in caplog.records if "error-passive" in r.getMessage()]
    assert len(said) == 2, said
    assert said[0].startswith(f"CAN controller error-passive on {bench.channel}: controller "
                              "TX passive; TX errors 128, RX errors 3")
    assert said[1].endswith("4 error frames")


def test_after_bus_off_and_the_restart_a_reset_is_accepted(bench: Bench) -> None:
    """restart-ms on a real adapter restarts the controller and sends CAN_ERR_RESTARTED."""
    d, net = active(bench)
    bench.tap.send(error_frame(0x040))
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None and d.last_fault.cause == "bus off"
    assert d.diagnostics()["bus_off"] is True
    with pytest.raises(DriverError, match=r"is bus-off$"):
        d.reset_fault()
    bench.tap.send(error_frame(0x100))
    assert wait_for(lambda: not net.monitor.bus_off)
    d.reset_fault()
    assert d.state is LifecycleState.INACTIVE
    d.activate()
    bench.cycles(3)
    assert d.state is LifecycleState.ACTIVE
    counts = error_counts(d)
    assert counts["bus_off"] == 1 and counts["restarted"] == 1


def fill_queue(net: CanNetwork, frames: int) -> list[int]:
    """Make the next ``frames`` sends fail as on a full transmit queue (ENOBUFS); returns
    the count of those still to fail (the test waits for 0)."""
    send = net.sender
    left = [frames]

    def full(can_id: int, data: bytes) -> None:
        if left[0] > 0:  # the network's send lock serialises the callers
            left[0] -= 1
            raise OSError(errno.ENOBUFS, os.strerror(errno.ENOBUFS))
        send(can_id, data)

    net.sender = full
    return left


def test_a_full_transmit_queue_below_the_limit_is_counted_not_fatal(
        bench: Bench, caplog: pytest.LogCaptureFixture) -> None:
    d, net = active(bench)
    limit = bench.options.send_error_limit
    with caplog.at_level(logging.WARNING, logger="drivers.canopen"):
        left = fill_queue(net, limit - 1)
        assert wait_for(lambda: left[0] == 0)
        bench.cycles(5)
    assert d.state is LifecycleState.ACTIVE and d.last_fault is None
    assert d.counters.tx_queue_full == limit - 1 and d.counters.send_errors == limit - 1
    diag = d.diagnostics()
    assert diag["tx_queue_full"] == limit - 1 and diag["send_errors"] == limit - 1
    said = [r.getMessage() for r in caplog.records if "send failing" in r.getMessage()]
    assert len(said) == 2, said  # the run's start and its end, not one a frame
    assert "transmit queue full (ENOBUFS)" in said[0]
    assert said[1].endswith(f"{limit - 1} failed sends")


def test_a_full_transmit_queue_at_the_limit_faults_naming_enobufs(bench: Bench) -> None:
    d, net = active(bench)
    limit = bench.options.send_error_limit
    fill_queue(net, limit)
    assert bench.cycles_until(lambda _: d.state is LifecycleState.FAULT)
    assert d.last_fault is not None
    assert d.last_fault.cause.startswith(f"{limit} consecutive send errors on {bench.channel} "
                                         "(last: COB-ID 0x")
    assert ": transmit queue full (ENOBUFS): [Errno 105] " in d.last_fault.cause
    assert d.counters.tx_queue_full == limit
    bench.cycles(3)
    d.reset_fault()  # the queue drained: sending works again
    assert d.state is LifecycleState.INACTIVE


def test_the_error_limits_are_validated_naming_the_field() -> None:
    for key, value, expected in (("bus_error_limit", -1, ">= 0"),
                                 ("tx_timeout_limit", -1, ">= 0"),
                                 ("error_window", 0.0, ">= 0.01 s")):
        with pytest.raises(ConfigError, match=rf"^f.yaml: socketcan.{key}: got {value!r}, "
                                              rf"expected {expected}$"):
            build(SocketCanOptions, {key: value}, "f.yaml", "socketcan")
    o = SocketCanOptions()
    assert (o.bus_error_limit, o.tx_timeout_limit, o.error_window) == (20, 0, 1.0)
    assert ErrorLimits() == ErrorLimits(o.bus_error_limit, o.tx_timeout_limit, o.error_window)


def test_the_status_shows_the_bus(bench: Bench) -> None:
    """``Application.status()["bus"]``: what ``wmmd status`` and the status queryable show;
    the driver is the bench's, built by the daemon's own factory from the vcan
    configuration."""
    bench.driver.shutdown()
    cfg = load_config(ROOT / "config" / "wmmd-vcan.yaml")
    cfg = dataclasses.replace(cfg, socketcan=dataclasses.replace(
        bench.options, joints=cfg.socketcan.joints))
    app = build_app(cfg)
    try:
        app.daemon.start()
        assert app.daemon.state is DaemonState.HOLD
        bench.tap.send(error_frame(0x002, bytes((3,))))  # lost arbitration: counted only
        driver = app.daemon.driver
        assert isinstance(driver, SocketCanDriver)
        assert wait_for(lambda: error_counts(driver)["lost_arbitration"] == 1)
        bus = json.loads(json.dumps(app.status()))["bus"]
        assert bus["channel"] == bench.channel and bus["open"] is True
        assert bus["received"] > 0 and bus["error_frames"] == 1 and bus["bus_off"] is False
        assert bus["cycles"] > 0 and bus["tx_queue_full"] == 0
        assert set(bus) >= {"unexpected", "send_errors", "late_tpdo", "malformed",
                            "background_cycles", "error_passive", "errors"}
        status = json.loads(json.dumps(app.status()))
        assert set(status["odometry"]) == {"x", "y", "theta"}
        assert status["learning"]["rules"] >= 0 and "samples" in status["learning"]
    finally:
        app.daemon.close()
    assert cast(dict[str, object], app.status()["bus"])["open"] is False
