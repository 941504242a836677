"""Monotonic receive times from the kernel's wall-clock frame stamps.

SocketCAN stamps each frame on receipt with the wall clock, which NTP or an operator may
step. Every supervision deadline is measured on the monotonic clock instead; a frame's
stamp is converted by today's offset between the two clocks and clamped between the
previous converted stamp and now: the result is monotonic, never in the future, and a
wall-clock step only affects the frames in flight when it happens. The stamp, not the
time of processing, is kept so that a receiving thread that is behind (frames queued in
the socket) is not mistaken for a silent bus.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

Clock = Callable[[], float]
"""A clock in s."""


class StampClock:
    """Converts kernel stamps (wall clock, s) to monotonic s; one receiving thread."""

    def __init__(self, wall: Clock = time.time, monotonic: Clock = time.monotonic) -> None:
        self.wall = wall
        self.monotonic = monotonic
        self._last = -math.inf

    def now(self) -> float:
        """Monotonic time, s."""
        return self.monotonic()

    def at(self, stamp: float) -> float:
        """The monotonic time (s) of a wall-clock ``stamp`` by today's offset, never in the
        future; stateless, any thread (a step since the stamp shifts it by the step)."""
        now = self.monotonic()
        return min(stamp - (self.wall() - now), now)

    def convert(self, stamp: float) -> float:
        """The monotonic receive time (s) of a frame stamped ``stamp`` (wall clock, s)."""
        now = self.monotonic()
        t = min(max(stamp - (self.wall() - now), self._last), now)
        self._last = t
        return t
