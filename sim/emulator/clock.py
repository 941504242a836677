"""The emulated drives' time base: monotonic, and the frames' receive times on it.

SocketCAN stamps a frame on the kernel's wall clock (python-can's virtual bus uses
``time.time()`` too). A drive's timers must not see a wall-clock step (``date -s``), and must
count silence on the bus, not this process's lateness (a SIGSTOPped emulator that resumes
finds its frames waiting, stamped when they arrived). :class:`StampConverter` maps each stamp
to the monotonic clock as clamp(stamp - (wall - monotonic), previous result, monotonic now):
never decreasing, never in the future, and a wall-clock step only shifts the frames in
flight at that moment (clamped between their neighbours).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Clock:
    """The two clocks (s): injected by tests, the system's otherwise."""

    monotonic: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time


@dataclass
class StampConverter:
    """Frames' wall-clock stamps to monotonic time (s), in receive order."""

    clock: Clock = field(default_factory=Clock)
    latest: float = 0.0
    """The newest converted stamp (monotonic s); 0 before the first frame."""
    _stamp: float | None = field(default=None, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)

    def convert(self, stamp: float) -> float:
        """The monotonic receive time of a frame stamped ``stamp`` (wall s); the same stamp
        twice in a row gives the same result."""
        with self._lock:
            if stamp == self._stamp:
                return self.latest
            now = self.clock.monotonic()
            t = stamp - (self.clock.wall() - now)
            self.latest = min(max(t, self.latest), now)
            self._stamp = stamp
            return self.latest
