"""What the telemetry tools (the bench, the tests) share: a loopback port nobody else is
given, a tool's session, polling for a process-level condition."""

from __future__ import annotations

import fcntl
import os
import random
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from wmmd.telemetry.options import TelemetryOptions, TlsOptions

if TYPE_CHECKING:
    import zenoh

COMMANDS_CONFIG = Path(__file__).resolve().parents[2] / "config" / "wmmd-commands.yaml"
"""The configuration with the command plane on (the telemetry bench's default)."""

PORT_LOCKS = Path(tempfile.gettempdir()) / "wmmd-test-ports"
"""One lock file per port handed out by :func:`free_port` (shared by every test process)."""
LINUX_EPHEMERAL_PORTS = (32768, 60999)
"""Linux's default ``ip_local_port_range`` (where /proc does not tell)."""
LOWEST_TEST_PORT = 10000
"""Test ports start here, above the well-known and most registered services' ports."""
MIN_TEST_PORTS = 2000
"""Ports below the ephemeral range are used only if there are at least this many."""
PORT_LIMIT = 65536
"""One above the highest TCP/UDP port."""
_reserved: list[int] = []
"""Descriptors of this process's port locks (held until it exits)."""


def _port_candidates() -> range:
    """Ports outside the kernel's ephemeral range (``ip_local_port_range``, from which every
    ``connect`` and every bind to port 0 on the machine takes its port)."""
    try:
        low, high = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range")
                     .read_text().split())
    except (OSError, ValueError):
        low, high = LINUX_EPHEMERAL_PORTS
    fits_below = low - LOWEST_TEST_PORT >= MIN_TEST_PORTS
    return range(LOWEST_TEST_PORT, low) if fits_below else range(high + 1, PORT_LIMIT)


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on now and nobody else will be given
    while this process runs: outside the ephemeral range, so that no connection or
    port-0 listener elsewhere takes it before the daemon binds it (seconds later on a
    loaded machine), and locked (``flock`` on ``PORT_LOCKS/<port>``) against every other
    test process using this function."""
    PORT_LOCKS.mkdir(exist_ok=True)
    candidates = _port_candidates()
    for port in random.sample(candidates, min(len(candidates), 500)):
        fd = os.open(PORT_LOCKS / str(port), os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        if _bindable(port):
            _reserved.append(fd)
            return port
        os.close(fd)
    raise RuntimeError(f"no free loopback port in {candidates}")


def client(connect: list[str], *, tls: TlsOptions | None = None,
           mode: str = "peer", listen: tuple[str, ...] = ()) -> zenoh.Session:
    """A session of a tool: connects to ``connect``, scouting off."""
    from wmmd.telemetry.session import open_session

    opts = TelemetryOptions(mode=mode, listen=listen,  # type: ignore[arg-type]
                            connect=tuple(connect), tls=tls or TlsOptions())
    return open_session(opts)


def wait_until(predicate: Callable[[], bool], timeout: float, poll: float = 0.05) -> bool:
    """Poll ``predicate`` until true or ``timeout`` s (for process-level conditions)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(poll)
    return predicate()
