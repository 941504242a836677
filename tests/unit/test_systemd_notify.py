"""The notify protocol against a real AF_UNIX datagram socket standing in for systemd's,
driven by a real daemon on the MuJoCo backend (lockstep, or real time for the stall test)."""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.base import DriverError, LifecycleState
from drivers.mujoco import MujocoDriver
from wmmd.app import Application
from wmmd.build import build_app
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config
from wmmd.requests import Reset, StartTask
from wmmd.states import DaemonState
from wmmd.systemd import (
    Notifier,
    attach,
    install_stall_hook,
    socket_address,
    watchdog_interval_ns,
)


@pytest.fixture(scope="module")
def cfg() -> WmmdConfig:
    return load_config(DEFAULT_CONFIG)


class FakeSystemd:
    """A bound datagram socket collecting (monotonic ns, message) pairs."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.setblocking(False)
        self.messages: list[tuple[int, str]] = []

    def drain(self, stamp: int | None = None) -> list[str]:
        """Everything queued now, stamped with ``stamp`` (default: monotonic ns)."""
        got: list[str] = []
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                break
            got.append(data.decode())
            self.messages.append((time.monotonic_ns() if stamp is None else stamp, got[-1]))
        return got

    def wait(self, timeout: float) -> str | None:
        """The next message within ``timeout`` s, else None."""
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(4096).decode()
        except TimeoutError:
            return None
        finally:
            self.sock.setblocking(False)
        self.messages.append((time.monotonic_ns(), data))
        return data

    def texts(self) -> list[str]:
        return [m for _, m in self.messages]


@pytest.fixture
def systemd_socket(tmp_path: Path) -> Iterator[tuple[FakeSystemd, str]]:
    path = tmp_path / "notify"
    fake = FakeSystemd(str(path))
    yield fake, str(path)
    fake.sock.close()


def _env(address: str, watchdog_usec: int | None = None) -> dict[str, str]:
    env = {"NOTIFY_SOCKET": address}
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
        env["WATCHDOG_PID"] = str(os.getpid())
    return env


def _lockstep(cfg: WmmdConfig) -> Application:
    return build_app(cfg, lockstep=True)


def test_address_forms() -> None:
    assert socket_address("@abc") == "\0abc"
    assert socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert socket_address("") is None
    assert socket_address("relative") is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "2000000"}) == 1_000_000_000
    assert watchdog_interval_ns({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"},
                                pid=2) is None
    assert watchdog_interval_ns({}) is None


def test_nothing_sent_without_notify_socket(cfg: WmmdConfig) -> None:
    app = _lockstep(cfg)
    daemon = app.daemon
    notifier = attach(app, env={})
    assert not notifier.enabled
    try:
        daemon.start()
        app.run(max_cycles=5)
    finally:
        notifier.close()
        daemon.close()
    assert notifier.sent == 0 and notifier.dropped == 0
    assert notifier.is_ready  # the protocol ran; there was just nowhere to send


def test_ready_status_watchdog_stopping_sequence(
        cfg: WmmdConfig, systemd_socket: tuple[FakeSystemd, str]) -> None:
    fake, address = systemd_socket
    app = _lockstep(cfg)
    daemon = app.daemon
    notifier = attach(app, env=_env(address, watchdog_usec=1_000_000))
    notifier.clock = app.loop.clock.now  # watchdog cadence in the loop's (virtual) time
    clock = app.loop.clock

    def drain() -> None:
        fake.drain(clock.now())

    app.cycle_hooks.append(drain)
    try:
        daemon.start()
        # start() took the drives to ACTIVE and HOLD, but the loop has not run: no READY yet.
        before = fake.drain(clock.now())
        assert before == ["STATUS=HOLD: start-up"]
        daemon.submit(StartTask(cfg.task))
        app.run(max_cycles=200)
        daemon.request_shutdown()
        app.run(max_cycles=400)
    finally:
        notifier.close()
        daemon.close()
    fake.drain(clock.now())
    texts = fake.texts()
    ready = [m for m in texts if m.startswith("READY=1")]
    # the first cycle applied the task request (RUNNING), then its end-of-cycle hook said READY
    running = f"STATUS=RUNNING: task {cfg.task}"
    assert texts[:3] == ["STATUS=HOLD: start-up", running, "READY=1\n" + running]
    assert len(ready) == 1
    stopping = [m for m in texts if m.startswith("STOPPING=1")]
    assert len(stopping) == 1
    assert texts.index(stopping[0]) > texts.index(running)
    # WATCHDOG=1 at half of WATCHDOG_USEC (0.5 s = 25 cycles of 20 ms), virtual time
    pings = [t for t, m in fake.messages if m == "WATCHDOG=1"]
    assert len(pings) >= 5
    gaps = {round((b - a) / 1e6) for a, b in itertools.pairwise(pings)}
    assert gaps == {500}, gaps
    assert notifier.dropped == 0


def test_abstract_socket(cfg: WmmdConfig) -> None:
    name = f"wmmd-test-{uuid.uuid4().hex}"
    fake = FakeSystemd("\0" + name)
    try:
        app = _lockstep(cfg)
        daemon = app.daemon
        notifier = attach(app, env=_env("@" + name))
        try:
            daemon.start()
            app.run(max_cycles=3)
        finally:
            notifier.close()
            daemon.close()
        got = fake.drain()
    finally:
        fake.sock.close()
    assert got[0] == "STATUS=HOLD: start-up"
    assert got[1].startswith("READY=1")
    assert got[-1].startswith("STOPPING=1")
    assert not any(m == "WATCHDOG=1" for m in got)  # no WATCHDOG_USEC: no pings


def test_no_ready_when_activation_fails(
        cfg: WmmdConfig, systemd_socket: tuple[FakeSystemd, str]) -> None:
    fake, address = systemd_socket
    app = _lockstep(cfg)
    daemon = app.daemon

    def refuse() -> None:
        raise DriverError("drive arm_3 refused to enable (test)")

    daemon.driver.activate = refuse  # type: ignore[method-assign]
    notifier = attach(app, env=_env(address, watchdog_usec=1_000_000))
    with pytest.raises(DriverError):
        daemon.start()
    notifier.close()
    daemon.close()
    texts = fake.drain()
    assert not any(m.startswith("READY=1") for m in texts)
    assert texts[-1].startswith("STOPPING=1")


def test_no_ready_while_drives_inactive(
        cfg: WmmdConfig, systemd_socket: tuple[FakeSystemd, str]) -> None:
    fake, address = systemd_socket
    app = _lockstep(cfg)
    daemon = app.daemon
    notifier = attach(app, env=_env(address, watchdog_usec=1_000_000))
    try:
        daemon.driver.configure()
        assert daemon.driver.state is LifecycleState.INACTIVE
        app.run(max_cycles=60)  # the loop runs but nothing was activated
        assert not notifier.is_ready
    finally:
        notifier.close()
        daemon.close()
    texts = fake.drain()
    assert not any(m.startswith(("READY=1", "WATCHDOG=1")) for m in texts)


def test_stalled_loop_stops_the_pings(
        cfg: WmmdConfig, systemd_socket: tuple[FakeSystemd, str]) -> None:
    """Real time: pings every 100 ms; a stall of the control thread stops them."""
    fake, address = systemd_socket
    app = build_app(cfg, lockstep=False)
    daemon = app.daemon
    notifier = attach(app, env=_env(address, watchdog_usec=200_000))
    stall = install_stall_hook(app, signum=None)
    daemon.start()
    runner = threading.Thread(target=app.run, daemon=True)
    runner.start()
    try:
        assert fake.wait(2.0) == "STATUS=HOLD: start-up"
        ready = fake.wait(2.0)
        assert ready is not None and ready.startswith("READY=1")
        pings = 0
        while pings < 3:
            msg = fake.wait(1.0)
            assert msg is not None, "watchdog pings did not come"
            pings += msg == "WATCHDOG=1"
        stall.trigger.set()
        assert stall.stalled.wait(1.0)
        fake.drain()
        # three ping intervals pass in silence: systemd (WatchdogSec=0.2s) would kill us now
        assert fake.wait(0.3) is None
        stall.release.set()
        assert fake.wait(1.0) == "WATCHDOG=1"  # the loop runs again: pings resume
    finally:
        stall.release.set()
        daemon.request_shutdown()
        runner.join(10.0)
        notifier.close()
        daemon.close()
    assert not runner.is_alive()


@pytest.mark.parametrize("fails", [False, True], ids=["recovered", "refused"])
def test_a_reset_extends_the_watchdog_by_its_bound_then_restores_it(
        cfg: WmmdConfig, systemd_socket: tuple[FakeSystemd, str], fails: bool) -> None:
    """A reset may keep the control thread for seconds on the bus (a re-configuration and
    a commutation search): the timeout is raised by the driver's bound before it and set
    back after it, whether it succeeds or not."""
    fake, address = systemd_socket
    app = _lockstep(cfg)
    daemon = app.daemon
    driver = daemon.driver
    assert isinstance(driver, MujocoDriver)
    notifier = attach(app, env=_env(address, watchdog_usec=2_000_000))
    try:
        daemon.start()
        app.run(max_cycles=2)
        driver.inject_fault("arm_3", "over-temperature", 0x4310)
        app.run(max_cycles=app.loop.stats.cycles + 1)
        assert daemon.state is DaemonState.FAULT
        if not fails:
            driver.clear_injected_fault()
        fake.drain()
        reset = Reset()
        daemon.submit(reset)
        app.run(max_cycles=app.loop.stats.cycles + 1)
        assert bool(reset.done.error) is fails
        bound = round((2.0 + driver.reset_timeout) * 1e6)
        sent = [m for m in fake.drain() if m.startswith("WATCHDOG_USEC=")]
        assert sent == [f"WATCHDOG_USEC={bound}\nWATCHDOG=1",
                        "WATCHDOG_USEC=2000000\nWATCHDOG=1"]
    finally:
        notifier.close()
        daemon.close()


def test_full_socket_drops_without_blocking(tmp_path: Path) -> None:
    """Nobody reads the socket: once its queue is full every further datagram is dropped
    (counted) at once. A blocking send would wait forever for a reader: the sends run in a
    thread given a generous deadline that only such a hang would miss."""
    path = tmp_path / "small"
    fake = FakeSystemd(str(path))
    notifier = Notifier(str(path))
    first_drop: list[int] = []

    def fill() -> None:
        for i in range(100_000):  # the kernel queues a few hundred datagrams
            if not notifier.send("STATUS=" + "x" * 150) and not first_drop:
                first_drop.append(i)
            if first_drop and i >= first_drop[0] + 1000:
                return

    sender = threading.Thread(target=fill, daemon=True)
    try:
        sender.start()
        sender.join(60.0)
        assert not sender.is_alive(), "a send blocked on the full socket"
    finally:
        fake.sock.close()  # a blocked send would fail now (no reader) and end the thread
        sender.join(5.0)
        notifier.close()
    assert first_drop, "the socket's queue never filled"
    assert notifier.dropped >= 1001  # the first drop and every send after it
    assert notifier.sent == first_drop[0]
