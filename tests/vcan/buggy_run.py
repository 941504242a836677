"""``wmmd ARGS`` whose controller raises ZeroDivisionError while armed; SIGUSR2 arms and
disarms it (tests/vcan/test_stops_vcan.py: an exception in the controller of a daemon
process, which no real controller raises on request)."""

from __future__ import annotations

import signal
import sys
from types import FrameType
from typing import Any

from wmmd.control import tracking

armed = False


def _toggle(signum: int, frame: FrameType | None) -> None:
    global armed  # noqa: PLW0603 - the signal handler's one flag
    armed = not armed


def _raising(update: Any) -> Any:
    def wrapped(self: Any, snap: Any, ref: Any, dt: float) -> Any:
        if armed:
            raise ZeroDivisionError("injected by the test (SIGUSR2)")
        return update(self, snap, ref, dt)
    return wrapped


if __name__ == "__main__":
    signal.signal(signal.SIGUSR2, _toggle)
    tracking.LawController.update = _raising(tracking.LawController.update)  # type: ignore[method-assign]
    from wmmd.cli import main

    sys.exit(main(sys.argv[1:]))
