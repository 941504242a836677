"""``wmmd record``: every telemetry key into an MCAP file.

One channel per key expression (topic = the key, e.g. ``wmm/rcamc1/state``), message
encoding ``json`` with a ``jsonschema`` schema per key (the MCAP well-known encodings that
Foxglove and PlotJuggler read). ``log_time`` is the receive time, ``publish_time`` the
sample's ``wall`` hand-over time (ns since the Unix epoch); ``sequence`` is the state's
``seq`` (0 for the other keys).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, cast

import zenoh
from mcap.writer import CompressionType, Writer

from wmmd.telemetry import keys, schema
from wmmd.telemetry.session import undeclare

logger = logging.getLogger(__name__)


class Recorder:
    """Subscribes to ``wmm/<robot>/<key>`` for every published key; writes in the caller's
    thread (:meth:`run`), never in Zenoh's."""

    def __init__(self, session: zenoh.Session, robot: str, out: Path) -> None:
        self.out = out
        self._file: IO[bytes] = out.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="wmmd")
        self._schemas = {
            name: self._writer.register_schema(
                name=f"wmm.{name}", encoding="jsonschema",
                data=json.dumps(schema.SCHEMAS[name]).encode())
            for name in keys.PUBLISHED}
        self._channels: dict[str, int] = {}
        for name in keys.PUBLISHED:  # every key has its channel, samples or not
            self._channel(keys.key(robot, name))
        self._inbox: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        self.counts: dict[str, int] = {}
        self._subs = [session.declare_subscriber(keys.key(robot, name), self._on_sample)
                      for name in keys.PUBLISHED]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._inbox.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            name = topic.rsplit("/", 1)[-1]
            ch = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[name],
                metadata={"zenoh_encoding": schema.ENCODING})
            self._channels[topic] = ch
        return ch

    def _write(self, topic: str, data: bytes, log_time: int) -> None:
        try:
            body = json.loads(data)
        except ValueError:
            logger.warning("%s: sample is not JSON; not recorded", topic)
            return
        wall = body.get("wall") if isinstance(body, dict) else None
        publish = int(wall * 1e9) if isinstance(wall, int | float) else log_time
        seq = body.get("seq", 0) if isinstance(body, dict) else 0
        self._writer.add_message(self._channel(topic), log_time=log_time, data=data,
                                 publish_time=publish,
                                 sequence=seq if isinstance(seq, int) else 0)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def run(self, duration: float | None, stop: threading.Event, *, wait: float,
            on_first: Callable[[], object] | None = None) -> dict[str, int]:
        """Write samples until ``duration`` s passed, ``stop`` is set, or ``wait`` s passed
        without a first sample; ``on_first`` is called once the first one is written.
        Returns the counts per topic (empty: nothing arrived)."""
        start = time.monotonic()
        end = None if duration is None else start + duration
        while not stop.is_set():
            now = time.monotonic()
            if not self.counts and now - start >= wait:
                break
            timeout = 0.2 if end is None else min(0.2, end - now)
            if timeout <= 0:
                break
            try:
                self._write(*self._inbox.get(timeout=timeout))
            except queue.Empty:
                continue
            if on_first is not None and sum(self.counts.values()) == 1:
                on_first()
        return self.counts

    def close(self) -> None:
        """Stop subscribing, write what arrived and finish the file (summary, index)."""
        for sub in self._subs:
            undeclare(sub)
        self._subs = []
        while True:
            try:
                self._write(*self._inbox.get_nowait())
            except queue.Empty:
                break
        cast(Any, self._writer).finish()
        self._file.close()
