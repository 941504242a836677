"""The bounded drop-oldest hand-over from the control thread, and the publisher thread.

The control thread's sinks call :meth:`DropOldestQueue.push` only: one ``deque.append``
(which drops the oldest item when full), one length check and one ``Event.set``. The
publisher thread wakes on that event, drains the queue, encodes and puts. It does its
once-a-second work (loop statistics, FNN statistics) right after draining a state sample,
i.e. at the start of the control thread's slack, so that the interpreter lock it holds
meanwhile does not delay a cycle.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

import zenoh

from wmmd.records import CycleRecord, Event
from wmmd.telemetry import keys, schema
from wmmd.telemetry.session import undeclare

logger = logging.getLogger(__name__)

T = TypeVar("T")

ERROR_LOG_INTERVAL_S = 10.0
"""s: at most one warning per this interval about failing puts (each one is counted)."""


class DropOldestQueue(Generic[T]):
    """A bounded single-producer, single-consumer queue that drops its oldest item when
    full; ``dropped`` counts those (exact unless a push races a drain on a full queue,
    then it may over-count by one)."""

    def __init__(self, maxlen: int, wake: threading.Event | None = None) -> None:
        if maxlen < 1:
            raise ValueError(f"queue size must be >= 1, got {maxlen}")
        self._items: deque[T] = deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        self.pushed = 0
        self.wake = wake or threading.Event()

    def push(self, item: T) -> None:
        """Add one item; never blocks (the producer's side, e.g. the control thread)."""
        if len(self._items) == self.maxlen:
            self.dropped += 1
        self._items.append(item)
        self.pushed += 1
        self.wake.set()

    def drain(self) -> list[T]:
        """Every item now in the queue, oldest first (the consumer's side)."""
        out: list[T] = []
        pop = self._items.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def __len__(self) -> int:
        return len(self._items)


class Publisher:
    """Owns the sinks' queues and the thread that publishes them on a Zenoh session."""

    def __init__(self, session: zenoh.Session, robot: str, joints: Sequence[str], *,
                 queue_size: int, stats_period_s: float,
                 loop_stats: Callable[[], Mapping[str, Any]],
                 fnn_stats: Callable[[], Mapping[str, Any]] | None,
                 clock_t: Callable[[], float],
                 diagnostics: Callable[[], Mapping[str, Any]] | None = None) -> None:
        self.session = session
        self.robot = robot
        self.joints = tuple(joints)
        self.stats_period = stats_period_s
        self._loop_stats = loop_stats
        self._fnn_stats = fnn_stats
        self._diagnostics = diagnostics
        self._clock_t = clock_t
        self._wake = threading.Event()
        self.records: DropOldestQueue[tuple[CycleRecord, int]] = DropOldestQueue(
            queue_size, self._wake)
        self.events: DropOldestQueue[tuple[Event, int]] = DropOldestQueue(256, self._wake)
        self.published = 0
        self.errors = 0
        self._stop = threading.Event()
        self._wall_offset = time.time() - time.monotonic_ns() * 1e-9
        enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP

        def pub(name: str, priority: zenoh.Priority) -> zenoh.Publisher:
            return session.declare_publisher(keys.key(robot, name), encoding=enc,
                                             congestion_control=drop, priority=priority)

        self._state = pub(keys.STATE, zenoh.Priority.DATA)
        self._loop = pub(keys.LOOP, zenoh.Priority.DATA)
        self._fnn = pub(keys.FNN, zenoh.Priority.DATA)
        self._diag = pub(keys.DIAG, zenoh.Priority.DATA)
        self._event = pub(keys.EVENTS, zenoh.Priority.DATA_HIGH)
        self._thread = threading.Thread(target=self._run, name="wmmd-telemetry", daemon=True)
        self._last_error_log = 0.0

    # -- sinks: called by the control thread -------------------------------------------
    def on_record(self, rec: CycleRecord) -> None:
        """Record sink: enqueue the raw record with its hand-over time."""
        self.records.push((rec, time.monotonic_ns()))

    def on_event(self, ev: Event) -> None:
        """Event sink: enqueue the raw event with its hand-over time."""
        self.events.push((ev, time.monotonic_ns()))

    # -- the thread -----------------------------------------------------------------
    def start(self) -> None:
        """Start the publisher thread."""
        self._thread.start()

    def counters(self) -> dict[str, int]:
        """Published samples, state samples dropped by the queue, events dropped, errors."""
        return {"published": self.published, "dropped": self.records.dropped,
                "events_dropped": self.events.dropped, "errors": self.errors}

    def close(self, timeout: float = 5.0) -> None:
        """Publish what is queued, stop the thread and undeclare the publishers."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
            if self._thread.is_alive():
                logger.warning("telemetry publisher did not stop within %.1f s", timeout)
        for p in (self._state, self._loop, self._fnn, self._diag, self._event):
            undeclare(p)

    def _wall(self, mono_ns: int) -> float:
        return mono_ns * 1e-9 + self._wall_offset

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        try:
            publisher.put(payload)
            self.published += 1
        except zenoh.ZError as exc:
            self.errors += 1
            now = time.monotonic()
            if now - self._last_error_log > ERROR_LOG_INTERVAL_S:
                self._last_error_log = now
                logger.warning("telemetry put failed (%d so far): %s", self.errors, exc)

    def _run(self) -> None:
        next_stats = time.monotonic() + self.stats_period
        while True:
            stopping = self._stop.is_set()
            self._wake.wait(timeout=self.stats_period)
            self._wake.clear()
            for ev, mono in self.events.drain():
                self._put(self._event, schema.encode(schema.event_payload(ev, self._wall(mono))))
            records = self.records.drain()
            for rec, mono in records:
                self._put(self._state, schema.encode(
                    schema.state_payload(rec, self.joints, self._wall(mono))))
            now = time.monotonic()
            if now >= next_stats and (records or now >= next_stats + self.stats_period):
                next_stats = max(next_stats + self.stats_period, now)
                try:
                    self._publish_stats()
                except Exception:  # never let statistics kill telemetry
                    self.errors += 1
                    logger.exception("telemetry statistics failed")
            if stopping:
                return

    def _publish_stats(self) -> None:
        t, wall = self._clock_t(), time.time()
        payload = schema.loop_payload(self._loop_stats(), self.counters(), t, wall)
        self._put(self._loop, schema.encode(payload))
        if self._fnn_stats is not None:
            self._put(self._fnn, schema.encode(schema.fnn_payload(self._fnn_stats(), t, wall)))
        diagnostics = self._diagnostics() if self._diagnostics is not None else None
        if diagnostics:  # a driver with none (MuJoCo) publishes nothing
            self._put(self._diag, schema.encode(schema.diag_payload(diagnostics, t, wall)))
