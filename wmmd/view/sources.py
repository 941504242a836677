"""Where the view's samples come from: the live telemetry (a Zenoh subscriber) or a
recording of ``wmmd record`` played at its own pace. Either hands ``(key, payload)`` pairs
to an inbox that the viewer's thread drains; a Zenoh callback does nothing else."""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from wmmd.telemetry import keys
from wmmd.telemetry.session import undeclare
from wmmd.view import frames

logger = logging.getLogger(__name__)

Inbox = queue.SimpleQueue[tuple[str, bytes]]


class Live:
    """Every key of the robot (``*``: of every robot) from a session."""

    def __init__(self, session: zenoh.Session, robot: str, inbox: Inbox) -> None:
        self.selector = keys.everything(robot)
        self._inbox = inbox
        self._sub = session.declare_subscriber(self.selector, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    def close(self) -> None:
        """Stop subscribing."""
        undeclare(self._sub)


class Recording:
    """The messages of an MCAP file whose topic is a key of the robot(s) ``--robot``
    names, handed over at the pace they were received (their ``log_time``), on a thread
    of its own; :attr:`ended` is set after the last one (or on :meth:`close`)."""

    def __init__(self, path: Path, robot: str, inbox: Inbox) -> None:
        self.path = path
        self.robot = robot
        self.count = 0
        self.ended = threading.Event()
        self._inbox = inbox
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, name="wmmd-view-mcap", daemon=True)
        self._thread.start()

    def _play(self) -> None:
        try:
            with self.path.open("rb") as f:
                start: tuple[float, int] | None = None
                for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                    if not self._belongs(channel.topic):
                        continue
                    if start is None:
                        start = (time.monotonic(), message.log_time)
                    due = start[0] + (message.log_time - start[1]) * 1e-9
                    if self._stop.wait(max(0.0, due - time.monotonic())):
                        return
                    self._inbox.put((channel.topic, message.data))
                    self.count += 1
        finally:
            self.ended.set()

    def _belongs(self, topic: str) -> bool:
        try:
            robot, _ = frames.robot_of(topic)
        except ValueError:
            return False
        return frames.wanted(robot, self.robot)

    def close(self) -> None:
        """Stop playing."""
        self._stop.set()
        self._thread.join(timeout=2.0)
