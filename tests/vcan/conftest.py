"""vcan tests: a real SocketCAN vcan interface, on the host or inside User-Mode-Linux.

The interface (``$WMMD_VCAN``, default ``vcan0``) is used when it exists, created when we are
root and the kernel allows; otherwise every test here is skipped with one loud line saying how
to run them: ``python -m tests.vcan`` (boots User-Mode-Linux where the kernel has no CAN).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path

import pytest

from tests.vcan.procs import RECORD_DIR, UML, EmulatorProcess
from tests.vcan.record import BusRecorder

sys.setswitchinterval(2e-4)  # as the daemon does (loop.switch_interval_s)

CHANNEL = os.environ.get("WMMD_VCAN", "vcan0")
HOW_TO = ("run them with `.venv/bin/python -m tests.vcan` (boots User-Mode-Linux: "
          "apt-get install -y --no-install-recommends user-mode-linux kmod can-utils patchelf;"
          " where its kernel does not boot a newer one is fetched, docs/can.md)")


def _socket_works(channel: str) -> bool:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except OSError:
        return False
    return True


@cache
def vcan_unavailable() -> str | None:
    """None when ``CHANNEL`` is usable, else why not."""
    if not Path(f"/sys/class/net/{CHANNEL}").exists() and os.geteuid() == 0:
        for cmd in (["modprobe", "vcan"], ["ip", "link", "add", "dev", CHANNEL, "type", "vcan"],
                    ["ip", "link", "set", CHANNEL, "txqueuelen", "1000"],
                    ["ip", "link", "set", "up", CHANNEL]):
            with contextlib.suppress(OSError, subprocess.SubprocessError):
                subprocess.run(cmd, check=False, capture_output=True, timeout=10)
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        return f"no {CHANNEL} and it cannot be created here"
    if not _socket_works(CHANNEL):
        return f"{CHANNEL} exists but a CAN_RAW socket on it fails (kernel without CAN?)"
    return None


@pytest.hookimpl(trylast=True)  # after `-m` deselection: the unit job names no skipped vcan test
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the vcan tests where no vcan is usable."""
    vcan_items = [i for i in items if i.get_closest_marker("vcan") is not None]
    if not vcan_items:
        return
    why = vcan_unavailable()
    if why is None:
        return
    marker = pytest.mark.skip(reason=f"vcan tests skipped: {why}; {HOW_TO}")
    for item in vcan_items:
        item.add_marker(marker)
    config.stash[_SKIPPED] = f"{len(vcan_items)} vcan tests SKIPPED: {why}; {HOW_TO}"


_SKIPPED = pytest.StashKey[str]()


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter,
                            config: pytest.Config) -> None:
    """The one loud line."""
    line = config.stash.get(_SKIPPED, None)
    if line:
        terminalreporter.write_line(f"!!! {line}", red=True, bold=True)


GUEST_RECEIVE_BUFFER = 8 << 20
"""bytes: every socket's receive buffer in the User-Mode-Linux guest (the kernel's default,
208 KiB, holds ~250 CAN frames: half a second of the bench's traffic)."""


def enlarge_receive_buffers() -> None:
    """In the User-Mode-Linux guest (as root): raise ``net.core.rmem_default`` and
    ``rmem_max`` for the sockets opened from now on (driver, emulator, candump).

    On a loaded host the guest gets less CPU than the bench's bus needs and a receiving
    thread falls seconds behind; with the default buffer its socket then drops frames
    (measured: 270-2859 per start-up, SDO answers among them that candump recorded on the
    bus: the "lost SDO answer"). A large buffer turns that loss into lateness, which the
    protocol's timeouts and the driver's backlog-aware heartbeat check absorb. Nothing is
    changed on a host: its vcan tests run with the host's settings."""
    if not UML or os.geteuid() != 0:
        return
    for name in ("rmem_max", "rmem_default"):
        Path(f"/proc/sys/net/core/{name}").write_text(f"{GUEST_RECEIVE_BUFFER}\n")


@pytest.fixture(scope="session", autouse=True)
def receive_buffers() -> None:
    """:func:`enlarge_receive_buffers` before the first test."""
    enlarge_receive_buffers()


@pytest.fixture
def channel() -> str:
    """The vcan interface name."""
    return CHANNEL


@pytest.fixture
def recorder(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[BusRecorder]:
    """Records this test's bus traffic into ``out/can/<test>.log`` (written to the local
    tmp first: in UML the results directory is hostfs, slow to write)."""
    rec = BusRecorder(CHANNEL, tmp_path / f"{_name(request)}.log")
    yield rec
    rec.stop()
    RECORD_DIR.mkdir(parents=True, exist_ok=True)
    shutil.copy(rec.path, RECORD_DIR / rec.path.name)


def _name(request: pytest.FixtureRequest) -> str:
    return str(request.node.name).replace("/", "_").replace("[", "-").replace("]", "")


@pytest.fixture
def emulator_factory(request: pytest.FixtureRequest,
                     tmp_path: Path) -> Iterator[Callable[..., EmulatorProcess]]:
    """Starts emulator processes on the vcan (``factory(*args)``); stops them at the end
    and copies their logs to ``out/can``."""
    started: list[EmulatorProcess] = []

    def start(*extra: str, plant: str = "mujoco") -> EmulatorProcess:
        log = tmp_path / f"{_name(request)}.emulator{len(started) or ''}.log"
        proc = EmulatorProcess(CHANNEL, log, *extra, plant=plant)
        started.append(proc)
        return proc

    yield start
    RECORD_DIR.mkdir(parents=True, exist_ok=True)
    for proc in started:
        proc.stop()
        shutil.copy(proc.log, RECORD_DIR / proc.log.name)
