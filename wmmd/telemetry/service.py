"""Placeholder: the Zenoh telemetry service (issue 6) replaces this module."""

from __future__ import annotations

from typing import Protocol

from wmmd.daemon import Daemon
from wmmd.options import WmmdConfig


class Service(Protocol):
    """What the daemon's runner needs of the telemetry service."""

    def close(self) -> None: ...


def start(daemon: Daemon, cfg: WmmdConfig) -> Service:
    """Open the session, attach the sinks to ``daemon`` and start the publisher thread."""
    raise RuntimeError("telemetry is not built yet (issue 6)")
