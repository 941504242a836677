"""The emulated drives' time base: monotonic, and the frames' receive times on it.

SocketCAN stamps a frame on the kernel's wall clock (python-can's virtual bus uses
``time.time()`` too). A drive's timers must not see a wall-clock step (``date -s``), and must
count silence on the bus, not this process's lateness (a SIGSTOPped emulator that resumes
finds its frames waiting, stamped when they arrived). :class:`StampConverter` maps each stamp
to the monotonic clock as clamp(stamp - (wall - monotonic), previous result, monotonic now):
never decreasing, never in the future. A frame stamped before a wall-clock step and
converted after it (the receiving thread behind the bus) is converted by the offset from
before the step where today's would put it outside that range: its true arrival time, not
the moment of conversion, which made every frame queued across a step look late.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.canopen.stamps import StampClock

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Clock:
    """The two clocks (s): injected by tests, the system's otherwise."""

    monotonic: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time


@dataclass
class StampConverter:
    """Frames' wall-clock stamps to monotonic time (s), in receive order: the master's
    conversion (:class:`drivers.canopen.stamps.StampClock`: a time utility, not protocol
    behaviour), shared by the emulator's receiving threads."""

    clock: Clock = field(default_factory=Clock)
    latest: float = 0.0
    """The newest converted stamp (monotonic s); 0 before the first frame."""
    _stamp: float | None = field(default=None, init=False)
    _stamps: StampClock = field(init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)

    def __post_init__(self) -> None:
        self._stamps = StampClock(self.clock.wall, self.clock.monotonic)

    def convert(self, stamp: float) -> float:
        """The monotonic receive time of a frame stamped ``stamp`` (wall s); the same stamp
        twice in a row gives the same result."""
        with self._lock:
            if stamp == self._stamp:
                return self.latest
            self.latest = max(self._stamps.convert(stamp), self.latest)
            self._stamp = stamp
            return self.latest
