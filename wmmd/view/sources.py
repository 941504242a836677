"""Where the view's samples come from: the live telemetry (a Zenoh subscriber) or a
recording played at its own pace (of ``wmmd record``, or the daemon's own:
docs/recording.md). Either hands ``(key, payload)`` pairs
to an inbox that the viewer's thread drains; a Zenoh callback does nothing else."""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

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
                reader = make_reader(f)
                daemon = {m.name: dict(m.metadata) for m in reader.iter_metadata()}.get("wmmd")
                start: tuple[float, int] | None = None
                for _, channel, message in reader.iter_messages(log_time_order=True):
                    samples = self._samples(daemon, channel.topic, message)
                    if not samples:
                        continue
                    if start is None:
                        start = (time.monotonic(), message.log_time)
                    due = start[0] + (message.log_time - start[1]) * 1e-9
                    if self._stop.wait(max(0.0, due - time.monotonic())):
                        return
                    for sample in samples:
                        self._inbox.put(sample)
                    self.count += 1
        finally:
            self.ended.set()

    def _samples(self, daemon: dict[str, str] | None, topic: str, message: Any
                 ) -> list[tuple[str, bytes]]:
        """What a message hands the viewer: a telemetry key's sample as it is (a file of
        ``wmmd record``); the daemon's own recording's cycles and events as the
        telemetry would have shown them (:func:`frames.from_cycle`)."""
        if daemon is None:
            return [(topic, message.data)] if self._belongs(topic) else []
        robot = daemon.get("robot", "")
        if not frames.wanted(robot, self.robot):
            return []
        body = json.loads(message.data)
        if topic == "/wmmd/cycle":
            pairs = frames.from_cycle(body, robot, json.loads(daemon["joints"]),
                                      message.log_time * 1e-9)
        elif topic == "/wmmd/events":
            pairs = [frames.from_recorded_event(body, robot)]
        else:
            return []
        return [(key, json.dumps(value).encode()) for key, value in pairs]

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
