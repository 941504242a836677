"""Monotonic receive times from the kernel's wall-clock frame stamps.

SocketCAN stamps each frame on receipt with the wall clock, which NTP or an operator may
step. Every supervision deadline is measured on the monotonic clock instead; a frame's
stamp is converted by today's offset between the two clocks (or by the one before the last
step, for a frame stamped before it) and clamped between the previous converted stamp and
now: the result is monotonic and never in the future. The stamp, not the
time of processing, is kept so that a receiving thread that is behind (frames queued in
the socket) is not mistaken for a silent bus.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

Clock = Callable[[], float]
"""A clock in s."""


STEP_MIN = 1e-3
"""s: a change of the wall-monotonic offset taken for a clock step (reading the two clocks
one after the other differs by microseconds)."""


class StampClock:
    """Converts kernel stamps (wall clock, s) to monotonic s; one receiving thread.

    A frame stamped before a wall-clock step and converted after it would land off by the
    step: in the future after a step back, before the previous frame after a step forward.
    The offset before the last step is kept, and such a stamp is converted by it instead:
    a receiving thread that is behind (frames queued across the step) still gets each
    frame's true receive time (converting them all to the moment of conversion instead made
    every node look silent for as long as the thread was behind)."""

    def __init__(self, wall: Clock = time.time, monotonic: Clock = time.monotonic) -> None:
        self.wall = wall
        self.monotonic = monotonic
        self._last = -math.inf
        self._offset: float | None = None  # wall - monotonic at the newest conversion
        self._before_step: float | None = None  # the offset before the last step

    def now(self) -> float:
        """Monotonic time, s."""
        return self.monotonic()

    def _offsets(self) -> tuple[float, float]:
        """Monotonic now and today's offset (wall - monotonic), s."""
        now = self.monotonic()
        return now, self.wall() - now

    def _date(self, stamp: float, now: float, offset: float, low: float) -> float:
        """``stamp`` on the monotonic clock by ``offset``, or by the offset before the last
        step where that lies outside [``low``, ``now``] and the older one does not."""
        t = stamp - offset
        before = self._before_step
        if before is not None and not low <= t <= now and low <= stamp - before <= now:
            return stamp - before
        return t

    def at(self, stamp: float) -> float:
        """The monotonic time (s) of a wall-clock ``stamp``, never in the future; no state
        changed, any thread."""
        now, offset = self._offsets()
        return min(self._date(stamp, now, offset, -math.inf), now)

    def convert(self, stamp: float) -> float:
        """The monotonic receive time (s) of a frame stamped ``stamp`` (wall clock, s): never
        before the previous one, never in the future."""
        now, offset = self._offsets()
        if self._offset is not None and abs(offset - self._offset) > STEP_MIN:
            self._before_step = self._offset
        self._offset = offset
        t = min(max(self._date(stamp, now, offset, self._last), self._last), now)
        self._last = t
        return t
