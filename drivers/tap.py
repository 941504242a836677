"""A bounded tap of a bus's frames, for a recorder (issue 16): bus-agnostic, no CAN library.

A backend with a bus (``Driver.open_frame_tap``) puts every frame it receives and every
frame it sends into the tap, from whichever thread handles the frame; a consumer drains it
from any thread. Nothing here waits on the consumer: ``put`` takes a lock held for one
append, and a full tap drops the **new** frame and counts it (``dropped``), so what is
queued is always the oldest frames not yet drained, in the order they were put, and a
recorder that falls behind sees one gap (where ``dropped`` grew between two drains), not a
sequence thinned out everywhere.
"""

from __future__ import annotations

import collections
import logging
import threading
from dataclasses import dataclass

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TappedFrame:
    """One frame as it crossed the bus interface.

    ``timestamp`` (s since the epoch): for a received frame (``rx``) the receive stamp the
    bus library gives it (on SocketCAN the kernel's, SO_TIMESTAMP); for a sent frame the
    backend's ``time.time()`` right after the send returned (the SocketCAN backend opens its
    socket without ``receive_own_messages``, so no kernel stamp of the frame's echo exists).
    ``dlc`` is the data length code (bytes for classic CAN), ``data`` the payload."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    dlc: int
    data: bytes
    rx: bool


class FrameTap:
    """At most ``maxlen`` frames queued between two drains (see the module docstring).

    ``put`` from any thread (cheap, never waits on the consumer); ``drain`` from any thread;
    ``close`` ends it: later ``put`` calls are ignored (and not counted), ``drain`` still
    returns what was queued. The backend closes it when it shuts down; a consumer closes it
    when it no longer wants frames (the backend may then open another)."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"a frame tap holds at least 1 frame, not {maxlen}")
        self.maxlen = maxlen
        self._queue: collections.deque[TappedFrame] = collections.deque()
        self._lock = threading.Lock()
        self.dropped = 0
        """Frames not queued because the tap was full, since it was opened."""
        self.closed = False

    def put(self, frame: TappedFrame) -> None:
        """Queue ``frame``; when ``maxlen`` frames are queued already, drop it and count it."""
        if self.closed:
            return
        with self._lock:
            if len(self._queue) >= self.maxlen:
                self.dropped += 1
            else:
                self._queue.append(frame)

    def drain(self) -> list[TappedFrame]:
        """Every frame queued, oldest first, leaving the tap empty."""
        with self._lock:
            queue, self._queue = self._queue, collections.deque()
        return list(queue)

    def close(self) -> None:
        """No frame is queued after this (idempotent)."""
        if not self.closed:
            self.closed = True
            logger.debug("frame tap closed (%d frames dropped while full)", self.dropped)

    def __len__(self) -> int:
        """Frames queued now."""
        return len(self._queue)
